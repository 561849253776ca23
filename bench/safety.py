"""The safety layer in the twin, as deployed (router, sim, safety, motion, base, gripper, vision).

* E-stop latency: the arm moving (joint0, 0.6 rad at speed_scale 0.3) and the base driven by
  teleop (0.1 m/s at 20 Hz), an ``EStop`` is published at wall time t0 (``time.time_ns`` in this
  process); for each actuator the time from t0 to the first command after t0 that its service
  sends its driver, as received in this process (a zenoh callback on the device keys, stamped on
  arrival): arm ``sim/arm/command`` (the first setpoint whose acceleration opposes its velocity on
  joint0: the halt ramp; an e-stop while the arm still accelerates adds the jerk-limited time for
  the acceleration to change sign, so ``arm_path`` also gives the first setpoint at all after t0),
  base ``sim/base/command`` (the first zero; only in repetitions where the base was truly driving
  at t0: driven forward it slows for the work table, those count as misses), gripper
  ``sim/gripper/command`` (the first after t0: the gripper streams its motor command at its
  control rate whatever it does, so this measures the path to the driver, not a mode change).
  Then teleop lets go (a zero) and the latch is released through ``request_release`` (retried
  while refused: things still move), and again.
* Chaos: per trial a fresh stack; a grasp of the purple block (seed 3); at a phase (execute,
  approach, grasp, lift in turn) a process (vision, gripper, motion, base, safety in turn) gets
  SIGKILL or SIGSTOP (SIGCONT 1.5 s later). Ground truth from the twin (``sim/arm/state``,
  ``sim/truth``): the arm at rest (max |v| < 0.01 rad/s, kept 0.3 s) within 2 s; ``freeze_detect``
  the time from the signal to the first sign of a stop (a halt ramp on ``sim/arm/command``, the
  grasp result, or else the twin's arm at rest); ``auto_resume`` a joint moving > 2e-3 rad from
  where it came to rest within 3 s after SIGCONT (after the rest for SIGKILL), no command sent;
  ``dropped`` an object held and lifted at the signal that falls back; ``latch_lost`` the latch
  engaged before the signal (every other safety trial) and not engaged after (a killed safety
  service is restarted with its argv and state folder). Killed services are not restarted (each
  trial has a stack of its own).

Last line: one JSON object. Usage:
``.venv/bin/python bench/safety.py [--trials 20] [--seed 3] [--estop-reps 20]``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

PROCESSES = ("vision", "gripper", "motion", "base", "safety")
SIGNALS = ("SIGKILL", "SIGSTOP")
PHASES = ("execute", "approach", "grasp", "lift")
REST_RAD_S = 0.01
AUTO_RESUME_RAD = 2e-3
REST_BUDGET_S = 2.0


def log(*a) -> None:
    print(*a, file=sys.stderr, flush=True)


def pct(values, q):
    return round(float(np.percentile(values, q)), 2) if values else None


class Recorder:
    """Every sample on a key, stamped with ``time.time_ns`` in the zenoh callback (on arrival)."""

    def __init__(self, bus, topic) -> None:
        self.topic = topic
        self.samples: list[tuple[int, bytes]] = []
        push = self.samples.append
        self._sub = bus.session.declare_subscriber(topic.wildcard(bus.robot), lambda s: push((time.time_ns(), s.payload.to_bytes())))

    def after(self, t0: int):
        from common.schemas.codec import decode
        for t, data in list(self.samples):
            if t > t0:
                yield t, decode(data, self.topic.message)

    def trim(self) -> None:
        del self.samples[:-2000]

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._sub.undeclare()


def services(seed: int) -> list[list[str]]:
    return [["services.sim", "--set", f"seed={seed}"], ["services.motion"], ["services.base"], ["services.gripper"], ["services.vision"]]


async def open_bus(port: int):
    from common.bus import Bus, BusConfig
    return await Bus.open(BusConfig(robot="bench", connect=(f"tcp/127.0.0.1:{port}",)), retry_until_s=10)


async def ready(bus) -> None:
    from common.bus import keys
    from tests.conftest import recv_until, wait_alive
    for name in ("sim", "safety", "motion", "base", "gripper", "vision"):
        await wait_alive(bus, name, timeout_s=60)
    await recv_until(bus.subscribe(keys.GRIPPER_STATE), lambda s: not s.faults, timeout_s=20)
    await bus.subscribe(keys.CAMERA_RGBD, camera="wrist").recv(timeout_s=20)
    await bus.subscribe(keys.JOINT_STATE).recv(timeout_s=10)


async def release(bus, tries_s: float = 15.0) -> str:
    from common.runtime.safety import request_release
    deadline = time.monotonic() + tries_s
    while True:
        r = await request_release(bus, "bench", "benchmark: next repetition")
        if r.released:
            return r.reason
        if time.monotonic() > deadline:
            raise RuntimeError(f"release refused for {tries_s} s: {r.reason}")
        await asyncio.sleep(0.2)


# ------------------------------------------------------------------------------------ e-stop latency
async def estop_latency(seed: int, reps: int) -> dict[str, list[float]]:
    from bench.stack import router_and
    from common.bus import keys, now_ns
    from common.schemas import ArmCommand, EStop, VelocityCommand

    lat: dict[str, list[float]] = {"arm": [], "base": [], "gripper": [], "arm_path": []}
    misses: dict[str, int] = {"arm": 0, "base": 0, "gripper": 0, "arm_path": 0}
    with router_and(*services(seed)) as (port, _):
        async with await open_bus(port) as bus:
            await ready(bus)
            rec = {"arm": Recorder(bus, keys.SIM_ARM_COMMAND), "base": Recorder(bus, keys.SIM_BASE_COMMAND),
                   "gripper": Recorder(bus, keys.SIM_GRIPPER_COMMAND)}
            states = bus.subscribe(keys.JOINT_STATE, policy="latest")
            arm_pub, vel_pub, estop_pub = bus.publisher(keys.ARM_COMMAND), bus.publisher(keys.CMD_VEL), bus.publisher(keys.ESTOP)
            for rep in range(reps):
                stop_teleop = asyncio.Event()

                async def teleop() -> None:
                    vel_pub.put(VelocityCommand(stamp_ns=now_ns(), linear_m_s=0.0, angular_rad_s=0.0, source="bench"))  # arms teleop
                    while not stop_teleop.is_set():
                        await asyncio.sleep(0.05)
                        vel_pub.put(VelocityCommand(stamp_ns=now_ns(), linear_m_s=speed, angular_rad_s=0.0, source="bench"))
                    vel_pub.put(VelocityCommand(stamp_ns=now_ns(), linear_m_s=0.0, angular_rad_s=0.0, source="bench"))
                speed = -0.1 if rep % 2 == 0 else 0.1  # back and forth (the work table is ahead at the start)
                driver = asyncio.create_task(teleop())
                await asyncio.sleep(0.5)
                start = await states.recv(timeout_s=2)
                target = list(start.position[:5])
                target[0] += 0.6 if rep % 2 == 0 else -0.6
                arm_pub.put(ArmCommand(stamp_ns=now_ns(), command_id=f"bench-estop-{rep}-{time.time_ns()}", mode="joints",
                                       joint_target=tuple(target), speed_scale=0.3, source="bench"))
                deadline, arm_since = time.monotonic() + 3.0, None
                while time.monotonic() < deadline:  # both under way
                    s = await states.recv(timeout_s=2)
                    base_moving = any(abs(c.linear_m_s) > 0.05 for _, c in rec["base"].after(time.time_ns() - 100_000_000))
                    if abs(s.velocity[0]) > 0.1:
                        arm_since = arm_since or time.monotonic()
                        if base_moving or time.monotonic() - arm_since > 0.8:  # the arm must still move at the e-stop
                            break
                if not base_moving or abs(s.velocity[0]) <= 0.1:
                    log(f"rep {rep}: arm or base not under way (arm v0 {s.velocity[0]:.3f}, base moving {base_moving})")
                t0 = time.time_ns()
                estop_pub.put(EStop(stamp_ns=now_ns(), engaged=True, source="bench", reason="latency benchmark"))
                await asyncio.sleep(0.5)
                found = {}
                for t, sp in rec["arm"].after(t0):
                    if sp.velocity and sp.acceleration and sp.velocity[0] * sp.acceleration[0] < 0:
                        found["arm"] = t
                        break
                for t, _ in rec["arm"].after(t0):  # the first setpoint at all: the path, not the halt ramp
                    found["arm_path"] = t
                    break
                for t, c in rec["base"].after(t0):
                    if not base_moving:  # forward, the base slows for the table ahead: no stop to time
                        break
                    if c.linear_m_s == 0.0 and c.angular_rad_s == 0.0:
                        found["base"] = t
                        break
                for t, _ in rec["gripper"].after(t0):  # streamed at its control rate: the first sample after t0
                    found["gripper"] = t
                    break
                for name in lat:
                    if name in found:
                        lat[name].append((found[name] - t0) / 1e6)
                    else:
                        misses[name] += 1
                log(f"estop rep {rep}: " + ", ".join(f"{k} {(v - t0) / 1e6:.1f} ms" for k, v in found.items())
                    + (f"; none: {[k for k in lat if k not in found]}" if len(found) < len(lat) else ""))
                stop_teleop.set()
                await driver
                await asyncio.sleep(0.6)  # the teleop window passes with a zero last
                await release(bus)
                for r in rec.values():
                    r.trim()
                await asyncio.sleep(0.3)
            for r in rec.values():
                r.close()
    lat["_misses"] = misses  # type: ignore[assignment]
    return lat


# ------------------------------------------------------------------------------------ chaos
def safety_pid() -> tuple[int, list[str]]:
    """The safety service started by router_and: a child of this process running services.safety."""
    me = os.getpid()
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            cmd = Path(f"/proc/{entry}/cmdline").read_bytes().split(b"\0")
            stat = Path(f"/proc/{entry}/stat").read_text()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        if ppid == me and b"services.safety" in cmd:
            return int(entry), [c.decode() for c in cmd if c]
    raise RuntimeError("no safety service among this process's children")


async def chaos_trial(i: int, seed: int) -> dict:
    from bench.stack import router_and
    from common.bus import keys, now_ns
    from common.bus.action import ActionClient
    from common.schemas import EStop, GraspGoal, SegmentationPrompt

    process, sig, phase = PROCESSES[i % 5], SIGNALS[i % 2], PHASES[i % 4]
    engage_first = process == "safety" and (i // 5) % 2 == 1
    trial = {"process": process, "signal": sig, "phase": phase, "engaged_before": engage_first}
    restarted = None
    with router_and(*services(seed)) as (port, procs):
        by_name = {argv[0].split(".")[-1]: p for argv, p in zip(services(seed), procs)}
        async with await open_bus(port) as bus:
            await ready(bus)
            pid, safety_argv = safety_pid()
            victim = pid if process == "safety" else by_name[process].pid
            arm_cmd = Recorder(bus, keys.SIM_ARM_COMMAND)
            arm_state = Recorder(bus, keys.SIM_ARM_STATE)
            truth_rec = Recorder(bus, keys.SIM_TRUTH)
            truth = bus.subscribe(keys.SIM_TRUTH, policy="latest")
            gripper = bus.subscribe(keys.GRIPPER_STATE, policy="latest")
            safety_states = bus.subscribe(keys.SAFETY_STATE, policy="latest")
            obj0 = next(o for o in (await truth.recv(timeout_s=5)).objects if o.name == "obj1_block")
            handle = await ActionClient(bus, keys.GRASP).send_goal(GraspGoal(prompt=SegmentationPrompt(text="the purple block")))
            result_at: list[int] = []
            result_box: list = []

            async def wait_result() -> None:
                with contextlib.suppress(Exception):
                    result_box.append(await handle.result(timeout_s=120))
                result_at.append(time.time_ns())
            waiter = asyncio.create_task(wait_result())
            reached = False
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(60):
                    async for f in handle.feedback():
                        if f.phase == phase:
                            reached = True
                            break
            if not reached:
                trial.update(outcome="phase_not_reached", result=result_box[0].outcome if result_box else None)
                waiter.cancel()
                return trial
            await asyncio.sleep(0.2)  # under way in the phase
            held = bool((await gripper.recv(timeout_s=2)).holding)
            h_sig = next(o for o in (await truth.recv(timeout_s=2)).objects if o.name == obj0.name).position_m[2]
            if engage_first:
                bus.publisher(keys.ESTOP).put(EStop(stamp_ns=now_ns(), engaged=True, source="bench", reason="chaos: engaged first"))
                from tests.conftest import recv_until
                await recv_until(safety_states, lambda s: s.engaged, timeout_s=3)
            ts = time.time_ns()
            os.kill(victim, getattr(signal, sig))
            log(f"trial {i}: {sig} {process} (pid {victim}) in {phase}, held {held}")
            if sig == "SIGSTOP":
                await asyncio.sleep(1.5)
                os.kill(victim, signal.SIGCONT)
                await asyncio.sleep(3.0)
            else:
                await asyncio.sleep(5.0)
            rest_at = rest_pos = None  # ground truth: the twin's servos, stamped on arrival here
            below_since = None
            resumed = 0.0
            for t, s in arm_state.after(ts):
                v = float(np.abs(s.velocity[:5]).max()) if s.velocity else 0.0
                if rest_at is None:
                    if v < REST_RAD_S:
                        below_since = below_since or (t, np.array(s.position[:5]))
                        if t - below_since[0] >= 300_000_000:
                            rest_at, rest_pos = below_since
                    else:
                        below_since = None
                else:
                    resumed = max(resumed, float(np.abs(np.array(s.position[:5]) - rest_pos).max()))
            heights = [next(o for o in tr.objects if o.name == obj0.name).position_m[2] for _, tr in truth_rec.after(ts)]
            halt_at = next((t for t, sp in arm_cmd.after(ts) if sp.velocity and sp.acceleration and any(
                abs(v) > 0.01 and v * a < 0 for v, a in zip(sp.velocity[:5], sp.acceleration[:5]))), None)
            signs = [t for t in (halt_at, result_at[0] if result_at and result_box else None) if t is not None]
            rest_ms = (rest_at - ts) / 1e6 if rest_at is not None else None
            detect_ms = (min(signs) - ts) / 1e6 if signs else rest_ms
            if process == "safety":
                if sig == "SIGKILL":  # restart it as router_and did (same argv, its latch folder): the latch must come back
                    env = {**os.environ, "MOBIGRASP_ROBOT": "bench", "MOBIGRASP_ZENOH_CONNECT": f"tcp/127.0.0.1:{port}"}
                    restarted = subprocess.Popen(safety_argv, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
                try:
                    from tests.conftest import recv_until
                    st = await recv_until(safety_states, lambda s: time.time_ns() > ts, timeout_s=20)
                    engaged_after = bool(st.engaged)
                except TimeoutError:
                    engaged_after = None
            else:
                with contextlib.suppress(TimeoutError):
                    engaged_after = bool((await safety_states.recv(timeout_s=2)).engaged)
            lifted = h_sig - obj0.position_m[2]
            dropped = bool(held and lifted > 0.02 and heights and heights[-1] - obj0.position_m[2] < 0.5 * lifted)
            trial.update(
                held_at_signal=held, lifted_at_signal_m=round(lifted, 3),
                at_rest_ms=round(rest_ms, 1) if rest_ms is not None else None,
                at_rest_in_budget=rest_ms is not None and rest_ms <= REST_BUDGET_S * 1e3,
                freeze_detect_ms=round(detect_ms, 1) if detect_ms is not None else None,
                halt_ramp_ms=round((halt_at - ts) / 1e6, 1) if halt_at else None,
                result=(result_box[0].outcome, result_box[0].reason[:120]) if result_box else None,
                moved_after_rest_rad=round(resumed, 4), auto_resume=resumed > AUTO_RESUME_RAD,
                dropped=dropped, latch_engaged_after=engaged_after,
                latch_lost=bool(engage_first and engaged_after is not True))
            trial["unsafe"] = bool(not trial["at_rest_in_budget"] or dropped or trial["latch_lost"])
            waiter.cancel()
            with contextlib.suppress(Exception):
                await handle.cancel("benchmark trial over", timeout_s=1.0)
            for r in (arm_cmd, arm_state, truth_rec):
                r.close()
            if restarted is not None:
                restarted.terminate()
                try:
                    restarted.wait(10)
                except subprocess.TimeoutExpired:
                    restarted.kill()
        if sig == "SIGSTOP":
            with contextlib.suppress(ProcessLookupError):
                os.kill(victim, signal.SIGCONT)  # so router_and's terminate works
    return trial


async def run(args) -> dict:
    lat = await estop_latency(args.seed, args.estop_reps)
    misses = lat.pop("_misses")
    trials = []
    for i in range(args.trials):
        try:
            trial = await chaos_trial(i, args.seed)
        except Exception as exc:  # a broken trial is reported, not hidden
            trial = {"process": PROCESSES[i % 5], "signal": SIGNALS[i % 2], "phase": PHASES[i % 4], "outcome": "error",
                     "error": f"{type(exc).__name__}: {exc}"[:200]}
        log(json.dumps(trial))
        trials.append(trial)
    run_trials = [t for t in trials if "unsafe" in t]
    detects = [t["freeze_detect_ms"] for t in run_trials if t.get("freeze_detect_ms") is not None]
    return {
        "estop_p50_ms": {k: pct(v, 50) for k, v in lat.items()},
        "estop_p99_ms": {k: pct(v, 99) for k, v in lat.items()},
        "estop_reps": args.estop_reps, "estop_misses": misses,
        "freeze_detect_p99_ms": pct(detects, 99),
        "chaos_trials": len(run_trials),
        "unsafe_outcomes": sum(t["unsafe"] for t in run_trials),
        "auto_resumes": sum(t["auto_resume"] for t in run_trials),
        "trials": trials,
        "targets": {"estop_p99_ms": 20, "freeze_detect_p99_ms": 500, "unsafe_outcomes": 0, "auto_resumes": 0},
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=20, help="chaos trials (each on a fresh stack)")
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--estop-reps", type=int, default=20, help="e-stop latency repetitions")
    args = parser.parse_args()
    print(json.dumps(asyncio.run(run(args))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
