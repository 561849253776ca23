"""Shared fixtures: a Python-hosted zenoh router on a free loopback port, bus configs pointing at
it, and child processes that are always cleaned up. Multicast scouting is off everywhere."""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")  # the twin renders headless on the CPU; set before mujoco loads

from common.bus import Bus, BusConfig  # noqa: E402

# hypothesis's pytest plugin imports this module at the session's end, through pytest's assertion
# rewriter (an ast.parse); CPython 3.11's ast.parse can then fail with "AST constructor recursion
# depth mismatch" (an INTERNALERROR after all tests ran). Imported here, at collection, it is parsed
# before any test starts a thread.
import hypothesis.internal.observability  # noqa: E402, F401

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_port(port: int, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.02)
    raise TimeoutError(f"nothing listens on 127.0.0.1:{port}")


ACTUATORS = ("services.motion", "services.base", "services.gripper")


class Procs:
    """Child processes of a test; all are killed at teardown. Starting an actuator service starts
    the safety service first and releases it (the deliberate step that starts work), unless the
    test started safety itself (``start_safety``)."""

    def __init__(self, env: dict[str, str], log_dir: Path) -> None:
        self.env = env
        self.log_dir = log_dir
        self._procs: list[subprocess.Popen] = []
        self.safety: subprocess.Popen | None = None

    def start_safety(self, release: bool = True, *extra: str) -> subprocess.Popen:
        """The safety service (its latch kept under the test's folder), released unless ``release`` is False."""
        from common.runtime.safety import release_blocking

        self.safety = self.start("-m", "services.safety", "--set", f"state_dir={self.log_dir / 'safety'}", *extra, name="safety")
        if release:
            config = BusConfig(robot=self.env["MOBIGRASP_ROBOT"], connect=(self.env["MOBIGRASP_ZENOH_CONNECT"],))
            release_blocking(config, "test", "the test starts work")
        return self.safety

    def start(self, *args: str, name: str | None = None, env: dict[str, str] | None = None) -> subprocess.Popen:
        if self.safety is None and len(args) > 1 and args[0] == "-m" and args[1] in ACTUATORS:
            self.start_safety()
        name = name or (args[1].replace(".", "_") if len(args) > 1 else "proc")
        log = open(self.log_dir / f"{name}-{len(self._procs)}.log", "wb")
        proc = subprocess.Popen(
            [sys.executable, *args], cwd=ROOT, env={**self.env, **(env or {})},
            stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True,
        )
        proc.log_path = Path(log.name)  # type: ignore[attr-defined]
        log.close()
        self._procs.append(proc)
        return proc

    def stop_all(self) -> None:
        for proc in reversed(self._procs):
            if proc.poll() is None:
                with _suppress():
                    os.killpg(proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + 5
        for proc in self._procs:
            try:
                proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                with _suppress():
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()


class _suppress:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return exc[0] is not None and issubclass(exc[0], ProcessLookupError)


@pytest.fixture
def robot() -> str:
    """A robot name of its own per test, so tests never see each other's samples."""
    return f"t{uuid.uuid4().hex[:8]}"


@pytest.fixture
def router_port(tmp_path: Path) -> Iterator[int]:
    port = free_port()
    env = {**os.environ, "MOBIGRASP_ZENOH_LISTEN": f"tcp/127.0.0.1:{port}"}
    log = open(tmp_path / "router.log", "wb")
    proc = subprocess.Popen([sys.executable, "-m", "common.bus.router"], cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        wait_port(port)
        yield port
    finally:
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()


@pytest.fixture
def bus_config(router_port: int, robot: str) -> BusConfig:
    return BusConfig(robot=robot, connect=(f"tcp/127.0.0.1:{router_port}",))


@pytest.fixture
def child_env(router_port: int, robot: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MOBIGRASP_")}
    env.update(MOBIGRASP_ROBOT=robot, MOBIGRASP_ZENOH_CONNECT=f"tcp/127.0.0.1:{router_port}", PYTHONUNBUFFERED="1",
               MOBIGRASP_CONSOLE_HTTP_PORT="0")  # a console a test's deployment starts listens on a free port
    return env


@pytest.fixture
def procs(child_env: dict[str, str], tmp_path: Path) -> Iterator[Procs]:
    p = Procs(child_env, tmp_path)
    try:
        yield p
    finally:
        p.stop_all()


@pytest.fixture
async def bus(bus_config: BusConfig):
    b = await Bus.open(bus_config, retry_until_s=5.0)
    try:
        yield b
    finally:
        await b.close()


async def wait_alive(bus: Bus, service: str, timeout_s: float = 15.0) -> str:
    """Wait until a liveliness token of ``service`` appears; returns its key."""
    from common.bus import keys

    with bus.watch_liveliness(keys.ALIVE.wildcard(bus.robot, service=service)) as watch:
        while True:
            sample = await watch.next_raw(timeout_s)
            if not sample.deleted:
                return sample.key


async def recv_until(sub, predicate, timeout_s: float = 8.0):
    """The first sample from ``sub`` for which ``predicate`` holds; TimeoutError with the last one."""
    deadline = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < deadline:
        last = await sub.recv(timeout_s=timeout_s)
        if predicate(last):
            return last
    raise TimeoutError(f"no such sample in {timeout_s} s; last {last}")


async def drain(sub, quiet_s: float = 0.3) -> list:
    """Every sample ``sub`` delivers until it has been quiet for ``quiet_s``."""
    out = []
    while True:
        try:
            out.append(await sub.recv(timeout_s=quiet_s))
        except TimeoutError:
            return out
