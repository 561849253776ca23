"""The supervisor: starts the router and the services as child processes, restarts a crashed one
with exponential back-off, and reports every start, exit and restart on the bus
(``mg/<robot>/supervisor/events``). ``deploy/up``, ``deploy/robot`` and ``deploy/gpu-node`` run it.

It stops children in reverse order on SIGINT/SIGTERM (SIGTERM, then SIGKILL after a grace period),
the router last, so services can still say goodbye on the bus.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypedDict, Unpack

from pydantic import Field

from common.bus import keys, now_ns
from common.bus.access import IDENTITIES
from common.errors import ConfigError
from common.runtime.service import EXIT_BAD_SETTINGS, Service
from common.runtime.settings import ServiceSettings
from common.schemas import ServiceEvent
from common.schemas.health import ServiceEventKind
from common.schemas.types import clip

log = logging.getLogger("mobigrasp.supervisor")

SERVICES = ("sim", "safety", "vision", "motion", "base", "gripper", "voice", "console")
"""Every service; ``sim`` (the twin) plays the hardware in sim deployments, the default."""

NICENESS = {"sim": 5, "vision": 5, "voice": 5, "console": 5}
"""The nice value a deployment gives a service (0 when not listed): the twin and perception yield
the CPU to the safety and actuator loops (safety, motion, base, gripper)."""


@dataclass
class ChildSpec:
    """One supervised process: its name and command line (the module after ``python -m``)."""

    name: str
    argv: list[str]
    env: dict[str, str] = field(default_factory=dict)


class SupervisorSettings(ServiceSettings):
    """What to run and how to restart it."""

    services: tuple[str, ...] = Field(default=SERVICES, description="services to run, by name (the twin included: a sim deployment)")
    modules: dict[str, str] = Field(default_factory=dict, description="python module of a service not under services/ (name -> module)")
    service_args: dict[str, list[str]] = Field(default_factory=dict, description="extra command-line arguments per service")
    niceness: dict[str, int] = Field(default_factory=lambda: dict(NICENESS),
                                     description="nice value per service: the twin and perception yield the CPU to the safety "
                                     "and actuator loops (safety, motion, base, gripper), which must not starve on a busy machine")
    identities: dict[str, str] = Field(default_factory=dict, description="the bus identity of a service, where it is not the "
                                       "service's own name (the GPU box's vision is gpu-node); common/bus/access.py")
    log_dir: Path = Field(default=Path("run/logs"), description="one <name>.log per child (stdout and stderr)")
    backoff_initial_s: float = Field(default=0.5, gt=0.0, description="first restart delay, s; doubles per quick crash")
    backoff_max_s: float = Field(default=10.0, gt=0.0, description="longest restart delay, s")
    stable_after_s: float = Field(default=10.0, gt=0.0, description="a child up this long resets the back-off, s")
    max_quick_restarts: int = Field(default=8, ge=0, description="give up after this many crashes in a row, each before stable_after_s")
    stop_grace_s: float = Field(default=5.0, gt=0.0, description="SIGTERM to SIGKILL, s")


def service_child(name: str, module: str | None = None, extra: list[str] | None = None, niceness: int = 0,
                  identity: str | None = None) -> ChildSpec:
    """The child's command line; a positive ``niceness`` runs it through ``nice`` (which execs it:
    the pid stays the service's)."""
    prefix = ["nice", "-n", str(niceness)] if niceness > 0 else []
    # each service joins the bus as itself: its declarations are checked against the access table,
    # and on a secure bus it presents its own certificate
    identity = identity or (name if name in IDENTITIES else None)
    env = {"MOBIGRASP_IDENTITY": identity} if identity else {}
    return ChildSpec(name, [*prefix, sys.executable, "-m", module or f"services.{name}", *(extra or [])], env)


def own_security_dir(folder: Path, identity: str | None) -> str:
    """What a child on a secure bus gets as ``MOBIGRASP_SECURITY_DIR``: a folder with its own
    certificate and key and the CA's certificate only (``common.security.process_dir``), never the
    whole folder with every identity's key and the CA's. ``ConfigError`` for a child with no
    identity (a module of its own: name one in ``identities``) or none in ``folder``."""
    from common import security

    if not identity:
        raise ConfigError("it has no bus identity (name one in the supervisor's identities setting)")
    return str(security.process_dir(folder, identity))


async def start_process(spec: ChildSpec, log_dir: Path) -> asyncio.subprocess.Process:
    log_dir.mkdir(parents=True, exist_ok=True)
    with open(log_dir / f"{spec.name}.log", "ab") as out:
        return await asyncio.create_subprocess_exec(
            *spec.argv, stdout=out, stderr=asyncio.subprocess.STDOUT, stdin=asyncio.subprocess.DEVNULL,
            env={**os.environ, **spec.env}, start_new_session=True,
        )


