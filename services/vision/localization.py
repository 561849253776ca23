"""3D localization of a segmented object: a robust depth over the mask, deprojected with the
frame's own intrinsics, moved into the arm base frame with FK at the frame's capture joint state
and the hand-eye transform; and the object's extent, principal axes and width across its narrow
side, for choosing the grasp. When the depth is not good enough it refuses, with the reason: it
never guesses a point.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np

from common.errors import MobigraspError
from common.robot.kinematics import T_flange_camera, fk
from common.schemas import HeightMap, RGBDFrame
from common.schemas.types import HEIGHT_UNSEEN

MIN_VALID_PX = 50
TRIM = (10.0, 90.0)  # percentiles of depth kept: drops background bleed and flying pixels


class LocalizationError(MobigraspError, ValueError):
    """The mask's depth cannot give a trustworthy 3D point; the message says why."""


@dataclass(frozen=True)
class Localization:
    point_camera_m: tuple[float, float, float]
    """Centroid of the trusted points, camera optical frame."""
    point_base_m: tuple[float, float, float] | None
    """The object's centre in the arm base frame (None when the frame carries no joint state): seen
    from above, the centre of the smallest rectangle around its trusted points (x, y), and their
    mean height (z). Not their centroid: from an oblique view that is pulled toward the camera by
    the side faces it sees (15 mm for the twin's objects, median, against 3.5 mm), and a grasp aimed
    there puts a finger on the object's far edge."""
    quality: float
    """In [0, 1]: share of the mask with trusted depth, lowered by depth spread."""
    valid_px: int
    extent_m: tuple[float, float, float]
    """Size along the principal axes (major, minor horizontal, vertical), arm base frame when known."""
    major_axis: tuple[float, float, float]
    """Unit direction of the major horizontal axis, same frame as ``extent_m``."""
    width_m: float
    """Across the narrow side: what the gripper must open to (before its margin). The larger of
    the points' horizontal minor extent and the mask's narrow side at the object's depth."""
    top_z_m: float | None = None
    """The object's highest trusted points (95th percentile of z), arm base frame."""
    support_z_m: float | None = None
    """The surface it stands on: the median height of a ring of depth around the mask that
    lies below the object's top, arm base frame (None where too little of the ring has depth)."""


def localize(frame: RGBDFrame, mask: np.ndarray, erode_px: int = 3) -> Localization:
    """Locate the object under ``mask`` (H x W bool) in ``frame``. Raises LocalizationError."""
    if mask.shape != frame.depth.shape:
        raise LocalizationError(f"mask {mask.shape} does not match the frame {frame.depth.shape}")
    core = cv2.erode(mask.astype(np.uint8), np.ones((2 * erode_px + 1,) * 2, np.uint8)).astype(bool) if erode_px else mask
    if core.sum() < MIN_VALID_PX:  # a thin object: use the mask as it is
        core = mask
    z = frame.depth[core].astype(np.float64) * frame.depth_scale_m
    ys, xs = np.nonzero(core)
    ok = z > 0
    if ok.sum() < MIN_VALID_PX:
        raise LocalizationError(f"only {int(ok.sum())} of {int(core.sum())} mask pixels have depth (need {MIN_VALID_PX})")
    z, xs, ys = z[ok], xs[ok], ys[ok]
    lo, hi = np.percentile(z, TRIM)
    keep = (z >= lo) & (z <= hi)
    if keep.sum() < MIN_VALID_PX:
        raise LocalizationError("the mask's depth is too scattered to trust")
    z, xs, ys = z[keep], xs[keep], ys[keep]
    k = frame.intrinsics
    pts = np.stack([(xs - k.cx_px) / k.fx_px * z, (ys - k.cy_px) / k.fy_px * z, z], axis=1)
    centroid = pts.mean(axis=0)
    spread = float(np.std(z))
    quality = float(np.clip(ok.mean() * (1.0 - min(spread / max(centroid[2] * 0.1, 1e-6), 1.0) * 0.5), 0.0, 1.0))
    point_base = top_z = support_z = None
    frame_pts = pts
    if frame.joint_state is not None:
        T = fk(frame.joint_state.position)  # flange in the arm base at capture
        T_arm_camera = T @ T_flange_camera()
        frame_pts = pts @ T_arm_camera[:3, :3].T + T_arm_camera[:3, 3]
        top_z = float(np.percentile(frame_pts[:, 2], 95))
        support_z = _support_z(frame, mask, T_arm_camera, top_z)
    extent, major, width, centre = _shape(frame_pts, vertical_known=frame.joint_state is not None)
    if frame.joint_state is not None:
        point_base = (float(centre[0]), float(centre[1]), float(frame_pts[:, 2].mean()))
    # From one oblique view the trusted points may be a single face (a line seen from above):
    # the mask's own narrow side, at the object's depth, bounds the width from the other side.
    (_, _), (rw, rh), _ = cv2.minAreaRect(np.column_stack(np.nonzero(mask)[::-1]).astype(np.float32))
    width = max(width, min(rw, rh) * float(centroid[2]) / k.fx_px)
    return Localization(tuple(float(v) for v in centroid), point_base, quality, int(len(z)), extent, major, width,  # type: ignore[arg-type]
                        top_z, support_z)


