"""Health messages: the heartbeat of every service process and the supervisor's events."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from common.schemas.message import Message
from common.schemas.types import Address, Identifier, Sequence, ShortText, Stamp, Text

ServiceState = Literal["starting", "ready", "degraded", "fault", "stopping"]
ServiceEventKind = Literal["started", "exited", "restarting", "gave_up", "stopped"]


class Heartbeat(Message):
    """Sent by every service process at a fixed period. ``rates_hz`` are the measured rates of
    what it publishes, by key; ``detail`` says why it is degraded or faulted."""

    SCHEMA = "Heartbeat"
    VERSION = 1

    stamp_ns: Stamp
    sequence: Sequence
    service: Identifier
    instance: Identifier
    state: ServiceState
    host: Address
    pid: int = Field(ge=0)
    uptime_s: float = Field(ge=0.0)
    period_s: float = Field(gt=0.0)
    version: ShortText = ""
    rates_hz: dict[Address, float] = Field(default_factory=dict, max_length=256)
    detail: Text = ""


class ServiceEvent(Message):
    """The supervisor's report on a child process: started, exited, restarting after back-off,
    or given up after too many crashes."""

    SCHEMA = "ServiceEvent"
    VERSION = 1

    stamp_ns: Stamp
    service: Identifier
    event: ServiceEventKind
    pid: int | None = None
    exit_code: int | None = None
    restarts: int = Field(ge=0)
    backoff_s: float = Field(default=0.0, ge=0.0)
    detail: Text = ""


class Probe(Message):
    """A round-trip probe: ``mobigrasp``'s diagnostics echo it back (tests, benchmarks,
    latency checks between the robot computer and the GPU box). ``payload`` pads it to a size."""

    SCHEMA = "Probe"
    VERSION = 1

    stamp_ns: Stamp
    sequence: Sequence
    origin: ShortText = ""
    payload: bytes = Field(default=b"", max_length=16 * 1024 * 1024)
