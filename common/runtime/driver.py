"""The lifecycle every hardware driver shares, and the registry that picks one by name.

A driver is ``connect()``-ed, used, and ``close()``-d (or used as ``async with``); commands return
what was actually applied after clamping, which the service publishes (LeRobot's
``send_action``). Each service lists its drivers per hardware kind as ``{"sim": "module:Class",
...}`` and imports the chosen one lazily (python-can's ``BACKENDS``), so a robot without a
simulator and a laptop without a camera SDK both run.

One way to choose, for every hardware kind: a ``<kind>_driver`` setting typed by a
``DriverChoice``, checked against the registry when the settings load (a misspelt driver is a
settings error naming the choices, exit 2). ``sim`` is the twin's model on the bus; ``<real>``
is the hardware driver; ``<real>-emulated`` is that same driver talking byte for byte to an
emulator the twin feeds. A real driver's own settings are a nested model (``DriverSettings``:
``hokuyo.port``, ``can.channel``, ``dynamixel.ids``), set as ``--set hokuyo.port=...``.
"""

from __future__ import annotations

import asyncio
import importlib
from collections.abc import Iterable, Mapping
from typing import Any, TypeVar

from pydantic import BaseModel, ConfigDict, GetCoreSchemaHandler, GetJsonSchemaHandler
from pydantic_core import core_schema

from common.errors import ConfigError, MobigraspError

D = TypeVar("D", bound="Driver")


EMULATED = "-emulated"


class DriverChoice:
    """What a ``<kind>_driver`` setting may name: a driver of ``backends``, or ``<name>-emulated``
    for each name in ``emulated`` (see the module). Used as ``Annotated[str, CHOICE]``: pydantic
    checks the name when the settings load, and the JSON schema lists the choices."""

    def __init__(self, kind: str, backends: Mapping[str, str], emulated: Iterable[str] = ()) -> None:
        self.kind, self.backends = kind, dict(backends)
        self.names = (*sorted(backends), *(f"{name}{EMULATED}" for name in emulated))

    def check(self, value: str) -> str:
        if value not in self.names:
            raise ValueError(f"unknown {self.kind} driver {value!r}; one of: {', '.join(self.names)}")
        return value

    @staticmethod
    def real(name: str) -> tuple[str, bool]:
        """(the registry's driver, whether it runs against the twin's emulator) for a choice."""
        return name.removesuffix(EMULATED), name.endswith(EMULATED)

    def load(self, name: str, *args: Any, **kwargs: Any) -> Any:
        """The registry's driver for ``name`` (``-emulated`` taken off), constructed."""
        return load_driver(self.backends, self.real(name)[0], *args, **kwargs)

    def __get_pydantic_core_schema__(self, source: Any, handler: GetCoreSchemaHandler) -> core_schema.CoreSchema:
        return core_schema.no_info_after_validator_function(self.check, handler(source))

    def __get_pydantic_json_schema__(self, schema: core_schema.CoreSchema, handler: GetJsonSchemaHandler) -> dict[str, Any]:
        return {"type": "string", "enum": list(self.names)}


class DriverSettings(BaseModel):
    """The settings of one real driver, nested in its service's (``--set hokuyo.port=...``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class DriverError(MobigraspError, ConnectionError):
    """The device is not connected, went away, or refused a command; the message names it."""


class Driver:
    """Base lifecycle: ``connect``, ``close``, ``is_connected``, async context manager."""

    kind: str = "device"

    def __init__(self) -> None:
        self._connected = False
        self._streams: list[SubscribedStream] = []
        """Bus streams a sim driver reads; opened on connect, closed on close."""

    @property
    def is_connected(self) -> bool:
        return self._connected

    async def connect(self) -> None:
        for stream in self._streams:
            stream.open()
        self._connected = True

    async def close(self) -> None:
        for stream in self._streams:
            stream.close()
        self._connected = False

    def _require(self) -> None:
        if not self._connected:
            raise DriverError(f"{self.kind} driver {type(self).__name__} is not connected")

    async def __aenter__(self: D) -> D:
        await self.connect()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()


def load_driver(backends: dict[str, str], name: str, *args: Any, **kwargs: Any) -> Any:
    """Instantiate the driver registered as ``name`` (``"module:Class"``), importing it only now."""
    if name not in backends:
        raise ConfigError(f"unknown driver {name!r}; available: {', '.join(sorted(backends))}")
    module_name, _, class_name = backends[name].partition(":")
    try:
        cls = getattr(importlib.import_module(module_name), class_name)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"driver {name!r} ({backends[name]}) cannot be loaded: {exc}") from exc
    return cls(*args, **kwargs)


class SubscribedStream:
    """A sim driver's view of one device stream on the bus: subscribed on ``open``, closed with
    the driver. State streams keep every sample (a short ``fifo``: a relay must pass them all);
    camera frames keep the newest only (``latest``: an old frame is worth nothing)."""

    def __init__(self, bus: Any, topic: Any, policy: str = "fifo", raw: bool = False, **parts: str) -> None:
        self._bus, self._topic, self._policy, self._raw, self._parts = bus, topic, policy, raw, parts
        self._sub: Any = None

    def open(self) -> None:
        if self._sub is not None:
            return
        if self._raw:  # encoded samples, for a relay that forwards them without decoding
            self._sub = self._bus.subscribe_raw(self._topic.key(self._bus.robot, **self._parts), policy=self._policy, depth=32)
        else:
            self._sub = self._bus.subscribe(self._topic, policy=self._policy, depth=32, **self._parts)

    def close(self) -> None:
        if self._sub is not None:
            self._sub.close()
            self._sub = None

    async def next(self, timeout_s: float) -> Any:
        if self._sub is None:
            raise DriverError(f"stream {self._topic.pattern} is not open")
        if self._raw:
            return await self._sub.next_raw(timeout_s)
        return await self._sub.recv(timeout_s=timeout_s)


async def relay_stream(service: Any, name: str, read: Any, publish: Any, timeout_s: float) -> None:
    """Publish every sample a driver reads; the service's health says when the device goes quiet
    (``timeout_s`` without data) and when it is back. It yields to the event loop after every
    sample: a read that has samples queued returns without waiting, and a backlog relayed in one
    go would starve the service's other tasks (its heartbeat, its control loop) meanwhile."""
    healthy: bool | None = None
    while True:
        try:
            sample = await read(timeout_s)
        except TimeoutError:
            if healthy is not False:
                service.device_health(name, False, f"no data from the {name} for {timeout_s:g} s")
                healthy = False
            continue
        publish(sample)
        if healthy is not True:
            service.device_health(name, True)
            healthy = True
        await asyncio.sleep(0)
