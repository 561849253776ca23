"""The twin's wrist D415, over the twin's device keys."""

from __future__ import annotations

from common.bus import Bus, keys
from common.bus.channel import RawSample
from common.errors import DecodeError
from common.runtime.driver import SubscribedStream
from common.schemas import RGBDFrame
from common.schemas.codec import decode
from services.vision.drivers import CameraDriver


class SimCamera(CameraDriver):
    """Frames come encoded already (the twin encodes them with the one codec): ``next_encoded``
    hands them on as they are, so the relay neither decodes nor JPEG-compresses them twice."""

    def __init__(self, bus: Bus, camera: str = "wrist") -> None:
        super().__init__()
        self._frames = SubscribedStream(bus, keys.SIM_CAMERA, policy="latest", raw=True, camera=camera)
        self._streams.append(self._frames)

    async def next_encoded(self, timeout_s: float) -> RawSample:
        self._require()
        return await self._frames.next(timeout_s)

    async def next_frame(self, timeout_s: float) -> RGBDFrame:
        while True:
            sample = await self.next_encoded(timeout_s)
            try:
                return decode(sample.payload, RGBDFrame, key=sample.key)
            except DecodeError:
                continue  # a malformed frame is skipped, as a subscription would
