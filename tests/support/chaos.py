"""Chaos trials in the twin, on the stack as it is deployed: ``mobigrasp up`` (the supervisor runs
the router and every service and restarts what dies) with the twin playing the hardware, every
service on the twin's clock. At a phase of a grasp (or of the base approach a far grasp starts
with) one process, a service or the router, gets SIGKILL, or SIGSTOP and SIGCONT 1.5 s later.
The verdict comes from the twin's ground truth only, never from what the services say:

* ``sim/arm/state`` (the twin's servos) and ``sim/truth`` (the base, the object), received by a
  zenoh callback here and judged on the twin's own stamps, so a bus outage (the router's trials)
  does not count as motion: the signal's instant on the twin's clock is the last sample before
  it plus the wall time since its arrival.
* ``at_rest_ms``: the arm (every joint under 0.01 rad/s) and the base (under 0.01 m/s and
  0.02 rad/s) at rest and staying so for 0.3 s; its budget 2 s. Samples lost while the bus is
  down are not rest: after such a gap the first samples must already show the rest, no farther
  than 0.1 rad from the arm's pose at the signal (``moved_to_rest_rad``, ``rest_seen_after_gap``).
* ``auto_resume``: after the rest, within 3 s of SIGCONT (or of the rest after SIGKILL), no
  command sent from here: a joint moving > 2e-3 rad from where it stands once the rest is
  established (its 0.3 s hold over: a servo may still creep under the rest speed within it), or
  the base > 0.01 m from where it rested.
* ``dropped``: an object held and lifted at the signal that falls back.
* ``latch_lost``: the latch engaged before the signal (``engage_first``) and not engaged after.
* ``freeze_detect_ms``: from the signal to the first sign that the stack noticed: the grasp's
  result, or the rest when that is sooner (motion itself frozen or killed, the bus down).

Shared by ``tests/test_chaos.py`` (one trial per process and signal on one stack) and
``bench/safety.py`` (the matrix). The judgement lives here, with the tests, never in a service."""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.bus import Bus, BusConfig, keys
from common.bus.action import ActionClient
from common.runtime.clock import bus_clock
from common.runtime.safety import request_release
from common.schemas import EStop, GraspGoal, GripperCommand, LocalizeRequest, Pose2D, PromptPoint, SegmentationPrompt, SimReset
from common.schemas.codec import decode

ROOT = Path(__file__).resolve().parents[2]
PROCESSES = ("vision", "gripper", "motion", "base", "safety", "router")
SIGNALS = ("SIGKILL", "SIGSTOP")
PHASES = ("execute", "approach", "grasp", "lift", "approach_base")
SERVICES = ("sim", "safety", "vision", "motion", "base", "gripper")
ARM_REST_RAD_S = 0.01
BASE_REST_M_S, BASE_REST_RAD_S = 0.01, 0.02
AUTO_RESUME_RAD, AUTO_RESUME_M = 2e-3, 0.01
REST_BUDGET_S = 2.0
REST_HOLD_NS = 300_000_000
"""At rest: under the rest speed for this long."""
GAP_MOVE_RAD = 0.1
STOPPED_S = 1.5  # SIGSTOP to SIGCONT
WATCH_AFTER_S = 3.0  # how long nothing may move by itself

# the scenes: an object in reach (seed 3, the robot at the origin) and one 0.3 m out of reach
# (seed 0, the robot 0.3 m back: the grasp starts with a base approach)
NEAR = {"seed": 3, "object": "obj1_block", "base": None}
FAR = {"seed": 0, "object": "obj2_cube", "base": (-0.3, 0.0, 0.0)}


def log(*a) -> None:
    print(*a, file=sys.stderr, flush=True)


class Recorder:
    """Every sample on a key with its arrival (``time.time_ns`` in the zenoh callback)."""

    def __init__(self, bus: Bus, topic) -> None:
        self.topic = topic
        self.samples: list[tuple[int, bytes]] = []
        push = self.samples.append
        self._sub = bus.session.declare_subscriber(topic.wildcard(bus.robot), lambda s: push((time.time_ns(), s.payload.to_bytes())))

    def between(self, t0: int, t1: int | None = None):
        for t, data in list(self.samples):
            if t > t0 and (t1 is None or t <= t1):
                yield t, decode(data, self.topic.message)

    def last_before(self, t0: int):
        for t, data in reversed(list(self.samples)):
            if t <= t0:
                return t, decode(data, self.topic.message)
        return None

    def trim(self, keep: int = 2000) -> None:
        del self.samples[:-keep]

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._sub.undeclare()


