"""The service runtime: one asyncio process per service, owning its tasks in a TaskGroup and its
resources in an AsyncExitStack, with a liveliness token, a heartbeat and a graceful stop.

A service subclasses :class:`Service`, sets ``name`` and ``settings_type``, and implements
``run()``: it declares its publishers/subscribers on ``self.bus`` and starts its loops with
``self.tasks.create_task``, then returns (its tasks keep going); the liveliness token is declared
when it returns, so a live token means the service's keys are declared. A crash in
any task tears the whole process down (exit code 1) so the supervisor restarts it.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import signal
import socket
import time
from typing import Any, ClassVar, Generic, TypeVar

from common.bus import Bus, BusConfig, keys, now_ns
from common.errors import ConfigError
from common.runtime.clock import SimTimeClock, WallClock
from common.runtime.settings import ServiceSettings
from common.schemas import Heartbeat, Probe
from common.schemas.health import ServiceState
from common.schemas.types import ADDRESS_MAX, clip

log = logging.getLogger("mobigrasp.runtime")

EXIT_OK, EXIT_CRASH, EXIT_BAD_SETTINGS, EXIT_NO_ROUTER = 0, 1, 2, 3
"""A service process's exit codes. Bad settings include those found only when the service builds
its drivers and models (an unknown driver, a missing checkpoint): the supervisor does not restart
a service that exits with it, since a restart cannot fix it."""

S = TypeVar("S", bound=ServiceSettings)
VERSION = "0.1.0"


class _Stop(Exception):
    """Raised inside the task group to stop every task on a signal."""


def default_instance() -> str:
    host = "".join(c if c.isalnum() or c in "-_" else "-" for c in socket.gethostname())[:40] or "host"
    return f"{host}-{os.getpid()}"


class Service(Generic[S]):
    """Base class of every mobigrasp service process."""

    name: ClassVar[str]
    settings_type: ClassVar[type[ServiceSettings]] = ServiceSettings

    def __init__(self, settings: S, bus: Bus, tasks: asyncio.TaskGroup, resources: contextlib.AsyncExitStack) -> None:
        self.settings = settings
        self.bus = bus
        self.tasks = tasks
        self.resources = resources
        self._state: ServiceState = "starting"
        self._detail = ""
        self._devices: dict[str, tuple[bool, str]] = {}
        self.clock: WallClock | SimTimeClock = SimTimeClock(bus) if settings.use_sim_time else WallClock()
        """The service's time source: ``self.clock.now_ns()`` for every stamp and timeout."""

    def set_health(self, state: ServiceState, detail: str = "") -> None:
        """What the next heartbeat reports (``ready``, ``degraded`` with a reason, ``fault``); a
        detail longer than the heartbeat's field is cut there, with an ellipsis."""
        if state != self._state:  # a detail may change every cycle (a measured rtt): not logged
            log.info("health", extra={"state": state, "detail": detail})
        self._state, self._detail = state, detail

    @property
    def health(self) -> tuple[ServiceState, str]:
        """The state and detail set by the service, with any quiet device making it degraded."""
        quiet = [text for ok, text in self._devices.values() if not ok]
        if not quiet or self._state in ("starting", "stopping", "fault"):
            return self._state, self._detail
        return "degraded", "; ".join(x for x in (*quiet, self._detail) if x)

    def device_health(self, name: str, ok: bool, detail: str = "") -> None:
        """Record whether a device (a driver's stream) delivers; a quiet one degrades the service."""
        if self._devices.get(name, (None,))[0] != ok:
            log.info("device", extra={"device": name, "ok": ok, "detail": detail})
        self._devices[name] = (ok, detail)

    async def run(self) -> None:
        """Set the service up and start its tasks."""
        raise NotImplementedError(f"{type(self).__name__}.run")


