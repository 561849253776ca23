"""The twin's wrist D415, over the twin's device keys."""

from __future__ import annotations

from common.bus import Bus, keys
from common.runtime.driver import SubscribedStream
from common.schemas import RGBDFrame
from services.vision.drivers import CameraDriver


class SimCamera(CameraDriver):
    def __init__(self, bus: Bus, camera: str = "wrist") -> None:
        super().__init__()
        self._frames = SubscribedStream(bus, keys.SIM_CAMERA, policy="latest", camera=camera)
        self._streams.append(self._frames)

    async def next_frame(self, timeout_s: float) -> RGBDFrame:
        self._require()
        return await self._frames.next(timeout_s)
