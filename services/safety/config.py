"""Settings of the safety service (units in the names; see `mobigrasp run safety --print-settings`)."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field

from common.runtime.settings import ServiceSettings


class SafetySettings(ServiceSettings):
    """The e-stop latch: who may engage and release it, and how it is published and kept."""

    state_dir: Path = Field(default=Path("run/safety"), description="the latch is kept in <state_dir>/<robot>.json across restarts")
    publish_hz: float = Field(default=20.0, ge=10.0, le=200.0, description="safety/state rate besides every change, Hz (actuators stop after 0.3 s without one)")
    release_max_age_s: float = Field(default=2.0, gt=0.0, description="a release request older than this is refused (stale), s")
    estop_max_age_s: float = Field(default=2.0, gt=0.0, description="an e-stop older than this (or from the future) still engages, and is logged as suspect, s")
    state_fresh_s: float = Field(default=1.0, gt=0.0, description="an actuator's state younger than this counts when judging whether it moves, s")
    teleop_window_s: float = Field(default=0.5, gt=0.0, description="a base/cmd_vel this recent that is not zero refuses a release (teleop must let go first), s")
    arm_moving_rad_s: float = Field(default=0.02, gt=0.0, description="an arm joint faster than this is moving (the servos settle within 0.01), rad/s")
    base_moving_m_s: float = Field(default=0.01, gt=0.0, description="the base faster than this is moving, m/s")
    base_turning_rad_s: float = Field(default=0.03, gt=0.0, description="the base turning faster than this is moving, rad/s")
    gripper_moving_m_s: float = Field(default=0.002, gt=0.0, description="the fingers faster than this are moving, m/s")
