"""The vision service process: wiring between the bus and the vision logic.

Only the runtime (liveliness, heartbeat, settings, graceful stop) is here so far; the capability
itself lands with issue #4, and until then the heartbeat says so (state ``degraded``).
"""

from __future__ import annotations

from common.runtime.service import Service
from services.vision.config import VisionSettings


class VisionService(Service[VisionSettings]):
    """Visual interpretation: camera capture, promptable segmentation, 3D localization, tracking."""

    name = "vision"
    settings_type = VisionSettings

    async def run(self) -> None:
        self.set_health("degraded", f"runtime only (role {self.settings.role}): the vision capability lands with issue #4")
