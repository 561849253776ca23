"""For the benchmarks: a router and service processes, always stopped afterwards, on the launcher
the tests use (``tests/support/stack.py``)."""

from __future__ import annotations

import contextlib
import os
import subprocess
import tempfile
from collections.abc import Iterator
from pathlib import Path

from tests.support.stack import Stack


@contextlib.contextmanager
def router_and(*services: list[str], robot: str = "bench", log_dir: str | None = None, safety: bool = True,
               sim_time: bool = False) -> Iterator[tuple[int, list[subprocess.Popen]]]:
    """A router on a port it binds itself and one process per ``services`` entry (``python -m ...``
    argv), all clients of it; yields (port, [service processes]). Each process's output goes to
    ``<module>-<n>.log`` in ``log_dir`` (or the environment's ``MOBIGRASP_BENCH_LOGS``, else a
    temporary folder, named on stderr). When an actuator service (motion, base, gripper) is among
    them, the safety service is started first (its latch in that folder) and released, the
    deliberate step that starts work; with ``safety=False`` it is not (a benchmark that starts its own).
    With ``sim_time`` every service but the twin runs on the twin's clock, as a sim deployment
    runs them (the benchmark's goals then go out on that clock too: ``bus_clock``)."""
    folder = Path(log_dir or os.environ.get("MOBIGRASP_BENCH_LOGS") or tempfile.mkdtemp(prefix="mobigrasp-bench-"))
    with Stack(folder, robot, auto_safety=safety, requester="bench") as stack:
        clock = {"MOBIGRASP_USE_SIM_TIME": "1"} if sim_time else {}
        procs = [stack.start("-m", *argv, name=argv[0].rsplit(".", 1)[-1], env=clock if argv[0] != "services.sim" else {}) for argv in services]
        yield stack.port, procs


async def pick_once(bus, client, truth, seed: int, name: str, prompt, profile: str, timeout_s: float = 180.0, on_feedback=None,
                    base: bool = False, layout: str = "spread", base_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> dict:
    """One grasp goal on a freshly rebuilt world of ``seed`` (its ``layout``), judged by the twin's truth: the goal's
    ``succeeded`` with ``held``, ``name`` 5 cm up or more after the lift, not crushed. ``client``
    is a grasp ActionClient, ``truth`` a ``latest`` subscription to ``sim/truth``;
    ``on_feedback(feedback)``, a coroutine function, sees each feedback (a benchmark moving the
    object at some phase). With ``base`` (a base service runs), its map and pose start over at
    the origin after each rebuild, as the robot does (a real robot is not teleported: without this,
    its odometry would jump back, and the tracked target with it). A goal that is refused or lost is a failed pick, recorded with its
    error. The trial also reports the attempts, the peak press on the object and how far every
    other object moved (``neighbours_moved_m``, the largest), the others it crushed
    (``neighbours_crushed``: a finger or the palm landing on one), and which object rose 5 cm or more
    (``lifted_object``: the target, another, or none). ``base_pose`` (x, y, yaw; world):
    where the rebuilt world puts the robot (the base's map starts over there)."""
    import asyncio
    import math
    import time

    from common.bus import keys
    from common.bus.errors import QueryTimeout
    from common.schemas import GraspGoal, LocalizeRequest, Pose2D, SimReset

    start_pose = Pose2D(x_m=base_pose[0], y_m=base_pose[1], yaw_rad=base_pose[2])
    reset = SimReset(seed=seed, layout=layout, base_pose=start_pose)
    try:
        await bus.query(keys.SIM_RESET, reset)
    except QueryTimeout:  # a twin busy with the last pick's physics: once more, with time
        await bus.query(keys.SIM_RESET, reset, timeout_s=120.0)
    if base:  # the twin put the robot at its start: the base's map and pose start over there
        reply = await bus.query(keys.BASE_LOCALIZE, LocalizeRequest(pose=start_pose, reset_map=True))
        if not reply.accepted:
            raise RuntimeError(f"the base refused to start over at {base_pose}: {reply.reason}")
    await asyncio.sleep(2.0)  # the scene settles, frames and states flow again
    start = {o.name: o for o in (await truth.recv(timeout_s=5)).objects}
    z0 = start[name].position_m[2]
    t0 = time.monotonic()
    attempts: list = []
    follower = None
    try:
        handle = await client.send_goal(GraspGoal(prompt=prompt, profile=profile))
        if on_feedback is not None:
            async def follow() -> None:
                async for feedback in handle.feedback():
                    await on_feedback(feedback)
            follower = asyncio.ensure_future(follow())
        try:
            result = await handle.result(timeout_s=timeout_s)
        except TimeoutError:  # the pick's time is spent: the goal is canceled and waited for, so the next pick finds the arm free
            await handle.cancel(f"the benchmark's {timeout_s:g} s for this pick are spent")
            ended = await handle.result(timeout_s=60.0)
            raise TimeoutError(f"no result in {timeout_s:g} s; canceled, it ended in {ended.phase}: {ended.reason}") from None
        outcome, phase, reason, held = str(result.outcome), str(result.phase), result.reason, result.held
        attempts = [f"{a.phase}: {a.reason}" for a in result.attempts]
    except Exception as exc:
        outcome, phase, reason, held = "error", "", f"{type(exc).__name__}: {exc}", False
    finally:
        if follower is not None:
            follower.cancel()
    seconds = time.monotonic() - t0
    await asyncio.sleep(0.5)
    now = {o.name: o for o in (await truth.recv(timeout_s=5)).objects}
    after = now[name]
    lifted = after.position_m[2] - z0
    neighbours = [math.dist(now[n].position_m[:2], o.position_m[:2]) for n, o in start.items() if n != name and n in now]
    rises = {n: now[n].position_m[2] - o.position_m[2] for n, o in start.items() if n in now}
    taken = max(rises, key=lambda n: rises[n], default=None)  # what the robot brought up, whichever it was
    return {"success": bool(outcome == "succeeded" and held and lifted > 0.05 and not after.crushed), "outcome": outcome,
            "phase": phase, "reason": reason[:160], "held": bool(held), "lifted_m": round(lifted, 3), "crushed": bool(after.crushed),
            "seconds": round(seconds, 1), "attempts": len(attempts) or 1, "attempt_ends": [a[:120] for a in attempts],
            "peak_press_n": round(after.peak_press_n, 1), "peak_squeeze_n": round(after.peak_squeeze_n, 1), "moved_m": round(after.moved_m, 3),
            "neighbours_moved_m": round(max(neighbours, default=0.0), 3),
            "neighbours_crushed": sorted(n for n, o in now.items() if n != name and o.crushed and not start[n].crushed) if name in start else [],
            "lifted_object": taken if taken is not None and rises[taken] > 0.05 else None}