RING_PX = (4, 16)  # the ring around the mask that the support height is read from, pixels out


def _support_z(frame: RGBDFrame, mask: np.ndarray, T_arm_camera: np.ndarray, top_z: float) -> float | None:
    ys, xs = np.nonzero(mask)  # the ring is made in the mask's box, grown by the ring's width (not the whole frame)
    h, w = mask.shape
    y0, y1 = max(0, ys.min() - RING_PX[1]), min(h, ys.max() + RING_PX[1] + 1)
    x0, x1 = max(0, xs.min() - RING_PX[1]), min(w, xs.max() + RING_PX[1] + 1)
    roi = mask[y0:y1, x0:x1].astype(np.uint8)
    inner = cv2.dilate(roi, np.ones((2 * RING_PX[0] + 1,) * 2, np.uint8))
    outer = cv2.dilate(roi, np.ones((2 * RING_PX[1] + 1,) * 2, np.uint8))
    ring = (outer > 0) & (inner == 0)
    z = frame.depth[y0:y1, x0:x1][ring].astype(np.float64) * frame.depth_scale_m
    ys, xs = np.nonzero(ring)
    ys, xs = ys + y0, xs + x0
    ok = z > 0
    if ok.sum() < MIN_VALID_PX:
        return None
    k = frame.intrinsics
    pts = np.stack([(xs[ok] - k.cx_px) / k.fx_px * z[ok], (ys[ok] - k.cy_px) / k.fy_px * z[ok], z[ok]], axis=1)
    heights = pts @ T_arm_camera[2, :3] + T_arm_camera[2, 3]
    below = heights[heights < top_z - 0.01]  # the neighbours' tops and the object's own edge are not the support
    if len(below) < MIN_VALID_PX:
        return None
    return float(np.median(below))


ROOM_M = 0.06
"""How far from the object's centre the finger room is looked for; farther counts as free (an
open finger's outer face is at most 5.5 cm out)."""
ROOM_ABOVE_SUPPORT_M = 0.008
"""A point this far above the support (or higher) beside the object stands in a finger's way."""
ROOM_MASK_GROW_PX = 4
"""The mask grown by this much before its surroundings are read: its own edge is not a neighbour."""
ROOM_BLANK_PX = 9
"""Pixels without depth count beside the object where they are most of a square this wide around
them (a dark surface, whose depth is mostly missing)."""
ROOM_MIN_POINTS = 3
"""The nearest few points of a neighbour are ignored below this many (a stray pixel is not one)."""
ROOM_STEP_PX = 2
"""The room is read from every second pixel each way (a neighbour is tens of pixels wide)."""
SURROUND_HALF_M = 0.07
"""``surroundings`` reaches this far from the object's centre each way: the palm (4.5 cm along
the closing, 2.5 cm across) and the open fingers' outer faces (5.5 cm), with room to spare."""
SURROUND_CELL_M = 0.005


