"""The motion service process: wiring between the bus and the motion logic.

Only the runtime (liveliness, heartbeat, probes, settings, graceful stop) is here so far; the
capability lands with issue #6, and until then the heartbeat says so (``degraded``).
"""

from __future__ import annotations

from common.runtime.service import Service
from services.motion.config import MotionSettings


class MotionService(Service[MotionSettings]):
    """Motion control: IK, reachability, streamed jerk-limited motion, the grasp action."""

    name = "motion"
    settings_type = MotionSettings
    capability_issue = 6
