"""For the benchmarks: a free loopback port, and a router plus service processes on it that are
always stopped afterwards (SIGTERM, then SIGKILL after 10 s)."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

from common.bus import BusConfig
from common.runtime.safety import release_blocking

ROOT = Path(__file__).resolve().parent.parent
ACTUATORS = ("services.motion", "services.base", "services.gripper")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def router_and(*services: list[str], robot: str = "bench", log_dir: str | None = None, safety: bool = True) -> Iterator[tuple[int, list[subprocess.Popen]]]:
    """A router on a free port and one process per ``services`` entry (``python -m ...`` argv),
    all clients of it; yields (port, [service processes]). With ``log_dir`` (or the environment's
    ``MOBIGRASP_BENCH_LOGS``) each process's output goes to ``<module>.log`` there. When an actuator
    service (motion, base, gripper) is among them, the safety service is started first (its latch
    in a temporary folder) and released, the deliberate step that starts work; with
    ``safety=False`` it is not started (a benchmark that starts its own)."""
    port = free_port()
    env = {**os.environ, "MOBIGRASP_ROBOT": robot, "MOBIGRASP_ZENOH_CONNECT": f"tcp/127.0.0.1:{port}",
           "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    log_dir = log_dir or os.environ.get("MOBIGRASP_BENCH_LOGS")

    def start(argv: list[str]) -> subprocess.Popen:
        out = subprocess.DEVNULL
        if log_dir:
            Path(log_dir).mkdir(parents=True, exist_ok=True)
            out = open(Path(log_dir) / f"{argv[0].rsplit('.', 1)[-1]}.log", "ab")
        try:
            return subprocess.Popen([sys.executable, "-m", *argv], stdout=out, stderr=subprocess.STDOUT, cwd=ROOT, env=env)
        finally:
            if out is not subprocess.DEVNULL:
                out.close()

    procs = [start(["common.bus.router", "--listen", f"tcp/127.0.0.1:{port}"])]
    try:
        if safety and any(argv[0] in ACTUATORS for argv in services):
            state_dir = tempfile.mkdtemp(prefix="mobigrasp-safety-")
            procs.append(start(["services.safety", "--set", f"state_dir={state_dir}"]))
            release_blocking(BusConfig(robot=robot, connect=(f"tcp/127.0.0.1:{port}",)), "bench", "the benchmark starts work")
        first = len(procs)
        procs += [start(argv) for argv in services]
        yield port, procs[first:]
    finally:
        for proc in reversed(procs):
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