def _beside(frame: RGBDFrame, mask: np.ndarray, loc: Localization, room_m: float, support: float) -> np.ndarray:
    """What is seen beside the object out to ``room_m`` from its mask (N x 3, arm base frame):
    depth points outside the mask (the support too), and pixels without depth (a black surface:
    something may stand there), placed where their ray crosses the height of the object's top.
    Every ``ROOM_STEP_PX``-th pixel each way is read."""
    assert frame.joint_state is not None
    k = frame.intrinsics
    z_obj = loc.point_camera_m[2]
    grow = int(math.ceil(room_m * 1.2 * k.fx_px / max(z_obj, 0.05)))  # the room, in pixels at the object's depth (and nearer)
    ys, xs = np.nonzero(mask)
    h, w = mask.shape
    y0, y1 = max(0, ys.min() - grow), min(h, ys.max() + grow + 1)
    x0, x1 = max(0, xs.min() - grow), min(w, xs.max() + grow + 1)
    own = cv2.dilate(mask[y0:y1, x0:x1].astype(np.uint8), np.ones((2 * ROOM_MASK_GROW_PX + 1,) * 2, np.uint8)) > 0
    depth = frame.depth[y0:y1, x0:x1].astype(np.float64) * frame.depth_scale_m
    T = fk(frame.joint_state.position) @ T_flange_camera()
    # without depth: only where it is a surface's worth (a black object), not the thin seams of
    # missing depth along edges
    blank = cv2.blur((depth <= 0).astype(np.float32), (ROOM_BLANK_PX, ROOM_BLANK_PX)) > 0.5
    read = np.zeros_like(own)
    read[::ROOM_STEP_PX, ::ROOM_STEP_PX] = True
    vy, vx = np.nonzero(read & ~own & ((depth > 0) | blank))
    rays = np.stack([(vx + x0 - k.cx_px) / k.fx_px, (vy + y0 - k.cy_px) / k.fy_px, np.ones(len(vx))], axis=1) @ T[:3, :3].T
    z = depth[vy, vx]
    seen = z > 0
    pts = rays[seen] * z[seen, None] + T[:3, 3]
    # no depth (a black surface, a shadow): something may stand there; where its ray crosses the
    # height of the object's top, it is taken to stand
    top = loc.top_z_m if loc.top_z_m is not None else support + 0.03
    dark = rays[~seen]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (top - T[2, 3]) / dark[:, 2]
    dark = dark[np.isfinite(s) & (s > 0)] * s[np.isfinite(s) & (s > 0), None] + T[:3, 3]
    return np.concatenate([pts, dark])


def _support(loc: Localization, support_z_m: float | None) -> float | None:
    return loc.support_z_m if loc.support_z_m is not None else support_z_m


class Room(NamedTuple):
    """``finger_room``'s answer: the room along the object's two axes (``(across_minor,
    across_major)``, m) and, for each, whether it ends at the image's edge rather than at
    something seen (``by_view``): there the room is only as far as the view showed, and a view
    that showed more says more."""

    clear_m: tuple[float, float]
    by_view: tuple[bool, bool]


def hand_room(frame: RGBDFrame, mask: np.ndarray, loc: Localization, strip_m: float,
              support_z_m: float | None = None) -> tuple[Room | None, HeightMap | None]:
    """``finger_room`` and ``surroundings`` from one read of the depth beside the object."""
    support = _support(loc, support_z_m)
    if frame.joint_state is None or loc.point_base_m is None or support is None:
        return None, None
    beside = _beside(frame, mask, loc, max(ROOM_M, SURROUND_HALF_M * math.sqrt(2)), support)
    return (finger_room(frame, mask, loc, strip_m, support_z_m=support, beside=beside),
            surroundings(frame, mask, loc, support_z_m=support, beside=beside))


def finger_room(frame: RGBDFrame, mask: np.ndarray, loc: Localization, strip_m: float, room_m: float = ROOM_M,
                support_z_m: float | None = None, beside: np.ndarray | None = None) -> Room | None:
    """The free room beside the object for a parallel gripper's fingers, arm base frame:
    ``(across_minor, across_major)``, each the distance from the object's centre (``loc``'s
    point) to the nearest thing standing beside it along that axis, within a strip ``strip_m``
    wide across it (where the fingers go), looked for out to ``room_m`` (none nearer: ``room_m``).
    What stands beside it is ``_beside``'s; those between the object's own sides (nearer the
    centre along the axis than its half size) are not in a finger's way. The support is
    ``loc``'s, else ``support_z_m`` (seen before). Where the image ends nearer than that along
    an axis, the room is as far as it shows (what stands beyond is unknown), and that axis is
    marked ``by_view`` (the ``Room``). None without a
    joint state or a support. ``beside``: ``_beside``'s points, where already read (out to
    ``room_m`` or farther)."""
    support = _support(loc, support_z_m)
    if frame.joint_state is None or loc.point_base_m is None or support is None:
        return None
    centre = np.asarray(loc.point_base_m[:2])
    k = frame.intrinsics
    h, w = mask.shape
    T = fk(frame.joint_state.position) @ T_flange_camera()
    pts = _beside(frame, mask, loc, room_m, support) if beside is None else beside
    pts = pts[pts[:, 2] > support + ROOM_ABOVE_SUPPORT_M]  # what stands: not the support
    major = np.array(loc.major_axis[:2], dtype=np.float64)
    major /= max(float(np.linalg.norm(major)), 1e-9)
    minor = np.array([-major[1], major[0]])
    rel = pts[:, :2] - centre
    along_major, along_minor = rel @ major, rel @ minor
    half_major, half_minor = loc.extent_m[0] / 2, loc.extent_m[1] / 2

    def nearest(along: np.ndarray, across: np.ndarray, half: float) -> float:
        d = np.abs(along[(np.abs(across) < strip_m / 2) & (np.abs(along) > half) & (np.abs(along) < room_m)])
        return float(np.sort(d)[ROOM_MIN_POINTS - 1]) if len(d) >= ROOM_MIN_POINTS else room_m

    def in_view(axis: np.ndarray) -> float:
        """How far out along ``axis`` (both ways) the image shows, at the support's height."""
        steps = np.arange(0.0, room_m + 1e-9, 0.002)
        seen = room_m
        for sign in (1.0, -1.0):
            xy = centre + sign * steps[:, None] * axis
            p = (np.column_stack([xy, np.full(len(steps), support)]) - T[:3, 3]) @ T[:3, :3]  # into the camera frame
            with np.errstate(divide="ignore", invalid="ignore"):
                u, v = k.fx_px * p[:, 0] / p[:, 2] + k.cx_px, k.fy_px * p[:, 1] / p[:, 2] + k.cy_px
            outside = ~((p[:, 2] > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h))
            if outside.any():  # as far as the last step in view
                seen = min(seen, float(steps[max(int(np.argmax(outside)) - 1, 0)]))
        return seen

    seen_minor, seen_major = nearest(along_minor, along_major, half_minor), nearest(along_major, along_minor, half_major)
    view_minor, view_major = in_view(minor), in_view(major)
    return Room((min(seen_minor, view_minor), min(seen_major, view_major)), (view_minor < seen_minor, view_major < seen_major))