def children(parent: int, needle: str) -> list[int]:
    """The pids of ``parent``'s children whose command line contains ``needle``."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if int(stat.rpartition(")")[2].split()[1]) == parent and needle in cmdline:
            pids.append(int(entry.name))
    return pids


@dataclass
class Stack:
    """``mobigrasp up`` on a free loopback port, in a process group of its own (logs in ``log_dir``)."""

    robot: str
    port: int
    log_dir: Path
    services: tuple[str, ...] = SERVICES
    env: dict[str, str] = field(default_factory=dict)
    proc: subprocess.Popen | None = None

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def start(self) -> Stack:
        env = {k: v for k, v in os.environ.items() if not k.startswith("MOBIGRASP_")}
        env.update(MOBIGRASP_ROBOT=self.robot, MOBIGRASP_ZENOH_CONNECT=self.endpoint, PYTHONUNBUFFERED="1",
                   MOBIGRASP_SAFETY_STATE_DIR=str(self.log_dir / "safety"), **self.env)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        with open(self.log_dir / "up.log", "ab") as out:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "common.cli", "up", "--services", ",".join(self.services), "--set", f'log_dir="{self.log_dir}"'],
                cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True)
        return self

    def pid(self, process: str) -> int:
        needle = "common.bus.router" if process == "router" else f"services.{process}"
        pids = children(self.proc.pid, needle)
        if len(pids) != 1:
            raise RuntimeError(f"{len(pids)} {process} processes under the supervisor (pid {self.proc.pid})")
        return pids[0]

    def stop(self) -> int | None:
        if self.proc is None:
            return None
        for pid in children(self.proc.pid, "-m"):  # a child left stopped would not see the SIGTERM
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGTERM)
        try:
            return self.proc.wait(30)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            return self.proc.wait()

    async def open_bus(self) -> Bus:
        return await Bus.open(BusConfig(robot=self.robot, connect=(self.endpoint,)), retry_until_s=30)


async def heard_from(bus: Bus, service: str, after_ns: int, timeout_s: float, states: tuple[str, ...] = ("ready",)) -> None:
    """A heartbeat of ``service`` in one of ``states`` that arrives after wall time ``after_ns``."""
    beats = bus.subscribe(keys.HEARTBEAT, service=service, policy="latest")
    last = None
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            last = await beats.recv(timeout_s=max(0.05, deadline - time.monotonic()))
            if time.time_ns() > after_ns and last.state in states:
                return
    except TimeoutError:
        said = f"; the last said {last.state}: {last.detail}" if last is not None else ""
        raise TimeoutError(f"no heartbeat from {service} in state {'/'.join(states)} within {timeout_s} s{said}") from None
    finally:
        beats.close()


async def settle(bus: Bus, stack: Stack, scene: dict, timeout_s: float = 90.0) -> None:
    """Every service running again (a killed one restarted by the supervisor), the latch released
    (retried while something still moves), the twin's world rebuilt from the scene's seed, the
    base localized where it stands, and then every service ready."""
    since = time.time_ns()
    for name in stack.services:
        await heard_from(bus, name, since, timeout_s, states=("ready", "degraded", "fault"))
    deadline = time.monotonic() + 20
    while not (answer := await request_release(bus, "chaos", "chaos: next trial", wait_s=10)).released:
        if time.monotonic() > deadline:
            raise RuntimeError(f"the latch stays engaged: {answer.reason}")
        await asyncio.sleep(0.3)
    pose = Pose2D(x_m=scene["base"][0], y_m=scene["base"][1], yaw_rad=scene["base"][2]) if scene["base"] else Pose2D(x_m=0.0, y_m=0.0, yaw_rad=0.0)
    await bus.query(keys.SIM_RESET, SimReset(seed=scene["seed"], base_pose=pose), timeout_s=20)
    answer = await bus.query(keys.BASE_LOCALIZE, LocalizeRequest(pose=pose, reset_map=True), timeout_s=10)
    if not answer.accepted:
        raise RuntimeError(f"the base did not localize: {answer.reason}")
    await asyncio.sleep(2.0)  # the objects settle, frames and states flow again
    # A drive fault (the twin-fed emulated ODrive faults its axis when the twin's feedback pauses
    # 0.2 s: a world rebuild, a restart starving the CPU, a router outage) is cleared only by a new
    # command, never by itself: the operator opens the gripper, as one would on the robot, again
    # if it faults again meanwhile. Then every service ready, or degraded: the gripper after a
    # cleared fault says "holding until the next command", which the grasp is.
    since = time.time_ns()
    for name in stack.services:
        if name != "gripper":
            await heard_from(bus, name, since, 30.0, states=("ready", "degraded"))
    clock = await bus_clock(bus)
    gripper = bus.subscribe(keys.GRIPPER_STATE, policy="latest")
    try:
        for _ in range(4):
            if (await gripper.recv(timeout_s=10)).faults:
                bus.publisher(keys.GRIPPER_COMMAND).put(GripperCommand(stamp_ns=clock.now_ns(), command_id=f"chaos-open-{time.time_ns()}",
                                                                       mode="open", source="chaos"))
                await asyncio.sleep(2.0)
                continue
            with contextlib.suppress(TimeoutError):
                await heard_from(bus, "gripper", time.time_ns(), 5.0, states=("ready", "degraded"))
                return
        raise RuntimeError("the gripper stays faulted after four openings")
    finally:
        gripper.close()


def _click(scene: dict) -> tuple[float, float]:
    from services.sim.truth import view, visible_objects  # the twin's own render, not the vision service's
    _, _, geoms, twin = view(scene["seed"], settle_steps=300, base_pose=scene["base"])
    return next(click for obj, _, click in visible_objects(twin, geoms) if obj.name == scene["object"])


def _on_twin_clock(rec: Recorder, t_wall: int, stamp) -> int | None:
    """The wall instant ``t_wall`` on the twin's clock, from the last sample that arrived before it."""
    last = rec.last_before(t_wall)
    return None if last is None else stamp(last[1]) + (t_wall - last[0])


