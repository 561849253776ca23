"""Eye-in-hand tracking of one confirmed target, frame after frame, while the arm (and the camera
on it) moves.

Each frame: the last 3D estimate (arm base frame, which does not move with the arm) is projected
into the new frame with FK at that frame's capture joint state; the segmenter is re-prompted
there (a click, then a small ring of clicks if that misses); the new mask is localized, and
accepted only if its 3D point is near the prediction (farther, by the size seen, after a view cut
by the image's border) and its colour matches the target's. A miss
lowers the confidence; after ``lost_after`` misses in a row the track is reported lost, and the
tracker keeps searching a wider ring until the target is seen again.

When the base drives, the arm base frame moves with it: given the base's pose at each frame in a
frame fixed to the world (``T_odom_arm``: the odometry frame, or the map where the base's SLAM
corrects the odometry; the vision service says which), the estimate is carried along (the target
stays put there) before it is projected, so a target tracked while the base approaches it is not
lost. Odometry slips (a crawler's turn most): the jump gate widens by ``ODOMETRY_SLIP`` of how
far the estimate was carried since the target was last seen.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from common.robot import ROBOT
from common.robot.kinematics import fk
from common.schemas import HeightMap, PixelBox, PromptPoint, RGBDFrame, SegmentationPrompt, TrackUpdate
from services.vision.localization import LocalizationError, Room, hand_room, localize
from services.vision.segmentation import SegmentationError, Segmenter, cut_by_border

log = logging.getLogger("mobigrasp.vision.tracker")
FINGER_STRIP_M = ROBOT.gripper.finger_depth_m + 0.01
"""The strip the fingers go down in, across the axis they close along (their depth, 5 mm spare a side)."""
ODOMETRY_SLIP = 0.15
"""What share of the motion odometry reports a crawler may not have made (its tracks slip, turning
most): an estimate carried by odometry is that uncertain, and the jump gate widens by as much."""


def _point(v: np.ndarray) -> tuple[float, float, float]:
    """A 3-vector as the (x, y, z) floats of a message."""
    return float(v[0]), float(v[1]), float(v[2])


def colour_signature(rgb: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """A normalized hue-saturation histogram of the masked pixels."""
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    hist = cv2.calcHist([hsv], [0, 1], mask.astype(np.uint8), [18, 8], [0, 180, 0, 256])
    return cv2.normalize(hist, hist).flatten()


@dataclass
class Track:
    track_id: str
    point_arm: np.ndarray
    signature: np.ndarray
    last_seen_ns: int
    confidence: float = 1.0
    misses: int = 0
    lost: bool = False
    mask: np.ndarray | None = None
    box: PixelBox | None = None
    extent: tuple[float, float, float] | None = None
    axis: tuple[float, float, float] | None = None
    top_z: float | None = None
    support_z: float | None = None
    clear: Room | None = None
    """The finger room beside it in the frame it was last seen in (``localization.finger_room``)."""
    around: HeightMap | None = None
    """What stands around it in that frame (``localization.surroundings``)."""
    cut: bool = False
    """Last seen cut by the image's border (``cut_by_border``): the next view seen whole may place it farther off."""
    history: list[float] = field(default_factory=list)
    T_odom_arm: np.ndarray | None = None
    carried_m: float = 0.0
    """How far the estimate may be off from being carried by odometry since the target was last
    seen (a crawler's tracks slip: ``ODOMETRY_SLIP`` of each motion): widens the jump gate."""
    """The arm base frame in the odometry frame when ``point_arm`` was last carried or seen."""


