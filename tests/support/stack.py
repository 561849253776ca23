"""The one launcher of the test and benchmark stacks, and the waits that go with it.

``Stack`` starts a router that binds a free port itself and reports it (``--listen
tcp/127.0.0.1:0``; the router prints the port it got, so no port is probed and released first),
then service processes from the supervisor's child specs (``service_child``: the command line a
deployment runs), each one's output in ``<name>-<n>.log`` under its folder. Starting an actuator
service (motion, base, gripper) starts the safety service first and releases it, the deliberate
step that starts work, unless the caller started safety itself. ``stop_all`` stops the children in
reverse order, the router last: SIGTERM to each process group, SIGKILL after a grace period.

The tests' ``procs`` fixture (``tests/conftest.py``) and the benchmarks (``bench/stack.py``) both
run on it; ``grasp_stack`` brings up the twin, vision, gripper and motion for a grasp.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from common.bus import Bus, BusConfig, keys
from common.bus.access import OPERATOR
from common.bus.router import READY
from common.runtime.supervisor import NICENESS, SERVICES, ChildSpec, service_child

ROOT = Path(__file__).resolve().parents[2]
ACTUATORS = ("services.motion", "services.base", "services.gripper")


class Stack:
    """A router and service processes for one test or benchmark run (see the module)."""

    def __init__(self, log_dir: Path, robot: str, env: Mapping[str, str] | None = None, stop_grace_s: float = 5.0,
                 auto_safety: bool = True, requester: str = "test", security: Path | None = None) -> None:
        self.log_dir = Path(log_dir)
        self.auto_safety, self.requester = auto_safety, requester
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.robot = robot
        self.stop_grace_s = stop_grace_s
        base = {k: v for k, v in (os.environ if env is None else env).items() if not k.startswith("MOBIGRASP_")}
        # a console a test's deployment starts listens on a free port
        self.env: dict[str, str] = {**base, "MOBIGRASP_ROBOT": robot, "PYTHONUNBUFFERED": "1", "MOBIGRASP_CONSOLE_HTTP_PORT": "0"}
        level = os.environ.get("MOBIGRASP_TEST_LOG_LEVEL")  # debugging a run: every service's logs at this level
        if level:
            self.env.update({f"MOBIGRASP_{name.upper()}_LOG_LEVEL": level for name in SERVICES})
        self.security = security
        """A folder of ``mobigrasp security init``: mutual TLS and the router's ACL; the test itself is the operator."""
        if security is not None:
            self.env["MOBIGRASP_SECURITY_DIR"] = str(security)
        self._procs: list[subprocess.Popen] = []
        self.router: subprocess.Popen | None = None
        self.port = 0
        self.safety: subprocess.Popen | None = None

    # ----------------------------------------------------------------------------- the router
    def start_router(self, timeout_s: float = 20.0) -> int:
        """The router on a port it binds itself; returns the port, once it listens there."""
        if self.router is not None:
            raise RuntimeError("the stack's router is started already (entering the stack starts it)")
        log = open(self.log_dir / "router.log", "wb")
        proc = subprocess.Popen([sys.executable, "-m", "common.bus.router", "--listen", f"{self.scheme}/127.0.0.1:0"], cwd=ROOT, env=self.env,
                                stdout=subprocess.PIPE, stderr=log, stdin=subprocess.DEVNULL, start_new_session=True, text=True)
        log.close()
        self.router = proc
        deadline = time.monotonic() + timeout_s
        assert proc.stdout is not None
        line = ""
        while time.monotonic() < deadline:  # the router prints nothing else on stdout
            line = proc.stdout.readline()
            if line.startswith(READY) or not line:
                break
        if not line.startswith(READY):
            self._stop(proc)
            raise RuntimeError(f"the router did not report its port (exit {proc.poll()}); see {self.log_dir / 'router.log'}")
        self.port = int(line.removeprefix(READY).strip().split(",")[0].rsplit(":", 1)[1])
        self.env["MOBIGRASP_ZENOH_CONNECT"] = self.endpoint
        return self.port

    @property
    def scheme(self) -> str:
        return "tcp" if self.security is None else "tls"

    @property
    def endpoint(self) -> str:
        if not self.port:
            raise RuntimeError("the stack's router is not started")
        return f"{self.scheme}/127.0.0.1:{self.port}"

    @property
    def bus_config(self) -> BusConfig:
        if self.security is not None:
            return self.config_as(OPERATOR)
        return BusConfig(robot=self.robot, connect=(self.endpoint,))

    def config_as(self, identity: str) -> BusConfig:
        """The bus as ``identity`` (its certificate, on a secure stack)."""
        return BusConfig(robot=self.robot, connect=(self.endpoint,), identity=identity, security_dir=self.security)

    # ----------------------------------------------------------------------------- services
    def start_safety(self, release: bool = True, *extra: str) -> subprocess.Popen:
        """The safety service (its latch kept under the stack's folder), released unless ``release`` is False."""
        from common.runtime.safety import release_blocking

        self.safety = self.spawn(service_child("safety", extra=["--set", f"state_dir={self.log_dir / 'safety'}", *extra]))
        if release:
            release_blocking(self.bus_config, self.requester, f"the {self.requester} starts work")
        return self.safety

    def service(self, name: str, *extra: str, env: Mapping[str, str] | None = None, log_name: str | None = None) -> subprocess.Popen:
        """The service ``name`` with the command line a deployment gives it (its niceness
        included: on a busy machine the actuator loops get the CPU first, as deployed), plus ``extra``."""
        spec = service_child(name, extra=list(extra), niceness=NICENESS.get(name, 0))
        spec.name = log_name or name
        spec.env.update(env or {})
        return self.start_spec(spec)

    def start(self, *args: str, name: str | None = None, env: Mapping[str, str] | None = None) -> subprocess.Popen:
        """``python ARGS...`` (``"-m", "services.vision", "--set", ...``) as a child of the stack; a
        service (``-m services.<name>``) starts as ``service`` starts it."""
        if len(args) > 1 and args[0] == "-m" and args[1].startswith("services.") and args[1].removeprefix("services.") in SERVICES:
            return self.service(args[1].removeprefix("services."), *args[2:], env=env, log_name=name)
        name = name or (args[1].replace(".", "_") if len(args) > 1 else "proc")
        return self.start_spec(ChildSpec(name, [sys.executable, *args], dict(env or {})))

    def start_spec(self, spec: ChildSpec) -> subprocess.Popen:
        module = spec.argv[spec.argv.index("-m") + 1] if "-m" in spec.argv else ""
        if self.auto_safety and self.safety is None and module in ACTUATORS:
            self.start_safety()
        return self.spawn(spec)

    def spawn(self, spec: ChildSpec) -> subprocess.Popen:
        if not self.port:
            raise RuntimeError(f"start the router before {spec.name}")
        log = open(self.log_dir / f"{spec.name}-{len(self._procs)}.log", "wb")
        proc = subprocess.Popen(spec.argv, cwd=ROOT, env={**self.env, **spec.env}, stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)
        proc.log_path = Path(log.name)  # type: ignore[attr-defined]
        log.close()
        self._procs.append(proc)
        return proc

    # ----------------------------------------------------------------------------- the end
    def stop_all(self) -> None:
        """Every child, newest first, then the router."""
        for proc in reversed(self._procs):
            _signal(proc, signal.SIGTERM)
        deadline = time.monotonic() + self.stop_grace_s
        for proc in self._procs:
            try:
                proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                _signal(proc, signal.SIGKILL)
                proc.wait()
        self._procs.clear()
        if self.router is not None:
            self._stop(self.router)
            self.router = None

    def _stop(self, proc: subprocess.Popen) -> None:
        _signal(proc, signal.SIGTERM)
        try:
            proc.wait(self.stop_grace_s)
        except subprocess.TimeoutExpired:
            _signal(proc, signal.SIGKILL)
            proc.wait()
        if proc.stdout is not None:
            proc.stdout.close()

    def __enter__(self) -> Stack:
        if not self.port:
            self.start_router()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop_all()