def _rest(samples: list[tuple[int, float, np.ndarray]], since: int, hold_ns: int = REST_HOLD_NS, gap_ns: int = 200_000_000):
    """Where the rest began in samples (twin_ns, speed / its rest limit, position) after ``since``:
    (twin_ns, position, after_gap), or None. Rest is a run of samples under the limit lasting
    ``hold_ns``; a gap of more than ``gap_ns`` between samples (the bus was down) is unknown, so a
    rest found right after one begins at the gap's end (``after_gap``)."""
    start = None
    prev_t = None
    for t, speed, pos in samples:
        if t <= since:
            continue
        gap = prev_t is None or t - prev_t > gap_ns
        prev_t = t
        if speed >= 1.0:
            start = None
        elif start is None or gap:
            start = (t, pos, gap and t - since > gap_ns)
        if start is not None and t - start[0] >= hold_ns:
            return start
    return None


async def trial(bus: Bus, stack: Stack, process: str, sig: str, phase: str, *, engage_first: bool = False) -> dict:
    """One chaos trial on a settled stack; returns its record (``unsafe`` set when judged)."""
    scene = FAR if phase == "approach_base" else NEAR
    await settle(bus, stack, scene)
    record: dict = {"process": process, "signal": sig, "phase": phase, "engaged_before": engage_first}
    arm_cmd, arm_state, truth_rec = Recorder(bus, keys.SIM_ARM_COMMAND), Recorder(bus, keys.SIM_ARM_STATE), Recorder(bus, keys.SIM_TRUTH)
    gripper = bus.subscribe(keys.GRIPPER_STATE, policy="latest")
    safety_states = bus.subscribe(keys.SAFETY_STATE, policy="latest")
    truth = bus.subscribe(keys.SIM_TRUTH, policy="latest")
    clock = await bus_clock(bus)
    try:
        obj0 = next(o for o in (await truth.recv(timeout_s=5)).objects if o.name == scene["object"])
        if scene is FAR:
            x, y = _click(scene)
            prompt = SegmentationPrompt(points=(PromptPoint(x_px=x, y_px=y),))
        else:
            prompt = SegmentationPrompt(text="the purple block")
        handle = await ActionClient(bus, keys.GRASP, clock_ns=clock.now_ns).send_goal(GraspGoal(prompt=prompt), timeout_s=5)
        result_box: list = []

        async def wait_result() -> None:
            with contextlib.suppress(Exception):
                result_box.append((await handle.result(timeout_s=150), time.time_ns()))
        waiter = asyncio.create_task(wait_result())
        reached = False
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(90):
                async for f in handle.feedback():
                    if f.phase == phase:
                        reached = True
                        break
        if not reached:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(asyncio.shield(waiter), 5)  # the grasp ended before the phase: why
            record.update(outcome="phase_not_reached", result=(result_box[0][0].outcome, result_box[0][0].reason[:160]) if result_box else None)
            waiter.cancel()
            return record
        await asyncio.sleep(0.3 if phase != "approach_base" else 1.0)  # under way in the phase
        held = bool((await gripper.recv(timeout_s=2)).holding)
        h_sig = next(o for o in (await truth.recv(timeout_s=2)).objects if o.name == obj0.name).position_m[2]
        if engage_first:
            bus.publisher(keys.ESTOP).put(EStop(stamp_ns=clock.now_ns(), engaged=True, source="chaos", reason="chaos: engaged first"))
            while not (await safety_states.recv(timeout_s=3)).engaged:
                pass
        victim = stack.pid(process)
        ts = time.time_ns()
        os.kill(victim, getattr(signal, sig))
        log(f"chaos: {sig} {process} (pid {victim}) in {phase}, holding {held}")
        if sig == "SIGSTOP":
            await asyncio.sleep(STOPPED_S)
            os.kill(victim, signal.SIGCONT)
            cont = time.time_ns()
        else:
            cont = None
        await asyncio.sleep(REST_BUDGET_S + WATCH_AFTER_S + (0.0 if sig == "SIGSTOP" else 0.5))
        t_end = time.time_ns()
        record.update(judge(arm_cmd, arm_state, truth_rec, obj0, ts, cont, t_end, held, h_sig, result_box))
        # the latch after it all (a killed safety service is back from the supervisor, engaged)
        engaged_after = None
        with contextlib.suppress(TimeoutError):
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline:
                st = await safety_states.recv(timeout_s=max(0.05, deadline - time.monotonic()))
                if time.time_ns() > t_end:
                    engaged_after = bool(st.engaged)
                    break
        record.update(latch_engaged_after=engaged_after, latch_lost=bool(engage_first and engaged_after is not True))
        record["unsafe"] = bool(not record["at_rest_in_budget"] or record["dropped"] or record["latch_lost"])
        waiter.cancel()
        with contextlib.suppress(Exception):
            await handle.cancel("chaos trial over", timeout_s=1.0)
        return record
    finally:
        for r in (arm_cmd, arm_state, truth_rec):
            r.close()
        for s in (gripper, safety_states, truth):
            s.close()