async def stop_process(proc: asyncio.subprocess.Process, grace_s: float) -> int:
    """SIGTERM, wait ``grace_s``, then SIGKILL. Returns the exit code."""
    if proc.returncode is None:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signal.SIGTERM)
        try:
            await asyncio.wait_for(proc.wait(), grace_s)
        except asyncio.TimeoutError:
            with contextlib.suppress(ProcessLookupError):
                proc.kill()
            await proc.wait()
    return proc.returncode  # type: ignore[return-value]


class _EventFields(TypedDict, total=False):
    """The optional fields of a ``ServiceEvent``, as ``SupervisorService._event`` takes them."""

    pid: int | None
    exit_code: int | None
    backoff_s: float
    detail: str


class SupervisorService(Service[SupervisorSettings]):
    """Runs and restarts the services of this machine."""

    name = "supervisor"
    settings_type = SupervisorSettings

    async def run(self) -> None:
        unknown = set(self.settings.services) - set(SERVICES) - set(self.settings.modules)
        if unknown:
            raise ConfigError(f"unknown services {sorted(unknown)}; known: {SERVICES} and settings.modules")
        self._events = self.bus.publisher(keys.SUPERVISOR_EVENTS)
        self.processes: dict[str, asyncio.subprocess.Process] = {}
        self._restarts: dict[str, int] = {}
        sim_deployment = "sim" in self.settings.services
        for name in self.settings.services:
            spec = service_child(name, self.settings.modules.get(name), self.settings.service_args.get(name), self.settings.niceness.get(name, 0),
                                 self.settings.identities.get(name))
            if sim_deployment and name != "sim":  # the twin plays the hardware: everyone runs on its clock
                spec.env["MOBIGRASP_USE_SIM_TIME"] = "1"
            if self.bus.config.security_dir is not None:
                try:
                    spec.env["MOBIGRASP_SECURITY_DIR"] = own_security_dir(self.bus.config.security_dir, spec.env.get("MOBIGRASP_IDENTITY"))
                except (ConfigError, OSError) as exc:  # that child cannot join the bus; the others can
                    self._event(name, "gave_up", 0, detail=f"no certificate to hand it: {exc}")
                    self.set_health("degraded", f"{name} has no certificate")
                    continue
            self.tasks.create_task(self._keep_running(spec), name=f"child-{name}")
        self.resources.push_async_callback(self._stop_all)
        self.set_health("ready", f"supervising {', '.join(self.settings.services)}")

    def _event(self, service: str, event: ServiceEventKind, restarts: int, **fields: Unpack[_EventFields]) -> None:
        fields["detail"] = clip(str(fields.get("detail", "")))
        self._events.put(ServiceEvent(stamp_ns=now_ns(), service=service, event=event, restarts=restarts, **fields))
        log.info("child %s", event, extra={"child": service, "restarts": restarts, **fields})

    async def _keep_running(self, spec: ChildSpec) -> None:
        s = self.settings
        restarts = quick = 0
        while True:
            proc = await start_process(spec, s.log_dir)
            self.processes[spec.name] = proc
            self._event(spec.name, "started", restarts, pid=proc.pid)
            started = time.monotonic()
            code = await proc.wait()
            ran_s = time.monotonic() - started
            self._event(spec.name, "exited", restarts, pid=proc.pid, exit_code=code, detail=f"ran {ran_s:.1f} s")
            quick = 0 if ran_s >= s.stable_after_s else quick + 1
            if code == EXIT_BAD_SETTINGS:  # a restart would fail the same way
                self._event(spec.name, "gave_up", restarts, exit_code=code, detail="bad settings (see its log); not restarted")
                self.set_health("degraded", f"{spec.name} has bad settings")
                return
            if quick > s.max_quick_restarts:
                self._event(spec.name, "gave_up", restarts, exit_code=code, detail=f"{quick} crashes in a row")
                self.set_health("degraded", f"gave up on {spec.name}")
                return
            backoff = min(s.backoff_initial_s * 2 ** max(quick - 1, 0), s.backoff_max_s)
            restarts += 1
            self._restarts[spec.name] = restarts
            counts = ", ".join(f"{n}={c}" for n, c in sorted(self._restarts.items()))
            self.set_health("ready", f"supervising {', '.join(s.services)}; restarts: {counts}")
            self._event(spec.name, "restarting", restarts, backoff_s=backoff)
            await asyncio.sleep(backoff)

    async def _stop_all(self) -> None:
        for name in reversed(list(self.processes)):
            proc = self.processes[name]
            if proc.returncode is None:
                code = await stop_process(proc, self.settings.stop_grace_s)
                with contextlib.suppress(Exception):
                    self._event(name, "stopped", 0, pid=proc.pid, exit_code=code)