def _signal(proc: subprocess.Popen, sig: int) -> None:
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            pass


# --------------------------------------------------------------------------------- waits
def free_port() -> int:
    """A port free now, for what must be told its port before it starts (a supervisor's router
    that keeps one port across restarts, an HTTP server); a router of ``Stack`` picks its own."""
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


async def wait_alive(bus: Bus, service: str, timeout_s: float = 15.0) -> str:
    """Wait until a liveliness token of ``service`` appears; returns its key."""
    with bus.watch_liveliness(keys.ALIVE.wildcard(bus.robot, service=service)) as watch:
        while True:
            sample = await watch.next_raw(timeout_s)
            if not sample.deleted:
                return sample.key


async def recv_until(sub: Any, predicate: Any, timeout_s: float = 8.0) -> Any:
    """The first sample from ``sub`` for which ``predicate`` holds; TimeoutError with the last one."""
    deadline = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < deadline:
        last = await sub.recv(timeout_s=timeout_s)
        if predicate(last):
            return last
    raise TimeoutError(f"no such sample in {timeout_s} s; last {last}")


async def drain(sub: Any, quiet_s: float = 0.3) -> list:
    """Every sample ``sub`` delivers until it has been quiet for ``quiet_s``."""
    out = []
    while True:
        try:
            out.append(await sub.recv(timeout_s=quiet_s))
        except TimeoutError:
            return out


# --------------------------------------------------------------------------------- the grasp stack
async def grasp_stack(bus: Bus, stack: Stack, seed: int, lidar: bool = False, sim_time: bool = False,
                      motion: tuple[str, ...] = ()) -> dict[str, subprocess.Popen]:
    """The twin, vision, gripper and motion, up and ready (the gripper fault-free, a wrist frame in);
    with ``sim_time`` every service runs on the twin's clock, as the supervisor runs a sim
    deployment (then the caller's goals go out on that clock too: ``bus_clock``); ``motion``:
    more arguments for the motion service (``--set search=true``)."""
    env = {"MOBIGRASP_USE_SIM_TIME": "1"} if sim_time else None
    running = {
        "sim": stack.start("-m", "services.sim", "--set", f"seed={seed}", "--set", f"lidar_hz={40 if lidar else 0}", name="sim"),
        "vision": stack.start("-m", "services.vision", name="vision", env=env),
        "gripper": stack.start("-m", "services.gripper", name="gripper", env=env),
        "motion": stack.start("-m", "services.motion", *motion, name="motion", env=env),
    }
    for name in running:
        await wait_alive(bus, name, timeout_s=40)
    await recv_until(bus.subscribe(keys.GRIPPER_STATE), lambda s: not s.faults, timeout_s=15)
    await bus.subscribe(keys.CAMERA_RGBD, camera="wrist").recv(timeout_s=15)
    return running


async def object_truth(bus: Bus, name: str) -> Any:
    """The twin's ground truth of object ``name`` now (``SimGroundTruth``'s entry)."""
    truth = await bus.subscribe(keys.SIM_TRUTH).recv(timeout_s=5)
    return next(o for o in truth.objects if o.name == name)
