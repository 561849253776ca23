"""Settings of the motion service (units in the names; see `mobigrasp run motion --print-settings`)."""

from __future__ import annotations

from common.runtime.settings import ServiceSettings


class MotionSettings(ServiceSettings):
    """Motion control: IK, reachability, streamed jerk-limited motion, the grasp action."""
