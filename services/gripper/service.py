"""The gripper service process: wiring between the bus and the gripper logic.

Only the runtime (liveliness, heartbeat, settings, graceful stop) is here so far; the capability
itself lands with issue #5, and until then the heartbeat says so (state ``degraded``).
"""

from __future__ import annotations

from common.runtime.service import Service
from services.gripper.config import GripperSettings


class GripperService(Service[GripperSettings]):
    """Gripper over CAN with current-feedback PID."""

    name = "gripper"
    settings_type = GripperSettings

    async def run(self) -> None:
        self.set_health("degraded", "runtime only: the gripper capability lands with issue #5")
