"""Camera messages: intrinsics and the RGB-D frame with the arm's joint state at capture."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from common.schemas.arm import JointState
from common.schemas.message import Message, Struct
from common.schemas.types import ColorImage, DepthImage, Identifier, Sequence, ShortText, Stamp

DistortionModel = Literal["none", "brown_conrady", "inverse_brown_conrady", "kannala_brandt4"]


class CameraIntrinsics(Struct):
    """Pinhole intrinsics in pixels, with the distortion model and coefficients as librealsense
    reports them (``brown_conrady``: k1, k2, p1, p2, k3)."""

    width_px: int = Field(gt=0, le=8192)
    height_px: int = Field(gt=0, le=8192)
    fx_px: float = Field(gt=0.0)
    fy_px: float = Field(gt=0.0)
    cx_px: float
    cy_px: float
    model: DistortionModel = "none"
    distortion: tuple[float, ...] = Field(default=(), max_length=8)


class RGBDFrame(Message):
    """A color image with depth aligned to it (same size, same intrinsics), as captured.

    ``depth`` times ``depth_scale_m`` is the z distance in metres (0 = no data). ``joint_state`` is
    the arm's measured state at capture, so the camera pose can be computed for this very frame.
    """

    SCHEMA = "RGBDFrame"
    VERSION = 1

    stamp_ns: Stamp
    sequence: Sequence
    camera_id: Identifier = "wrist"
    frame_id: ShortText = "camera_color_optical"
    color: ColorImage
    depth: DepthImage
    depth_scale_m: float = Field(gt=0.0, le=1.0)
    intrinsics: CameraIntrinsics
    joint_state: JointState | None = None

    @model_validator(mode="after")
    def _sizes(self) -> "RGBDFrame":
        h, w = self.color.shape[:2]
        if self.depth.shape != (h, w):
            raise ValueError(f"depth shape {self.depth.shape} is not aligned to color {(h, w)}")
        if (self.intrinsics.height_px, self.intrinsics.width_px) != (h, w):
            raise ValueError(
                f"intrinsics {self.intrinsics.width_px}x{self.intrinsics.height_px} do not match the image {w}x{h}"
            )
        return self

    def ref(self) -> "FrameRef":
        """The reference to this frame that requests and tracks carry (camera, sequence, stamp)."""
        return FrameRef(camera_id=self.camera_id, sequence=self.sequence, stamp_ns=self.stamp_ns)


class FrameRef(Struct):
    """Points at a recent frame that a service keeps in its cache."""

    camera_id: Identifier = "wrist"
    sequence: Sequence
    stamp_ns: Stamp
