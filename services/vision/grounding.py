"""Text grounding: pick, among candidate segments, the one a phrase describes.

``WordGrounder`` is the embedded default: it understands colour words ("the red cup"), size words
("the biggest box"), position words ("on the left", "the nearest object") and tall/flat shape
words, over the candidates' mean colour, pixel area, image position and depth. An open-vocabulary
model (weights by path) plugs in behind the same ``Grounder`` interface later in issue #4.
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
    def ground(self, text: str, regions: list[Region]) -> list[int]:
        """Indices of ``regions`` that match ``text``, best first."""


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

    def ground(self, text: str, regions: list[Region]) -> list[int]:
        words = set(re.findall(r"[a-z]+", text.lower()))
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
        key = None
        if words & BIG:
            key = lambda i: -regions[i].area_px  # noqa: E731
        elif words & SMALL:
            key = lambda i: regions[i].area_px  # noqa: E731
        elif words & LEFT:
            key = lambda i: regions[i].centre_x_px  # noqa: E731
        elif words & RIGHT:
            key = lambda i: -regions[i].centre_x_px  # noqa: E731
        elif words & NEAR:
            key = lambda i: regions[i].depth_m  # noqa: E731
        elif words & FAR:
            key = lambda i: -regions[i].depth_m  # noqa: E731
        elif words & MIDDLE:
            centre = np.mean([regions[i].centre_x_px for i in keep])
            key = lambda i: abs(regions[i].centre_x_px - centre)  # noqa: E731
        else:  # no ordering word: the biggest match first
            key = lambda i: -regions[i].area_px  # noqa: E731
        return sorted(keep, key=key)
