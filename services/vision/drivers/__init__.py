"""Camera drivers: one interface, the twin's camera (``sim``) and the RealSense D415 (``d415``)."""

from __future__ import annotations

from collections.abc import Awaitable, Callable

from common.bus import RawSample
from common.runtime.driver import Driver, DriverChoice
from common.schemas import RGBDFrame

BACKENDS = {"sim": "services.vision.drivers.sim:SimCamera", "d415": "services.vision.drivers.d415:D415Camera"}
"""Driver name -> ``module:Class``."""
CAMERA_DRIVERS = DriverChoice("camera", BACKENDS)


class CameraDriver(Driver):
    """An RGB-D camera, depth aligned to color, frames stamped with the arm joint state at capture."""

    kind = "camera"

    async def next_frame(self, timeout_s: float) -> RGBDFrame:
        """The next frame; ``TimeoutError`` if none within ``timeout_s``."""
        raise NotImplementedError

    next_encoded: Callable[[float], Awaitable[RawSample]] | None = None
    """Optional: ``async (timeout_s) -> RawSample`` for a camera whose frames arrive encoded with
    our codec (the twin's); the service then relays them without decoding."""
