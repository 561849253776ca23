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
* Chaos (``tests/support/chaos.py``, which the test suite uses for one trial per process and
  signal): per trial a fresh stack as deployed (``mobigrasp up``: the supervisor restarts what
  dies, every service on the twin's clock); a grasp of the purple block (seed 3) or, for the
  ``approach_base`` phase, of the cube 0.3 m out of reach (seed 0, the grasp starts with a base
  approach); at a phase (execute, approach, grasp, lift, approach_base in turn) a process
  (vision, gripper, motion, base, safety, router in turn; SIGKILL for six trials, then SIGSTOP
  with SIGCONT 1.5 s later for six) gets the signal. Ground truth from the twin on its own
  stamps (``sim/arm/state``, ``sim/truth``): the arm and the base at rest (kept 0.3 s) within
  2 s; ``freeze_detect`` the time from the signal to the grasp's result, or to the rest when
  that is sooner (motion itself frozen or killed, the bus down); ``auto_resume`` a joint moving
  > 2e-3 rad or the base > 0.01 m from where they came to rest, within 3 s after SIGCONT (after
  the rest for SIGKILL), no command sent; ``dropped`` an object held and lifted at the signal
  that falls back; ``latch_lost`` the latch engaged before the signal (half the safety trials)
  and not engaged after.

Last line: one JSON object. Usage:
``.venv/bin/python bench/safety.py [--trials 24] [--seed 3] [--estop-reps 20]``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from tests.support.chaos import PHASES, PROCESSES, SIGNALS, Recorder  # noqa: E402


def log(*a) -> None:
    print(*a, file=sys.stderr, flush=True)


def pct(values, q):
    return round(float(np.percentile(values, q)), 2) if values else None


def services(seed: int) -> list[list[str]]:
    return [["services.sim", "--set", f"seed={seed}"], ["services.motion"], ["services.base"], ["services.gripper"], ["services.vision"]]


async def open_bus(port: int):
    from common.bus import Bus, BusConfig
    return await Bus.open(BusConfig(robot="bench", connect=(f"tcp/127.0.0.1:{port}",)), retry_until_s=10)


async def ready(bus) -> None:
    from common.bus import keys
    from tests.support.stack import recv_until, wait_alive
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
                    base_moving = any(abs(c.linear_m_s) > 0.05 for _, c in rec["base"].between(time.time_ns() - 100_000_000))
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
                for t, sp in rec["arm"].between(t0):
                    if sp.velocity and sp.acceleration and sp.velocity[0] * sp.acceleration[0] < 0:
                        found["arm"] = t
                        break
                for t, _ in rec["arm"].between(t0):  # the first setpoint at all: the path, not the halt ramp
                    found["arm_path"] = t
                    break
                for t, c in rec["base"].between(t0):
                    if not base_moving:  # forward, the base slows for the table ahead: no stop to time
                        break
                    if c.linear_m_s == 0.0 and c.angular_rad_s == 0.0:
                        found["base"] = t
                        break
                for t, _ in rec["gripper"].between(t0):  # streamed at its control rate: the first sample after t0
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
def plan(i: int) -> tuple[str, str, str, bool]:
    """Trial ``i``: the process, the signal, the phase, and whether the latch is engaged first
    (every other safety trial). Processes cycle fastest, then signals; phases cycle on their own."""
    process, sig, phase = PROCESSES[i % len(PROCESSES)], SIGNALS[(i // len(PROCESSES)) % 2], PHASES[i % len(PHASES)]
    return process, sig, phase, process == "safety" and (i // len(PROCESSES)) % 4 in (1, 2)


async def chaos_trial(i: int, log_dir: Path) -> dict:
    from tests.support.chaos import Stack, trial
    from tests.support.stack import free_port

    process, sig, phase, engage_first = plan(i)
    stack = Stack(robot="bench", port=free_port(), log_dir=log_dir / f"trial-{i}").start()
    try:
        bus = await stack.open_bus()
        try:
            return await trial(bus, stack, process, sig, phase, engage_first=engage_first)
        finally:
            await asyncio.wait_for(bus.close(), 10)
    finally:
        stack.stop()


async def run(args) -> dict:
    lat = await estop_latency(args.seed, args.estop_reps)
    misses = lat.pop("_misses")
    trials = []
    log_dir = Path(tempfile.mkdtemp(prefix="mobigrasp-chaos-"))
    log(f"chaos logs under {log_dir}")
    for i in range(args.trials):
        try:
            trial = await chaos_trial(i, log_dir)
        except Exception as exc:  # a broken trial is reported, not hidden
            process, sig, phase, _ = plan(i)
            trial = {"process": process, "signal": sig, "phase": phase, "outcome": "error", "error": f"{type(exc).__name__}: {exc}"[:200]}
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
        "chaos_not_run": len(trials) - len(run_trials),
        "unsafe_outcomes": sum(t["unsafe"] for t in run_trials),
        "auto_resumes": sum(t["auto_resume"] for t in run_trials),
        "trials": trials,
        "targets": {"estop_p99_ms": 20, "freeze_detect_p99_ms": 500, "unsafe_outcomes": 0, "auto_resumes": 0},
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=24, help="chaos trials (each on a fresh stack)")
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--estop-reps", type=int, default=20, help="e-stop latency repetitions")
    args = parser.parse_args()
    print(json.dumps(asyncio.run(run(args))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
