"""Settings of the vision service (units in the names; see `mobigrasp run vision --print-settings`)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field

from common.runtime.settings import ServiceSettings
from services.vision.drivers import CAMERA_DRIVERS


class VisionSettings(ServiceSettings):
    """Visual interpretation: camera capture, promptable segmentation, 3D localization, tracking."""

    role: Literal["all", "capture", "segment"] = Field(
        default="all",
        description="capture runs on the robot computer, segment on the GPU box; all does both",
    )

    camera_driver: Annotated[str, CAMERA_DRIVERS] = Field(default="sim", description="camera driver: sim (the twin) or d415 (RealSense through pyrealsense2)")
    frame_timeout_s: float = Field(default=1.0, gt=0.0, description="no frame for this long: the camera is reported quiet, s")
    # 15 frames at 30 Hz: a live sensor's noise never repeats that long, and the track is reported
    # lost well before motion's track_stale_s (1 s) would stop a grasp anyway.
    camera_frozen_s: float = Field(default=0.5, gt=0.0, description="the same image or device stamp for this long: the camera is reported frozen and the track lost, s")
    segmenter: str = Field(default="rgbd", description="segmentation backend: rgbd (embedded, no weights), sam or mobilesam (need segmenter_checkpoint)")
    segmenter_checkpoint: Path | None = Field(default=None, description="checkpoint file: sam_vit_b/l/h .pth for sam, mobile_sam.pt for mobilesam")
    segmenter_variant: Literal["vit_b", "vit_l", "vit_h", "vit_t"] = Field(default="vit_b", description="which SAM the checkpoint is (segmenter=sam; vit_t is MobileSAM)")
    grounder: Literal["words", "clip"] = Field(default="words", description="text prompts: words (embedded: colour, size, position words) or clip (needs grounder_checkpoint)")
    grounder_checkpoint: Path | None = Field(default=None, description="CLIP ViT checkpoint (OpenAI's ViT-B-32.pt or a state_dict file) for grounder=clip")
    grounder_vocab: Path | None = Field(default=None, description="CLIP's bpe_simple_vocab_16e6.txt.gz; default: beside grounder_checkpoint")
    segmenter_device: str = Field(default="auto", description="auto (cuda with fp16 when present, else cpu), cpu, cuda, cuda:N")
    frame_cache: int = Field(default=30, ge=1, le=300, description="recent frames kept for requests by reference (encoded), frames")
