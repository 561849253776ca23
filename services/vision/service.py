"""The vision service process: wiring between the bus and the vision logic.

Only the runtime (liveliness, heartbeat, probes, settings, graceful stop) is here so far; the
capability lands with issue #4, and until then the heartbeat says so (``degraded``), naming the
role this process plays.
"""

from __future__ import annotations

from common.runtime.service import Service
from services.vision.config import VisionSettings


class VisionService(Service[VisionSettings]):
    """Visual interpretation: camera capture, promptable segmentation, 3D localization, tracking."""

    name = "vision"
    settings_type = VisionSettings
    capability_issue = 4

    async def run(self) -> None:
        await super().run()
        state, detail = self.health
        self.set_health(state, f"{detail} (role {self.settings.role})")
