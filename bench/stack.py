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
def router_and(*services: list[str], robot: str = "bench", log_dir: str | None = None, safety: bool = True) -> Iterator[tuple[int, list[subprocess.Popen]]]:
    """A router on a port it binds itself and one process per ``services`` entry (``python -m ...``
    argv), all clients of it; yields (port, [service processes]). Each process's output goes to
    ``<module>-<n>.log`` in ``log_dir`` (or the environment's ``MOBIGRASP_BENCH_LOGS``, else a
    temporary folder, named on stderr). When an actuator service (motion, base, gripper) is among
    them, the safety service is started first (its latch in that folder) and released, the
    deliberate step that starts work; with ``safety=False`` it is not (a benchmark that starts its own)."""
    folder = Path(log_dir or os.environ.get("MOBIGRASP_BENCH_LOGS") or tempfile.mkdtemp(prefix="mobigrasp-bench-"))
    with Stack(folder, robot, auto_safety=safety, requester="bench") as stack:
        procs = [stack.start("-m", *argv, name=argv[0].rsplit(".", 1)[-1]) for argv in services]
        yield stack.port, procs


async def pick_once(bus, client, truth, seed: int, name: str, prompt, profile: str, timeout_s: float = 180.0) -> dict:
    """One grasp goal on a freshly rebuilt world of ``seed``, judged by the twin's truth: the goal's
    ``succeeded`` with ``held``, ``name`` 5 cm up or more after the lift, not crushed. ``client``
    is a grasp ActionClient, ``truth`` a ``latest`` subscription to ``sim/truth``. A goal that is
    refused or lost is a failed pick, recorded with its error."""
    import asyncio
    import time

    from common.bus import keys
    from common.schemas import GraspGoal, SimReset

    await bus.query(keys.SIM_RESET, SimReset(seed=seed))
    await asyncio.sleep(2.0)  # the scene settles, frames and states flow again
    z0 = next(o for o in (await truth.recv(timeout_s=5)).objects if o.name == name).position_m[2]
    t0 = time.monotonic()
    try:
        result = await (await client.send_goal(GraspGoal(prompt=prompt, profile=profile))).result(timeout_s=timeout_s)
        outcome, phase, reason, held = str(result.outcome), str(result.phase), result.reason, result.held
    except Exception as exc:
        outcome, phase, reason, held = "error", "", f"{type(exc).__name__}: {exc}", False
    seconds = time.monotonic() - t0
    await asyncio.sleep(0.5)
    after = next(o for o in (await truth.recv(timeout_s=5)).objects if o.name == name)
    lifted = after.position_m[2] - z0
    return {"success": bool(outcome == "succeeded" and held and lifted > 0.05 and not after.crushed), "outcome": outcome,
            "phase": phase, "reason": reason[:160], "held": bool(held), "lifted_m": round(lifted, 3), "crushed": bool(after.crushed),
            "seconds": round(seconds, 1)}
