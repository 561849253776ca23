"""The gripper service process: wiring between the bus and the gripper logic.

Only the runtime (liveliness, heartbeat, probes, settings, graceful stop) is here so far; the
capability lands with issue #5, and until then the heartbeat says so (``degraded``).
"""

from __future__ import annotations

from common.runtime.service import Service
from services.gripper.config import GripperSettings


class GripperService(Service[GripperSettings]):
    """Gripper over CAN with current-feedback PID."""

    name = "gripper"
    settings_type = GripperSettings
    capability_issue = 5
