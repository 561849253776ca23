"""Text grounding: pick, among candidate segments, the one a phrase describes.

``WordGrounder`` is the embedded default: it understands colour words ("the red cup"), size words
("the biggest box"), position words ("on the left", "the nearest object"), tall/flat shape words,
"cube" against "block" (the depth's height over width) and round things ("ball", "egg": the
outline's fill of its fitted ellipse), over the candidates' mean colour,
pixel area, image position and depth. Open-vocabulary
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

from services.vision.segmentation import SegmentationError, cut_by_border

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
FLAT = {"flat", "box", "cube", "brick"}
"""A block stands taller than wide (``BLOCK``), and its image is as tall as a cup's: not here."""
CUBE, BLOCK = {"cube", "cubes"}, {"block", "blocks"}
ROUND = {"ball", "balls", "egg", "eggs", "sphere", "round"}
ROUND_FILL = 0.96
"""A silhouette filling this much of the ellipse fitted to it (``roundness``) or more reads as
round: every ball and egg seen whole from the start pose of seeds 0-19 measures 0.988-0.994,
every cube, block, can and cup 0.68-0.92 (a box's outline is a hexagon or a square)."""
CUBE_RATIO = 1.35
"""A box this much taller than its narrow side (``Region.shape_ratio``, from the depth) or more
reads as a block standing up; less, as a cube (a whole view of a cube measures 1.0-1.15, a block 1.5-2.5)."""


@dataclass(frozen=True)
class Region:
    """A candidate segment and what grounding needs of it."""

    mask: np.ndarray
    colour: str
    area_px: int
    centre_x_px: float
    depth_m: float
    aspect: float  # image height / width of the segment: > 1.3 reads as tall
    shape_ratio: float | None = None
    """Its height above the support over the narrow side of its footprint, from the depth (None:
    not measured): a cube's is about 1, a block standing up's more (``CUBE_RATIO``)."""
    roundness: float | None = None
    """How much of the ellipse fitted to its outline the outline fills (``roundness``; None: not
    measured): a ball's or an egg's about 0.99, anything with corners or flat sides less (``ROUND_FILL``)."""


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


def by_shape(words: set[str], regions: list[Region], keep: list[int]) -> list[int]:
    """``keep`` narrowed by "ball" or "egg" (a round outline, ``Region.roundness``; those seen
    whole and not round are left out even if none is left: the search looks on), by any other
    kind (not round: a can seen from above is), and by "cube" (about as tall as wide) or "block" (standing taller than its
    narrow side), where the depth measured the shape (``Region.shape_ratio``); at each step all
    of it where none matches (a cube seen only in part measures tall, a ball cut by the image's
    border has no round outline)."""
    def ratio(i: int) -> float | None:
        return regions[i].shape_ratio

    def rounded(i: int) -> bool | None:
        r = regions[i].roundness
        return None if r is None else r >= ROUND_FILL
    if words & ROUND:  # a ball or an egg seen whole is round from any side: one that is not, is not it
        keep = [i for i in keep if rounded(i) is not False]
        if not keep:
            return []
    elif words & (CUBE | BLOCK | TALL | FLAT):
        keep = [i for i in keep if rounded(i) is False] or keep
    if words & CUBE and not words & BLOCK:
        return [i for i in keep if (r := ratio(i)) is not None and r < CUBE_RATIO] or keep
    if words & BLOCK and not words & CUBE:
        return [i for i in keep if (r := ratio(i)) is not None and r >= CUBE_RATIO] or keep
    return keep


def colour_name(rgb: np.ndarray, mask: np.ndarray) -> str:
    """The colour word for the median colour under ``mask`` (only its pixels are converted)."""
    hsv = cv2.cvtColor(np.ascontiguousarray(rgb[mask])[None], cv2.COLOR_RGB2HSV)[0]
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


def looks(rgb: np.ndarray, mask: np.ndarray) -> str:
    """What the object under ``mask`` looks like, as a text prompt this module grounds: its colour
    ("the black object"; the colour is what the embedded grounder and CLIP both resolve, shape
    words measured on a view cut by the border mislead). Nearness to where it was decides among
    objects of one colour (the grasp's ``look_again``)."""
    return f"the {colour_name(rgb, mask)} object"


def roundness(mask: np.ndarray) -> float | None:
    """The area of the convex hull of ``mask``'s largest outline over that of the ellipse fitted
    to the hull: about 0.99 for a ball's or an egg's silhouette, at most 0.92 for a box's, a
    can's or a cup's (``ROUND_FILL``). None where the outline is too small to fit, or cut by the
    image's border (``cut_by_border``: the outline there is the border's)."""
    if not mask.any() or cut_by_border(mask):
        return None
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return None
    hull = cv2.convexHull(max(contours, key=cv2.contourArea))
    if len(hull) < 5:
        return None
    _, (a, b), _ = cv2.fitEllipse(hull)
    return float(cv2.contourArea(hull) / (np.pi * a * b / 4)) if a * b > 0 else None


def describe(rgb: np.ndarray, depth_m: np.ndarray, mask: np.ndarray, shape_ratio: float | None = None) -> Region:
    ys, xs = np.nonzero(mask)
    z = depth_m[mask]
    z = z[z > 0]
    height, width = ys.max() - ys.min() + 1, xs.max() - xs.min() + 1
    return Region(mask, colour_name(rgb, mask), int(mask.sum()), float(xs.mean()), float(np.median(z)) if len(z) else np.inf,
                  float(height / max(width, 1)), shape_ratio, roundness(mask))


def shape_ratio(points: np.ndarray, height_m: np.ndarray, normal: np.ndarray) -> float | None:
    """An object's height over the narrow side of its footprint, from its measured ``points``
    (camera frame, N x 3), their ``height_m`` above the support plane and the plane's unit
    ``normal``: the 95th percentile height over the 5-95 percentile extent of the points, in the
    plane, across their principal axis. None from under 30 points."""
    if len(points) < 30:
        return None
    n = np.asarray(normal, dtype=np.float64)
    u = np.cross(n, [0.0, 1.0, 0.0])
    u = u / np.linalg.norm(u) if np.linalg.norm(u) > 1e-6 else np.array([1.0, 0.0, 0.0])
    v = np.cross(n, u)
    flat = np.stack([points @ u, points @ v], axis=1)
    flat = flat - flat.mean(axis=0)
    _, axes = np.linalg.eigh(np.cov(flat.T))
    along = flat @ axes
    narrow = float((np.percentile(along, 95, axis=0) - np.percentile(along, 5, axis=0)).min())
    return float(np.percentile(height_m, 95)) / max(narrow, 1e-3)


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
        keep = by_shape(words, regions, keep)
        if not keep:
            raise SegmentationError(f"no object matches {text!r}")
        ordered = order(words, regions, keep)
        return ordered if ordered is not None else sorted(keep, key=lambda i: -regions[i].area_px)  # the biggest match first
