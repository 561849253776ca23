"""Vision messages: operator prompts for segmentation, segmentation results, track updates."""

from __future__ import annotations

from typing import Annotated, Literal

import numpy as np
from pydantic import Field, model_validator

from common.schemas.camera import FrameRef, RGBDFrame
from common.schemas.message import Message, Struct
from common.schemas.types import HEIGHT_UNSEEN, Fraction, HeightCells, Identifier, MaskImage, PixelBox, ShortText, Stamp, Vec3


class PromptPoint(Struct):
    """A click in image pixels; ``positive`` False marks background (SAM's label 0)."""

    x_px: float
    y_px: float
    positive: bool = True


class PromptStroke(Struct):
    """A free-hand stroke in image pixels: a ``scribble`` over the object (or the background when
    not ``positive``), or a closed ``lasso`` around it."""

    kind: Literal["scribble", "lasso"] = "scribble"
    points_px: tuple[tuple[float, float], ...] = Field(min_length=2, max_length=4096)
    positive: bool = True


class SegmentationPrompt(Struct):
    """What the operator pointed out. Any combination; at least one part must be given."""

    points: tuple[PromptPoint, ...] = Field(default=(), max_length=64)
    box: PixelBox | None = None
    strokes: tuple[PromptStroke, ...] = Field(default=(), max_length=16)
    text: str | None = Field(default=None, max_length=256)

    @model_validator(mode="after")
    def _not_empty(self) -> "SegmentationPrompt":
        if not (self.points or self.box or self.strokes or self.text):
            raise ValueError("a prompt needs points, a box, a stroke or text")
        return self


class SegmentationRequest(Message):
    """Ask the segmentation server for masks: on a cached frame (``frame_ref``) or on an inline
    ``frame`` (exactly one of the two)."""

    SCHEMA = "SegmentationRequest"
    VERSION = 1

    request_id: Identifier
    frame_ref: FrameRef | None = None
    frame: RGBDFrame | None = None
    prompt: SegmentationPrompt
    multimask: bool = False
    """Return several candidate masks (SAM's multimask output) instead of the best one."""

    @model_validator(mode="after")
    def _one_frame(self) -> "SegmentationRequest":
        if (self.frame_ref is None) == (self.frame is None):
            raise ValueError("give exactly one of frame_ref and frame")
        return self


class SegmentMask(Struct):
    """One candidate mask with its predicted quality and its bounding box."""

    mask: MaskImage
    score: float
    box: PixelBox
    area_px: int = Field(ge=0)
    looks: ShortText | None = None
    """What it looks like, as a text prompt vision's grounding resolves ("the black object": its
    colour): a clicked object lost from view is looked for again by it. None from older peers."""


class SegmentationResult(Message):
    """The masks for a request, best first. Timings in milliseconds; ``embedding_cached`` tells
    whether the image encoder was skipped because the frame's embedding was cached."""

    SCHEMA = "SegmentationResult"
    VERSION = 1

    request_id: Identifier
    frame_ref: FrameRef
    masks: tuple[SegmentMask, ...] = Field(max_length=16)
    backend: ShortText
    embedding_cached: bool = False
    encoder_ms: float = Field(default=0.0, ge=0.0)
    decoder_ms: float = Field(default=0.0, ge=0.0)


class HeightMap(Struct):
    """The highest point seen over each cell of a square grid, in a frame with z up: cell (row
    ``i``, column ``j``) spans x from ``origin_m[0] + j * cell_m`` and y from ``origin_m[1] + i *
    cell_m``, one ``cell_m`` each; ``heights_mm[i, j]`` is the highest z seen over it, mm
    (``types.HEIGHT_UNSEEN`` where nothing was)."""

    origin_m: tuple[float, float]
    cell_m: float = Field(gt=0.0, le=0.1)
    heights_mm: HeightCells

    @model_validator(mode="after")
    def _cells(self) -> "HeightMap":
        if not (1 <= self.heights_mm.shape[0] <= 256 and 1 <= self.heights_mm.shape[1] <= 256):
            raise ValueError(f"heights_mm of shape {self.heights_mm.shape}: 1 to 256 cells per side")
        return self

    def highest_m(self, x_m, y_m) -> "np.ndarray":
        """The height over each point (arrays of x, y in the map's frame), m; NaN where unseen or
        off the grid."""
        x, y = np.asarray(x_m, dtype=float), np.asarray(y_m, dtype=float)
        j = np.floor((x - self.origin_m[0]) / self.cell_m).astype(int)
        i = np.floor((y - self.origin_m[1]) / self.cell_m).astype(int)
        rows, cols = self.heights_mm.shape
        inside = (i >= 0) & (i < rows) & (j >= 0) & (j < cols)
        out = np.full(x.shape, np.nan)
        values = self.heights_mm[i[inside], j[inside]]
        out[inside] = np.where(values == HEIGHT_UNSEEN, np.nan, values / 1000.0)
        return out


class TrackUpdate(Message):
    """The tracked target in one frame.

    ``point_camera_m`` is the target's 3D point in the camera optical frame, ``point_base_m`` the
    same point in the arm base frame (``T_base_camera`` applied with the joint state at capture),
    ``point_odom_m`` in the odometry frame when the base's odometry is known.
    ``extent_m`` is the object's size along its principal axes (major, minor, height) and
    ``major_axis_base`` the unit direction of the major axis in the base frame, for the wrist roll.
    ``top_z_m`` (its highest points) and ``support_z_m`` (the surface it stands on, from the depth
    around it) are heights in the arm base frame, for how deep a grasp may go.
    ``clear_m`` is the room beside it for a gripper's fingers (``(across_minor, across_major)``:
    from its centre to the nearest thing standing beside it along its minor and its major axis,
    in the strip the fingers go down in; as far as was looked where nothing is nearer), from the
    depth around it in the frame it was last seen in; None where unknown. ``clear_by_view`` says,
    for each of the two, whether that room ends at the image's edge rather than at something seen
    (what lies beyond is unknown: the room is at least that, and a view that showed more says more).
    ``surroundings`` is what stands around it, arm base frame: a ``HeightMap`` centred on it, from
    the same depth (its own pixels left out; a pixel without depth counts where its ray crosses
    the height of the object's top), for what the hand beyond its fingers would meet (the palm).
    ``age_ms`` is how long ago the target was last seen; ``lost`` is set when the tracker gave up.
    Version 2 added ``top_z_m`` and ``support_z_m``, version 3 ``clear_m``, version 4 ``surroundings``,
    version 5 ``clear_by_view``.
    """

    SCHEMA = "TrackUpdate"
    VERSION = 5

    stamp_ns: Stamp
    track_id: Identifier
    frame_ref: FrameRef
    mask: MaskImage | None = None
    box: PixelBox | None = None
    point_camera_m: Vec3 | None = None
    point_base_m: Vec3 | None = None
    point_odom_m: Vec3 | None = None
    """The same point in the odometry frame (``odom``), with the base pose at the frame's time:
    what the base navigates by while the arm moves."""
    camera_frame: ShortText = "camera_color_optical"
    base_frame: ShortText = "arm_base"
    extent_m: Vec3 | None = None
    major_axis_base: Vec3 | None = None
    top_z_m: float | None = None
    support_z_m: float | None = None
    clear_m: tuple[Annotated[float, Field(ge=0.0, le=10.0)], Annotated[float, Field(ge=0.0, le=10.0)]] | None = None
    clear_by_view: tuple[bool, bool] | None = None
    surroundings: HeightMap | None = None
    confidence: Fraction
    age_ms: float = Field(ge=0.0)
    lost: bool = False
