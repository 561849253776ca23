"""Camera drivers: one interface, a sim and (with issue #4) a real D415 implementation."""

from __future__ import annotations

from common.runtime.driver import Driver
from common.schemas import RGBDFrame

BACKENDS = {"sim": "services.vision.drivers.sim:SimCamera"}
"""Driver name -> ``module:Class``; the real D415 (pyrealsense2) joins with issue #4."""


class CameraDriver(Driver):
    """An RGB-D camera, depth aligned to color, frames stamped with the arm joint state at capture."""

    kind = "camera"

    async def next_frame(self, timeout_s: float) -> RGBDFrame:
        """The next frame; ``TimeoutError`` if none within ``timeout_s``."""
        raise NotImplementedError

    next_encoded = None
    """Optional: ``async (timeout_s) -> RawSample`` for a camera whose frames arrive encoded with
    our codec (the twin's); the service then relays them without decoding."""
