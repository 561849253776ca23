"""Settings of the motion service (units in the names; see `mobigrasp run motion --print-settings`)."""

from __future__ import annotations

from pydantic import Field

from common.runtime.settings import ServiceSettings


class MotionSettings(ServiceSettings):
    """Motion control: IK, reachability, streamed jerk-limited motion, the grasp action."""

    arm_driver: str = Field(default="sim", description="arm driver: sim (the twin); the real servo bus joins with issue #6")
    state_timeout_s: float = Field(default=0.5, gt=0.0, description="no joint state for this long: the arm is reported quiet, s")