class Tracker:
    """Follows one target with any :class:`Segmenter` backend."""

    def __init__(self, segmenter: Segmenter, max_jump_m: float = 0.05, min_similarity: float = 0.5, lost_after: int = 5) -> None:
        self.segmenter = segmenter
        self.max_jump_m = max_jump_m
        self.min_similarity = min_similarity
        self.lost_after = lost_after
        self.track: Track | None = None

    def start(self, track_id: str, frame: RGBDFrame, mask: np.ndarray, T_odom_arm: np.ndarray | None = None) -> TrackUpdate:
        """Begin with the operator-confirmed ``mask`` on ``frame`` (which must carry its joint
        state); ``T_odom_arm``: the arm base frame in the odometry frame at the frame's time."""
        if frame.joint_state is None:
            raise LocalizationError("the frame has no joint state: the target cannot be placed in the arm base frame")
        loc = localize(frame, mask)
        clear, around = hand_room(frame, mask, loc, FINGER_STRIP_M)
        self.track = Track(track_id, np.array(loc.point_base_m), colour_signature(frame.color, mask), frame.stamp_ns,
                           mask=mask, extent=loc.extent_m, axis=loc.major_axis, top_z=loc.top_z_m, support_z=loc.support_z_m,
                           clear=clear, around=around, T_odom_arm=T_odom_arm, cut=cut_by_border(mask))
        return self._update_message(frame, loc.point_camera_m, seen=True)

    def stop(self) -> None:
        self.track = None

    def update(self, frame: RGBDFrame, T_odom_arm: np.ndarray | None = None) -> TrackUpdate:
        """The target in ``frame``: found (mask, point), or missed (the last estimate, lower
        confidence). ``T_odom_arm``: where the arm base frame is now (the base may have moved)."""
        track = self.track
        if track is None:
            raise SegmentationError("no target is being tracked")
        if frame.joint_state is None:
            raise LocalizationError("the frame has no joint state: the target's projection is unknown")
        if T_odom_arm is not None:
            if track.T_odom_arm is not None:  # the base moved the arm's frame: the target stayed
                moved = np.linalg.solve(T_odom_arm, track.T_odom_arm)
                before = track.point_arm
                track.point_arm = moved[:3, :3] @ track.point_arm + moved[:3, 3]
                track.carried_m += ODOMETRY_SLIP * float(np.linalg.norm(track.point_arm - before))
            track.T_odom_arm = T_odom_arm
        T_arm_camera = fk(frame.joint_state.position, "camera")
        T_camera_arm = np.linalg.inv(T_arm_camera)
        p = T_camera_arm[:3, :3] @ track.point_arm + T_camera_arm[:3, 3]
        found = None
        if p[2] > 0.05:
            k = frame.intrinsics
            u, v = k.fx_px * p[0] / p[2] + k.cx_px, k.fy_px * p[1] / p[2] + k.cy_px
            found = self._search(frame, u, v, wide=track.lost)
        if found is not None:
            mask, loc = found
            track.point_arm = np.array(loc.point_base_m)
            track.mask, track.extent, track.axis, track.top_z = mask, loc.extent_m, loc.major_axis, loc.top_z_m
            track.support_z = loc.support_z_m if loc.support_z_m is not None else track.support_z
            track.clear, track.around = hand_room(frame, mask, loc, FINGER_STRIP_M, support_z_m=track.support_z)
            track.signature = 0.8 * track.signature + 0.2 * colour_signature(frame.color, mask)
            track.last_seen_ns, track.misses, track.lost, track.carried_m = frame.stamp_ns, 0, False, 0.0
            track.cut = cut_by_border(mask)
            track.confidence = min(1.0, 0.5 + 0.5 * loc.quality)
            return self._update_message(frame, loc.point_camera_m, seen=True)
        track.misses += 1
        track.confidence *= 0.7
        track.lost = track.misses >= self.lost_after
        track.mask = None
        return self._update_message(frame, _point(p), seen=False)

    def _search(self, frame: RGBDFrame, u: float, v: float, wide: bool):
        h, w = frame.depth.shape
        emb = self.segmenter.set_image(frame)
        why: list[str] = []
        radii = (0, 12, 30, 60, 100) if wide else (0, 12, 24)
        for r in radii:
            for a in (0.0,) if r == 0 else np.linspace(0, 2 * math.pi, 8, endpoint=False):
                x, y = u + r * math.cos(a), v + r * math.sin(a)
                if not (0 <= x < w and 0 <= y < h):
                    continue
                try:
                    mask = self.segmenter.predict(emb, SegmentationPrompt(points=(PromptPoint(x_px=x, y_px=y),)))[0].mask
                    loc = localize(frame, mask)
                except (SegmentationError, LocalizationError) as exc:
                    why.append(f"({x:.0f}, {y:.0f}): {exc}")
                    continue
                verdict = self._consistent(frame, mask, np.array(loc.point_base_m), wide)
                if not verdict:
                    return mask, loc
                why.append(f"({x:.0f}, {y:.0f}): {verdict}")
        log.debug("track %s missed in frame %d: %s", self.track.track_id if self.track else "-", frame.sequence, "; ".join(why[:4]))
        return None

    def _consistent(self, frame: RGBDFrame, mask: np.ndarray, point: np.ndarray, wide: bool) -> str:
        """Why the view is not the target (empty: it is)."""
        track = self.track
        assert track is not None  # only called while tracking
        jump = float(np.linalg.norm(point - track.point_arm))
        limit = (3 * self.max_jump_m if wide else self.max_jump_m) + track.carried_m
        if track.cut and track.extent is not None:  # seen in part: the whole may lie up to its seen size farther on
            limit += max(track.extent[0], track.extent[1])
        if jump > limit:
            return f"{jump * 1000:.0f} mm from the prediction (limit {limit * 1000:.0f})"
        similarity = float(cv2.compareHist(track.signature.astype(np.float32), colour_signature(frame.color, mask), cv2.HISTCMP_CORREL))
        return "" if similarity >= self.min_similarity else f"colour similarity {similarity:.2f} (need {self.min_similarity:g})"

    def _update_message(self, frame: RGBDFrame, point_camera: tuple[float, float, float], seen: bool) -> TrackUpdate:
        track = self.track
        assert track is not None
        box = None
        if seen and track.mask is not None:
            ys, xs = np.nonzero(track.mask)
            box = PixelBox(x0_px=float(xs.min()), y0_px=float(ys.min()), x1_px=float(xs.max() + 1), y1_px=float(ys.max() + 1))
        return TrackUpdate(
            stamp_ns=frame.stamp_ns, track_id=track.track_id,
            frame_ref=frame.ref(),
            mask=track.mask if seen else None, box=box, point_camera_m=point_camera,
            point_base_m=_point(track.point_arm), extent_m=track.extent, major_axis_base=track.axis,
            top_z_m=track.top_z, support_z_m=track.support_z, clear_m=track.clear.clear_m if track.clear is not None else None,
            clear_by_view=track.clear.by_view if track.clear is not None else None, surroundings=track.around,
            confidence=float(np.clip(track.confidence, 0.0, 1.0)), age_ms=max(0.0, (frame.stamp_ns - track.last_seen_ns) / 1e6),
            lost=track.lost,
        )
