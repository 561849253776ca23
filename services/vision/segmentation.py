"""Promptable segmentation: one interface, backends chosen by name.

As SAM's predictor: ``set_image`` does the expensive per-frame work once (an image embedding for
SAM/MobileSAM, depth and colour features for the embedded RGB-D backend) and returns an
embedding; ``predict`` turns one prompt into candidate masks, cheaply, as often as the operator
clicks. The server caches embeddings per frame, so more clicks on a frame cost only ``predict``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import cv2
import numpy as np

from common.errors import MobigraspError
from common.schemas import PixelBox, RGBDFrame, SegmentationPrompt

BACKENDS = {
    "rgbd": "services.vision.rgbd_segmenter:RGBDSegmenter",
    "sam": "services.vision.sam.backend:SamSegmenter",
    "mobilesam": "services.vision.sam.backend:MobileSamSegmenter",
}
"""Backend name -> ``module:Class``: ``rgbd`` is the embedded default that needs no weights;
``sam`` is SAM ViT-B/L/H (or ``vit_t``) in torch with an official checkpoint by path;
``mobilesam`` is MobileSAM (TinyViT encoder, ``mobile_sam.pt``)."""
TORCH_BACKENDS = ("sam", "mobilesam")
"""The backends that load a checkpoint and hold a network in (GPU) memory."""


class SegmentationError(MobigraspError, ValueError):
    """A prompt cannot be answered (outside the image, nothing there); the message says why."""


@dataclass(frozen=True)
class Candidate:
    """One candidate mask (H x W bool) and its predicted quality in [0, 1]."""

    mask: np.ndarray
    score: float

    @property
    def box(self) -> PixelBox:
        return mask_box(self.mask)

    @property
    def area_px(self) -> int:
        return int(self.mask.sum())


class Segmenter(Protocol):
    name: str

    def set_image(self, frame: RGBDFrame) -> Any:
        """The per-frame embedding (expensive, once per frame)."""

    def predict(self, embedding: Any, prompt: SegmentationPrompt, multimask: bool = False) -> list[Candidate]:
        """Candidate masks for ``prompt``, best first (cheap, per prompt)."""


def mask_box(mask: np.ndarray) -> PixelBox:
    """The box round a non-empty mask's pixels."""
    ys, xs = np.nonzero(mask)
    return PixelBox(x0_px=float(xs.min()), y0_px=float(ys.min()), x1_px=float(xs.max() + 1), y1_px=float(ys.max() + 1))


def cut_by_border(mask: np.ndarray) -> bool:
    """Whether ``mask`` reaches the image's border (within ``BORDER_PX``, ``PixelBox.at_border``): the object goes on beyond it."""
    return bool(mask.any()) and mask_box(mask).at_border(mask.shape[1], mask.shape[0])


def check_prompt(prompt: SegmentationPrompt, width: int, height: int) -> None:
    """Reject prompts that fall outside the image, naming the part."""
    for i, p in enumerate(prompt.points):
        if not (0 <= p.x_px < width and 0 <= p.y_px < height):
            raise SegmentationError(f"points[{i}] ({p.x_px:g}, {p.y_px:g}) is outside the {width}x{height} image")
    if prompt.box is not None:
        b = prompt.box
        if not (0 <= b.x0_px < b.x1_px <= width and 0 <= b.y0_px < b.y1_px <= height):
            raise SegmentationError(f"box ({b.x0_px:g}, {b.y0_px:g}, {b.x1_px:g}, {b.y1_px:g}) is not inside the {width}x{height} image")
    for i, s in enumerate(prompt.strokes):
        pts = np.array(s.points_px)
        if (pts < 0).any() or (pts[:, 0] >= width).any() or (pts[:, 1] >= height).any():
            raise SegmentationError(f"strokes[{i}] leaves the {width}x{height} image")


def stroke_mask(points_px: tuple[tuple[float, float], ...], shape: tuple[int, int], closed: bool) -> np.ndarray:
    """The pixels a stroke covers: a 5 px polyline (scribble) or the filled polygon (lasso)."""
    canvas = np.zeros(shape, np.uint8)
    pts = np.round(np.array(points_px)).astype(np.int32).reshape(-1, 1, 2)
    if closed:
        cv2.fillPoly(canvas, [pts], 1)
    else:
        cv2.polylines(canvas, [pts], False, 1, thickness=5)
    return canvas.astype(bool)
