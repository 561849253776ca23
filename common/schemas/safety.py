"""The safety layer's messages: the latched e-stop state (``safety/state``) and the one way to
release it (``safety/release``). Engaging goes through :class:`~common.schemas.operator.EStop`
on ``safety/estop``, which anyone may send."""

from __future__ import annotations

from pydantic import Field

from common.schemas.message import Message
from common.schemas.types import Sequence, ShortText, Stamp, Text


class SafetyState(Message):
    """The latch, published by the safety service on every change and at ``publish_hz`` (>= 10 Hz).
    An actuator service that has no fresh one (``state_timeout_s``, on its own clock) is stopped,
    as it is while ``engaged``. ``latch_sequence`` counts the changes (engage or release) since the
    latch was first made, so a consumer can tell a new release from the same one; ``sequence``
    counts the samples."""

    SCHEMA = "SafetyState"
    VERSION = 1

    stamp_ns: Stamp
    sequence: Sequence
    engaged: bool
    since_ns: Stamp
    """When the present state began (robot clock)."""
    by: ShortText
    """Who engaged or released it (``console:<viewer>``, ``voice``, ``cli``, ``safety``...)."""
    reason: Text = ""
    latch_sequence: Sequence = 0
    publish_hz: float = Field(default=20.0, gt=0.0, le=1000.0)


class SafetyReleaseRequest(Message):
    """Ask the safety service to release the latch. Refused while any actuator still reports
    motion or a teleop command is non-zero, when the request is stale or from the future, and
    when the latch is not engaged; every request is logged with ``requester``."""

    SCHEMA = "SafetyReleaseRequest"
    VERSION = 1

    stamp_ns: Stamp
    requester: ShortText = Field(min_length=1)
    reason: Text = ""


class SafetyReleaseResponse(Message):
    """The answer: released, or refused with the reason, and the latch as it is now."""

    SCHEMA = "SafetyReleaseResponse"
    VERSION = 1

    stamp_ns: Stamp
    released: bool
    reason: Text = ""
    state: SafetyState
