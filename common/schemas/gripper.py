"""Gripper messages: commands to the gripper service and its state stream."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from common.schemas.message import Message
from common.schemas.types import GripProfile, Identifier, ShortText, Stamp

GripperPhase = Literal["idle", "opening", "closing", "contact", "holding", "regrip", "releasing", "fault"]


class GripperCommand(Message):
    """``open``/``release`` open fully; ``position`` drives to ``width_m``; ``grip`` closes until
    contact, then holds the current target of ``profile`` (or ``current_target_a`` if given) under
    the current PID; ``hold`` freezes where it is; ``stop`` cuts the squeeze at once."""

    SCHEMA = "GripperCommand"
    VERSION = 2

    stamp_ns: Stamp
    command_id: Identifier
    mode: Literal["open", "release", "position", "grip", "hold", "stop"]
    width_m: float | None = Field(default=None, ge=0.0, le=0.5)
    speed_m_s: float = Field(default=0.05, gt=0.0, le=1.0)
    profile: GripProfile = "normal"
    current_target_a: float | None = Field(default=None, gt=0.0, le=20.0)
    source: ShortText = ""
    """Who sends it (``motion``, ``voice``...): command ids are unique per sender."""

    @model_validator(mode="after")
    def _width(self) -> "GripperCommand":
        if self.mode == "position" and self.width_m is None:
            raise ValueError("mode 'position' needs width_m")
        return self


class GripperState(Message):
    """Measured gripper state: finger opening (m), its rate (m/s), motor current (A) and the
    PID's current setpoint (A). ``faults`` names every active fault (``no_heartbeat``, ``bus_off``...)."""

    SCHEMA = "GripperState"
    VERSION = 1

    stamp_ns: Stamp
    width_m: float
    velocity_m_s: float
    current_a: float
    current_setpoint_a: float
    phase: GripperPhase
    contact: bool = False
    holding: bool = False
    faults: tuple[ShortText, ...] = Field(default=(), max_length=32)
