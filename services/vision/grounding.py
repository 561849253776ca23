"""Text grounding: pick, among candidate segments, the one a phrase describes.

``WordGrounder`` is the embedded default: it understands colour words ("the red cup"), size words
("the biggest box"), position words ("on the left", "the nearest object") and tall/flat shape
words, over the candidates' mean colour, pixel area, image position and depth. Open-vocabulary
models (weights by path) plug in behind the same ``Grounder`` interface: ``clip``
(``services/vision/clip/grounder.py``) ranks the candidates by CLIP's image-text similarity and
keeps this module's ordering words (biggest, leftmost, nearest...), which CLIP does not resolve.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

from services.vision.segmentation import SegmentationError

COLOUR_WORDS = {
    "red": "red", "crimson": "red", "green": "green", "blue": "blue", "navy": "blue", "yellow": "yellow",
    "orange": "orange", "purple": "purple", "violet": "purple", "white": "white", "black": "black", "dark": "black",
}
SMALL = {"small", "smallest", "little", "tiny"}
BIG = {"big", "biggest", "large", "largest"}
LEFT, RIGHT = {"left", "leftmost"}, {"right", "rightmost"}
NEAR, FAR = {"near", "nearest", "closest", "close"}, {"far", "farthest", "furthest"}
MIDDLE = {"middle", "centre", "center", "central"}
TALL = {"tall", "cup", "mug", "can", "bottle", "glass"}
FLAT = {"flat", "box", "block", "cube", "brick"}


@dataclass(frozen=True)
class Region:
    """A candidate segment and what grounding needs of it."""

    mask: np.ndarray
    colour: str
    area_px: int
    centre_x_px: float
    depth_m: float
    aspect: float  # image height / width of the segment: > 1.3 reads as tall


class Grounder(Protocol):
    def ground(self, text: str, regions: list[Region], rgb: np.ndarray) -> list[int]:
        """Indices of ``regions`` that match ``text``, best first (``rgb``: the frame's colour
        image, for the models that look at the pixels); raises ``SegmentationError`` if none does."""


GROUNDERS = {"words": "services.vision.grounding:WordGrounder", "clip": "services.vision.clip.grounder:ClipGrounder"}
"""Grounder name -> ``module:Class``: ``words`` is the embedded default, ``clip`` needs weights."""
ORDERING = BIG | SMALL | LEFT | RIGHT | NEAR | FAR | MIDDLE


def words_of(text: str) -> list[str]:
    return re.findall(r"[a-z]+", text.lower())


def order(words: set[str], regions: list[Region], keep: list[int]) -> list[int] | None:
    """``keep`` sorted by the text's ordering word (size, left/right, near/far, middle); None when
    the text has none."""
    if words & BIG:
        return sorted(keep, key=lambda i: -regions[i].area_px)
    if words & SMALL:
        return sorted(keep, key=lambda i: regions[i].area_px)
    if words & LEFT:
        return sorted(keep, key=lambda i: regions[i].centre_x_px)
    if words & RIGHT:
        return sorted(keep, key=lambda i: -regions[i].centre_x_px)
    if words & NEAR:
        return sorted(keep, key=lambda i: regions[i].depth_m)
    if words & FAR:
        return sorted(keep, key=lambda i: -regions[i].depth_m)
    if words & MIDDLE:
        centre = np.mean([regions[i].centre_x_px for i in keep])
        return sorted(keep, key=lambda i: abs(regions[i].centre_x_px - centre))
    return None


def colour_name(rgb: np.ndarray, mask: np.ndarray) -> str:
    """The colour word for the median colour under ``mask``."""
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)[mask]
    h, s, v = (float(np.median(hsv[:, i])) for i in range(3))
    if v < 60:
        return "black"
    if s < 45:
        return "white" if v > 110 else "black"
    hue = h * 2  # OpenCV hue is 0..180
    for name, upper in (("red", 12), ("orange", 38), ("yellow", 70), ("green", 170), ("blue", 255), ("purple", 330), ("red", 361)):
        if hue < upper:
            return name
    return "red"


def describe(rgb: np.ndarray, depth_m: np.ndarray, mask: np.ndarray) -> Region:
    ys, xs = np.nonzero(mask)
    z = depth_m[mask]
    z = z[z > 0]
    height, width = ys.max() - ys.min() + 1, xs.max() - xs.min() + 1
    return Region(mask, colour_name(rgb, mask), int(mask.sum()), float(xs.mean()), float(np.median(z)) if len(z) else np.inf,
                  float(height / max(width, 1)))


class WordGrounder:
    """Colour, size, position and shape words, with superlatives picking one."""

    name = "words"

    def ground(self, text: str, regions: list[Region], rgb: np.ndarray | None = None) -> list[int]:
        words = set(words_of(text))
        keep = list(range(len(regions)))
        colours = {COLOUR_WORDS[w] for w in words if w in COLOUR_WORDS}
        if colours:
            keep = [i for i in keep if regions[i].colour in colours]
            if not keep:
                raise SegmentationError(f"nothing {'/'.join(sorted(colours))} in view")
        if words & TALL and not words & FLAT:
            keep = [i for i in keep if regions[i].aspect > 1.1] or keep
        elif words & FLAT and not words & TALL:
            keep = [i for i in keep if regions[i].aspect <= 1.3] or keep
        if not keep:
            raise SegmentationError(f"no object matches {text!r}")
        ordered = order(words, regions, keep)
        return ordered if ordered is not None else sorted(keep, key=lambda i: -regions[i].area_px)  # the biggest match first
