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

    camera_driver: str = Field(default="sim", description="camera driver: sim (the twin) or d415 (RealSense through pyrealsense2)")
    frame_timeout_s: float = Field(default=1.0, gt=0.0, description="no frame for this long: the camera is reported quiet, s")
    segmenter: str = Field(default="rgbd", description="segmentation backend: rgbd (embedded, no weights); mobile_sam/sam join with issue #4")
    frame_cache: int = Field(default=30, ge=1, le=300, description="recent frames kept for requests by reference (encoded), frames")
