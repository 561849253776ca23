"""The vision service process: wiring between the bus and the vision logic.

In its capture role it runs the camera driver and publishes RGB-D frames
(``vision/camera/wrist/rgbd``, with the joint state at capture); in its segment role it serves
``vision/segment`` on cached frames (the embedded RGB-D backend for now). Tracking, the torch
backends and text grounding land with the rest of issue #4, and the heartbeat says so.
"""

from __future__ import annotations

from common.bus import keys
from common.runtime.driver import load_driver, relay_stream
from common.runtime.service import Service
from services.vision.config import VisionSettings
from common.bus.channel import RawSample
from common.schemas import RGBDFrame
from services.vision.drivers import BACKENDS
from services.vision.segmentation import BACKENDS as SEGMENTERS
from services.vision.server import FrameCache, SegmentationServer


class VisionService(Service[VisionSettings]):
    """Visual interpretation: camera capture, promptable segmentation, 3D localization, tracking."""

    name = "vision"
    settings_type = VisionSettings
    capability_issue = 4

    async def _cache_frames(self) -> None:
        async for sample in self.bus.subscribe_raw(keys.CAMERA_RGBD.wildcard(self.bus.robot), policy="fifo", depth=8):
            self.frames.add_raw(sample)

    async def run(self) -> None:
        s = self.settings
        self.frames = FrameCache(s.frame_cache)
        if s.role in ("all", "capture"):
            self.camera = load_driver(BACKENDS, s.camera_driver, self.bus)
            await self.camera.connect()
            self.resources.push_async_callback(self.camera.close)
            frames = self.bus.publisher(keys.CAMERA_RGBD, camera="wrist")

            def publish(frame: RGBDFrame) -> None:
                frames.put(frame)
                self.frames.add_frame(frame)

            def relay(sample: RawSample) -> None:  # already encoded by the one codec: forward the bytes
                frames.put_bytes(sample.zbytes)
                self.frames.add_raw(sample)

            if self.camera.next_encoded is not None:
                read, out = self.camera.next_encoded, relay
            else:
                read, out = self.camera.next_frame, publish
            self.tasks.create_task(relay_stream(self, "camera", read, out, s.frame_timeout_s))
        if s.role in ("all", "segment"):
            self.server = SegmentationServer(load_driver(SEGMENTERS, s.segmenter), self.frames)
            self.bus.serve(keys.SEGMENT, self.server.handle)
            if s.role == "segment":  # frames come over the bus from the capture side
                self.tasks.create_task(self._cache_frames(), name="frame-cache")
        await super().run()
        self.set_health(self._state, f"{self._detail} (role {self.settings.role})")
