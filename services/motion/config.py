"""Settings of the motion service (units in the names; see `mobigrasp run motion --print-settings`)."""

from __future__ import annotations

from pydantic import Field

from common.runtime.settings import ServiceSettings


class MotionSettings(ServiceSettings):
    """Motion control: IK, reachability, streamed jerk-limited motion, the grasp action."""

    arm_driver: str = Field(default="sim", description="arm driver: sim (the twin); the real servo bus joins with issue #6")
    state_timeout_s: float = Field(default=0.5, gt=0.0, description="no joint state for this long: the arm is reported quiet, s")
    control_hz: float = Field(default=100.0, ge=50.0, le=1000.0, description="ruckig streaming rate, Hz")
    stale_state_s: float = Field(default=0.2, gt=0.0, description="joint state older than this while moving: controlled stop, s")
    command_max_age_s: float = Field(default=0.5, gt=0.0, description="older commands are refused (stale), s")
    collaborative: bool = Field(default=False, description="cap the joint speeds at the collaborative speed scale")
    collaborative_speed_scale: float = Field(default=0.35, gt=0.0, le=1.0, description="speed scale in collaborative mode")
