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
