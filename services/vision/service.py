"""The vision service process: wiring between the bus and the vision logic.

Today, in its capture role, it runs the camera driver and publishes RGB-D frames
(``vision/camera/wrist/rgbd``, with the joint state at capture); segmentation, localization and
tracking land with issue #4, and the heartbeat says so, naming the role this process plays.
"""

from __future__ import annotations

from common.bus import keys
from common.runtime.driver import load_driver, relay_stream
from common.runtime.service import Service
from services.vision.config import VisionSettings
from services.vision.drivers import BACKENDS


class VisionService(Service[VisionSettings]):
    """Visual interpretation: camera capture, promptable segmentation, 3D localization, tracking."""

    name = "vision"
    settings_type = VisionSettings
    capability_issue = 4

    async def run(self) -> None:
        if self.settings.role in ("all", "capture"):
            self.camera = load_driver(BACKENDS, self.settings.camera_driver, self.bus)
            await self.camera.connect()
            self.resources.push_async_callback(self.camera.close)
            frames = self.bus.publisher(keys.CAMERA_RGBD, camera="wrist")
            self.tasks.create_task(relay_stream(self, "camera", self.camera.next_frame, frames.put, self.settings.frame_timeout_s))
        await super().run()
        self.set_health(self._state, f"{self._detail} (role {self.settings.role})")