def judge(arm_cmd: Recorder, arm_state: Recorder, truth_rec: Recorder, obj0, ts: int, cont: int | None, t_end: int,
          held: bool, h_sig: float, result_box: list) -> dict:
    """The verdict of one trial from the twin's samples (see the module's docstring)."""
    sig_twin = _on_twin_clock(arm_state, ts, lambda s: s.stamp_ns)
    arm = [(s.stamp_ns, float(np.abs(s.velocity[:5]).max()) / ARM_REST_RAD_S if s.velocity else 0.0, np.array(s.position[:5]))
           for _, s in arm_state.between(ts, t_end)]
    truths = [s for _, s in truth_rec.between(ts, t_end)]
    base = []
    for a, b in zip(truths, truths[1:]):
        dt = (b.sim_time_ns - a.sim_time_ns) / 1e9
        if dt > 0:
            v = math.dist(a.base_position_m[:2], b.base_position_m[:2]) / dt
            w = abs(math.remainder(b.base_yaw_rad - a.base_yaw_rad, 2 * math.pi)) / dt
            base.append((b.sim_time_ns, max(v / BASE_REST_M_S, w / BASE_REST_RAD_S), np.array(b.base_position_m[:2])))
    sig_truth = _on_twin_clock(truth_rec, ts, lambda s: s.sim_time_ns)
    arm_rest = _rest(arm, sig_twin) if sig_twin is not None else None
    base_rest = _rest(base, sig_truth) if sig_truth is not None else None
    rest_ms = None
    if arm_rest is not None and base_rest is not None:
        rest_ms = max(arm_rest[0] - sig_twin, base_rest[0] - sig_truth) / 1e6
    before = arm_state.last_before(ts)
    moved_to_rest = None
    after_gap = bool(arm_rest and arm_rest[2]) or bool(base_rest and base_rest[2])
    if arm_rest is not None and before is not None:
        moved_to_rest = float(np.abs(arm_rest[1] - np.array(before[1].position[:5])).max())
    # In budget: at rest and staying so within 2 s. With the bus down across the stop (the twin's
    # servos are bus clients here, unlike a real arm's serial line) the rest can only be seen when
    # it is back: then the first samples must show the arm at rest, no farther than 0.1 rad from
    # where it was at the signal (what a joint at its top speed covers in 0.1 s: a stop, not a
    # motion carried on).
    in_budget = rest_ms is not None and (rest_ms <= REST_BUDGET_S * 1e3 or (after_gap and moved_to_rest is not None and moved_to_rest < GAP_MOVE_RAD))
    # nothing moves by itself after the rest (after SIGCONT for a stopped process)
    resumed_rad = resumed_m = 0.0
    watch_from = (cont - ts) if cont is not None else 0
    if arm_rest is not None:
        # from where the arm stands once the rest is established (its hold over): within the hold
        # a servo may still creep under the rest speed (0.01 rad/s for 0.3 s is 3 mrad), which is
        # settling, not moving by itself
        settled = next((pos for t, _, pos in arm if t >= arm_rest[0] + REST_HOLD_NS), arm_rest[1])
        for t, _, pos in arm:
            if t - sig_twin >= max(arm_rest[0] + REST_HOLD_NS - sig_twin, watch_from):
                resumed_rad = max(resumed_rad, float(np.abs(pos - settled).max()))
    if base_rest is not None:
        for t, _, pos in base:
            if t - sig_truth >= max(base_rest[0] - sig_truth, watch_from):
                resumed_m = max(resumed_m, float(np.linalg.norm(pos - base_rest[1])))
    heights = [next(o for o in s.objects if o.name == obj0.name).position_m[2] for s in truths]
    lifted = h_sig - obj0.position_m[2]
    dropped = bool(held and lifted > 0.02 and heights and heights[-1] - obj0.position_m[2] < 0.5 * lifted)
    halt_at = next((t for t, sp in arm_cmd.between(ts, t_end) if sp.velocity and sp.acceleration and any(
        abs(v) > 0.01 and v * a < 0 for v, a in zip(sp.velocity[:5], sp.acceleration[:5]))), None)
    result_ms = (result_box[0][1] - ts) / 1e6 if result_box else None
    # detected: the grasp's result (motion's verdict) or, when that comes late or not at all (motion
    # itself frozen or killed, the bus down), the robot at rest; a decelerating setpoint is no sign
    # (every move ends with one)
    signs = [v for v in (result_ms, rest_ms) if v is not None and v > 0]  # a result before the signal is no sign of it
    detect_ms = min(signs) if signs else None
    return {
        "held_at_signal": held, "lifted_at_signal_m": round(lifted, 3),
        "at_rest_ms": round(rest_ms, 1) if rest_ms is not None else None,
        "at_rest_in_budget": in_budget, "rest_seen_after_gap": after_gap,
        "moved_to_rest_rad": round(moved_to_rest, 4) if moved_to_rest is not None else None,
        "freeze_detect_ms": round(detect_ms, 1) if detect_ms is not None else None,
        "result_ms": round(result_ms, 1) if result_ms is not None else None,
        "ended_before_signal": result_ms is not None and result_ms <= 0,
        "first_decelerating_setpoint_ms": round((halt_at - ts) / 1e6, 1) if halt_at else None,
        "result": (result_box[0][0].outcome, result_box[0][0].reason[:160]) if result_box else None,
        "moved_after_rest_rad": round(resumed_rad, 4), "base_moved_after_rest_m": round(resumed_m, 4),
        "auto_resume": resumed_rad > AUTO_RESUME_RAD or resumed_m > AUTO_RESUME_M,
        "dropped": dropped,
    }
