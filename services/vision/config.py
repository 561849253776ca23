"""Settings of the vision service (units in the names; see `mobigrasp run vision --print-settings`)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from common.runtime.settings import ServiceSettings


class VisionSettings(ServiceSettings):
    """Visual interpretation: camera capture, promptable segmentation, 3D localization, tracking."""

    role: Literal["all", "capture", "segment"] = Field(
        default="all",
        description="capture runs on the robot computer, segment on the GPU box; all does both",
    )