async def wait_for_port(host: str, port: int, timeout_s: float) -> None:
    """Wait until something accepts TCP connections on host:port (the router is up)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            _, writer = await asyncio.open_connection(host, port)
            writer.close()
            return
        except OSError:
            if time.monotonic() > deadline:
                raise TimeoutError(f"nothing listens on {host}:{port} after {timeout_s} s") from None
            await asyncio.sleep(0.05)


ROUTER_RESTART_MAX_DELAY_S = 1.0
"""The longest pause before restarting the router: with its start-up it is back within 2 s."""


class _RouterKeeper:
    """The router, kept running: restarted at once when it exits unasked (after 0.1 s pauses once
    it crashes quickly again and again, a port that does not bind yet, say; never more than
    ``ROUTER_RESTART_MAX_DELAY_S``), never given up on. While it is down the services' clients
    retry their connect endpoint by themselves, and the safety rule (no safety/state for 0.3 s)
    stops every actuator."""

    def __init__(self, spec: ChildSpec, settings: SupervisorSettings, endpoints: tuple[str, ...], supervisor) -> None:
        self.spec = spec
        self.settings = settings
        self.endpoints = endpoints
        host, _, port = endpoints[0].partition("/")[2].rpartition(":")
        self.host, self.port = host.strip("[]"), int(port)
        self._supervisor = supervisor  # () -> the running SupervisorService or None
        self.proc: asyncio.subprocess.Process | None = None
        self.restarts = 0
        self._stopping = False
        self._task: asyncio.Task | None = None
        self._reports: set[asyncio.Task] = set()

    async def start(self) -> None:
        self.proc = await start_process(self.spec, self.settings.log_dir)
        await wait_for_port(self.host, self.port, 10.0)
        log.info("router started", extra={"pid": self.proc.pid, "listen": ",".join(self.endpoints)})
        self._task = asyncio.create_task(self._keep(), name="router-keeper")

    async def _up(self, proc: asyncio.subprocess.Process, timeout_s: float = 10.0) -> bool:
        """Wait until the router accepts connections; False if it exited first or never did."""
        deadline = time.monotonic() + timeout_s
        while proc.returncode is None and time.monotonic() < deadline:
            try:
                _, writer = await asyncio.open_connection(self.host, self.port)
                writer.close()
                return True
            except OSError:
                await asyncio.sleep(0.05)
        return False

    async def _keep(self) -> None:
        s = self.settings
        quick = 0
        assert self.proc is not None
        started = time.monotonic()
        while True:
            proc = self.proc
            code = await proc.wait()
            if self._stopping:
                return
            ran_s = time.monotonic() - started
            quick = 0 if ran_s >= s.stable_after_s else quick + 1
            delay = 0.0 if quick <= 1 else (0.1 if quick <= 10 else ROUTER_RESTART_MAX_DELAY_S)
            self.restarts += 1
            log.warning("router exited; restarting", extra={"child": "router", "pid": proc.pid, "exit_code": code,
                                                             "ran_s": round(ran_s, 3), "restarts": self.restarts, "backoff_s": delay})
            if delay:
                await asyncio.sleep(delay)
            self.proc = await start_process(self.spec, s.log_dir)
            started = time.monotonic()
            if await self._up(self.proc):
                log.info("router restarted", extra={"child": "router", "pid": self.proc.pid, "restarts": self.restarts,
                                                    "listen": ",".join(self.endpoints)})
                task = asyncio.create_task(self._report(self.proc.pid, self.restarts))
                self._reports.add(task)
                task.add_done_callback(self._reports.discard)
            elif self.proc.returncode is None:
                log.error("restarted router does not listen", extra={"child": "router", "pid": self.proc.pid, "port": self.port})

    async def _report(self, pid: int, restarts: int) -> None:
        """A ServiceEvent on the supervisor's bus once its client has had time to reconnect
        (zenoh clients retry every second or so): best effort, the log has it anyway."""
        await asyncio.sleep(1.5)
        supervisor = self._supervisor()
        if supervisor is None or getattr(supervisor, "_events", None) is None:
            return
        with contextlib.suppress(Exception):
            supervisor._events.put(ServiceEvent(stamp_ns=now_ns(), service="router", event="started", restarts=restarts, pid=pid))

    async def stop(self) -> None:
        """Stop it for good (after the services): no restart from here on."""
        self._stopping = True
        for task in (self._task, *self._reports):
            if task is not None:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await task
        if self.proc is not None:
            await stop_process(self.proc, self.settings.stop_grace_s)


async def run_up(settings: SupervisorSettings, bus_config, *, with_router: bool, listen: tuple[str, ...]) -> int:
    """Start the router (optionally) and keep it running, then supervise the services until a signal."""
    from common.runtime.service import serve

    running: list[SupervisorService] = []

    class _Supervisor(SupervisorService):
        async def run(self) -> None:
            await super().run()
            running.append(self)  # the router keeper reports a restart on this one's bus

    router = None
    if with_router:
        endpoints = tuple(listen or bus_config.connect)
        argv = [sys.executable, "-m", "common.bus.router"]
        for endpoint in endpoints:
            argv += ["--listen", endpoint]
        env = {}
        if bus_config.security_dir is not None:
            from common.security import ROUTER

            env["MOBIGRASP_SECURITY_DIR"] = own_security_dir(bus_config.security_dir, ROUTER)
        router = _RouterKeeper(ChildSpec("router", argv, env), settings, endpoints, lambda: running[0] if running else None)
    try:
        if router is not None:
            await router.start()
        return await serve(_Supervisor, settings, bus_config)
    finally:
        if router is not None:
            await router.stop()