class _Heartbeat:
    """Publishes the service's :class:`Heartbeat`, with the rates of what it published since the
    last one."""

    def __init__(self, service: Service, instance: str) -> None:
        self._service = service
        self._instance = instance
        self._pub = service.bus.publisher(keys.HEARTBEAT, service=service.name, instance=instance)
        self._started = time.monotonic()
        self._sequence = 0
        self._last_counts: dict[str, int] = {}
        self._last_t = self._started
        self._host = clip(socket.gethostname(), ADDRESS_MAX)

    def send(self) -> None:
        now = time.monotonic()
        counts = self._service.bus.publish_counts()
        dt = max(now - self._last_t, 1e-6)
        rates = {k: round((v - self._last_counts.get(k, 0)) / dt, 2) for k, v in counts.items() if k != self._pub.key}
        self._last_counts, self._last_t = counts, now
        state, detail = self._service.health
        self._pub.put(Heartbeat(
            stamp_ns=now_ns(), sequence=self._sequence, service=self._service.name, instance=self._instance,
            state=state, host=self._host, pid=os.getpid(), uptime_s=now - self._started,
            period_s=self._service.settings.heartbeat_period_s, version=VERSION, rates_hz=rates, detail=clip(detail),
        ))
        self._sequence += 1

    async def loop(self) -> None:
        while True:
            self.send()
            await asyncio.sleep(self._service.settings.heartbeat_period_s)


def _answer_probes(bus: Bus, name: str) -> Any:
    """Echo round-trip probes (``mobigrasp ping``): by query, and pub/sub ping -> pong. Declares
    both at once and returns the pub/sub loop to run as a task."""

    async def echo(probe: Probe) -> Probe:
        return probe

    bus.serve(keys.PROBE_QUERY, echo, service=name)
    pong = bus.publisher(keys.PROBE_PONG, service=name)
    pings = bus.subscribe(keys.PROBE_PING, service=name)

    async def relay() -> None:
        async for probe in pings:
            pong.put(probe)

    return relay()


async def serve(service_cls: type[Service[S]], settings: S, bus_config: BusConfig) -> int:
    """Run one service until SIGINT/SIGTERM (exit 0), a crash (exit 1) or a configuration error
    raised while it starts its drivers (exit 2)."""
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    instance = settings.instance or default_instance()
    async with contextlib.AsyncExitStack() as resources:
        bus = await Bus.open(bus_config, retry_until_s=settings.connect_retry_s)
        resources.push_async_callback(bus.close)
        log.info("service starting", extra={"instance": instance, "robot": bus.robot, "connect": ",".join(bus_config.connect),
                                               "identity": bus_config.identity, "security_dir": str(bus_config.security_dir or "")})
        service: Service[S] | None = None
        heartbeat: _Heartbeat | None = None
        crashed = False
        bad_settings = False

        async def wait_stop() -> None:
            await stop.wait()
            raise _Stop

        try:
            async with asyncio.TaskGroup() as tasks:
                service = service_cls(settings, bus, tasks, resources)
                tasks.create_task(wait_stop(), name="stop")
                if isinstance(service.clock, SimTimeClock):
                    tasks.create_task(service.clock.follow(), name="sim-clock")
                heartbeat = _Heartbeat(service, instance)
                tasks.create_task(heartbeat.loop(), name="heartbeat")
                tasks.create_task(_answer_probes(bus, service_cls.name), name="probes")  # declared now
                await service.run()
                # The token goes up once run() has declared the service's keys: alive means serving.
                bus.declare_token(keys.ALIVE.key(bus.robot, service=service_cls.name, instance=instance))
                if service.health[0] == "starting":
                    service.set_health("ready")
        except* _Stop:
            log.info("service stopping (signal)")
        except* ConfigError as group:
            for exc in group.exceptions:
                log.error("bad settings: %s", exc)
            bad_settings = True
        except* Exception as crashes:
            for crash in crashes.exceptions:
                log.error("service crashed", exc_info=crash)
            crashed = True
        finally:
            if service is not None and heartbeat is not None:
                service.set_health("stopping")
                with contextlib.suppress(Exception):
                    heartbeat.send()
    log.info("service stopped", extra={"crashed": crashed, "bad_settings": bad_settings})
    return EXIT_CRASH if crashed else (EXIT_BAD_SETTINGS if bad_settings else EXIT_OK)