def surroundings(frame: RGBDFrame, mask: np.ndarray, loc: Localization, half_m: float = SURROUND_HALF_M, cell_m: float = SURROUND_CELL_M,
                 support_z_m: float | None = None, beside: np.ndarray | None = None) -> HeightMap | None:
    """What is around the object as a ``HeightMap`` (arm base frame) centred on it, ``half_m`` out
    each way in cells of ``cell_m``: the highest of ``_beside``'s points over each cell (the
    support where nothing stands; the object's own pixels left out), ``HEIGHT_UNSEEN`` where none
    fell (out of view, hidden). None without a joint state
    or a support (as ``finger_room``); ``beside`` as there (out to ``half_m`` times sqrt 2)."""
    support = _support(loc, support_z_m)
    if frame.joint_state is None or loc.point_base_m is None or support is None:
        return None
    n = int(round(2 * half_m / cell_m))
    origin = (float(loc.point_base_m[0]) - n * cell_m / 2, float(loc.point_base_m[1]) - n * cell_m / 2)
    pts = _beside(frame, mask, loc, half_m * math.sqrt(2), support) if beside is None else beside
    j = np.floor((pts[:, 0] - origin[0]) / cell_m).astype(int)
    i = np.floor((pts[:, 1] - origin[1]) / cell_m).astype(int)
    inside = (i >= 0) & (i < n) & (j >= 0) & (j < n)
    heights = np.full((n, n), HEIGHT_UNSEEN, dtype=np.int16)
    np.maximum.at(heights, (i[inside], j[inside]), np.clip(np.round(pts[inside, 2] * 1000.0), -32000, 32000).astype(np.int16))
    return HeightMap(origin_m=origin, cell_m=cell_m, heights_mm=heights)


def _shape(points: np.ndarray, vertical_known: bool) -> tuple[tuple[float, float, float], tuple[float, float, float], float, np.ndarray]:
    """The axes: in the base frame, the smallest rectangle around the points seen from above (z
    up: the sides of a box, whichever way it turns; a square's too, where principal axes are
    arbitrary) plus the height, and that rectangle's centre (x, y); in the camera frame, plain PCA
    and the points' centroid."""
    if vertical_known:
        mean = points[:, :2].mean(axis=0)
        (cx, cy), (w, h), angle = cv2.minAreaRect(((points[:, :2] - mean) * 1000.0).astype(np.float32))  # mm: minAreaRect works on pixels
        a = math.radians(angle)
        side_w = np.array([math.cos(a), math.sin(a)])
        major2 = side_w if w >= h else np.array([-side_w[1], side_w[0]])
        extent = (float(max(w, h)) / 1000.0, float(min(w, h)) / 1000.0, float(np.ptp(points[:, 2])))
        return extent, (float(major2[0]), float(major2[1]), 0.0), extent[1], mean + np.array([cx, cy]) / 1000.0
    centred = points - points.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    proj = centred @ vt.T
    ptp, major = np.ptp(proj, axis=0), vt[0]  # 3 each: the points are N x 3
    extent = (float(ptp[0]), float(ptp[1]), float(ptp[2]))
    return extent, (float(major[0]), float(major[1]), float(major[2])), extent[1], points.mean(axis=0)
