"""Where and how to grasp, as pure functions of what the track says: the grasp pose from a track
update (``grasp_geometry``) and a straight approach line to it solved with the arm's IK
(``plan_grasp``). No bus, no clock, no arm: the phase runner (``grasp.py``) calls these, and the
tests and the benchmarks' judge (``bench/judge.py``) call them on synthetic or true tracks."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from common.errors import MobigraspError
from common.robot import ROBOT
from common.robot.kinematics import T_base_arm, fk
from common.schemas import GraspOutcome, HeightMap, TrackUpdate
from services.motion.check import Box
from services.motion.ik import Approach, ArmIK, IKError, Standoff

TIP_CLEARANCE_M = 0.008  # finger tips above the object's estimated bottom
MIN_HEIGHT_M = 0.02  # an object is assumed at least this tall
SUPPORT_BELOW_M = 0.02  # the support surface box's top, below the estimated bottom
SUPPORT_HALF_M = 0.25  # and its half size around the object
MIN_PREGRASP_M = 0.06  # the shortest approach line
WAYPOINT_TOL_M = 0.005  # the approach line's waypoints before the grasp pose: near enough
RETARGET_DEADBAND_M = 0.003  # a track update moving the pre-grasp point less than this leaves the target
FINGER_SPARE_M = 0.008  # the least room an open finger leaves beside the object's side (the estimate's error)
ROOM_SAFETY_M = 0.005  # kept between an open finger's outer face and the nearest thing beside the object
FINGER_MIN_SLACK_M = 0.004  # a gap narrower than a finger and this is taken as no gap
PALM_SPARE_M = 0.005  # kept between the palm's underside (and outline) and what stands beside the object
AVOID_RAD = math.radians(30)  # a closing direction within this of one that met a contact is not taken again
GAZE_PITCH_RAD = (1.0, 1.8)  # the wrist pitches a look may take (``gaze``): from far out to looking down by the base
GAZE_STEP_RAD = 0.02


class GraspStop(MobigraspError):
    """The attempt ends here: ``outcome`` and ``reason`` go into the result; ``standoff`` (an
    ``ik.standoff`` pose) where the base should stand, for ``out_of_reach``; ``retry``: a miss that
    another attempt from a fresh view may overcome (an empty grip, a slip, a contact on the way
    down, the track lost while reaching), where without it the goal ends."""

    def __init__(self, outcome: GraspOutcome, reason: str, standoff: Standoff | None = None, retry: bool = False) -> None:
        super().__init__(reason)
        self.outcome, self.reason, self.standoff, self.retry = GraspOutcome(outcome), reason, standoff, retry


@dataclass(frozen=True)
class GraspGeometry:
    """Where to grasp, ``base_link`` frame: the TCP at ``grasp_m``, the fingers closing along
    ``closing_yaw_rad`` (across the object's narrow side), opened to ``open_width_m`` first; the
    object's estimated ``top_z_m`` and ``bottom_z_m``; ``fingers`` says how the closing and the
    opening were chosen (``fit_fingers``)."""

    grasp_m: np.ndarray
    closing_yaw_rad: float
    open_width_m: float
    top_z_m: float
    bottom_z_m: float
    fingers: str = ""

    @property
    def support(self) -> Box:
        """The surface the object stands on, as an obstacle for the pre-execution check."""
        x, y, z = self.grasp_m[0], self.grasp_m[1], self.bottom_z_m - SUPPORT_BELOW_M
        return Box("support surface", (x - SUPPORT_HALF_M, y - SUPPORT_HALF_M, z - 0.05), (x + SUPPORT_HALF_M, y + SUPPORT_HALF_M, z))


def grasp_geometry(update: TrackUpdate, height_m: float, open_margin_m: float, avoid: tuple[float, ...] = ()) -> GraspGeometry:
    """The grasp for the object as ``update`` sees it: the finger tips ``TIP_CLEARANCE_M`` above
    its bottom, or as deep as the fingers go, whichever is higher. The top and the bottom are
    the track's (its highest points, the surface around it) where it has them; else the top
    from the visible points' centroid and spread, and the object ``height_m`` tall (the
    tallest its views have shown it). ``avoid``: closing directions that met a contact on the
    way down (``fit_fingers``). With the track's ``surroundings``, where the palm would meet what
    stands beside the object before the grasp pose (``palm_depth``), the fingers close the other
    way if the palm clears it there; else as deep all the same (in the twin, grasps made shallow
    to clear the palm slipped in the lift), the plan's text saying so."""
    if update.point_base_m is None or update.extent_m is None:
        raise GraspStop(GraspOutcome.LOST_TARGET, f"track {update.track_id} gives no 3D point in the arm frame")
    g = ROBOT.gripper
    T = T_base_arm()
    x, y, z = update.point_base_m
    p = (T @ np.array([x, y, z, 1.0]))[:3]
    _, minor, vertical = update.extent_m

    def height_in_base(z_arm: float) -> float:
        return float((T @ np.array([x, y, z_arm, 1.0]))[2])

    top = height_in_base(update.top_z_m) if update.top_z_m is not None else float(p[2] + vertical / 2)
    support = height_in_base(update.support_z_m) if update.support_z_m is not None else None
    if support is not None and support < top - 0.75 * MIN_HEIGHT_M:
        height = top - support
    else:  # no surface seen around it (or not below its top): what the views showed
        height = max(height_m, vertical, MIN_HEIGHT_M)
    depth = min(height - TIP_CLEARANCE_M, g.finger_length_m - 0.005)  # how far the tips go below the top
    major = update.major_axis_base or (1.0, 0.0, 0.0)
    major_yaw = math.atan2(major[1], major[0])
    closing, open_width, fingers = fit_fingers(major_yaw, update.extent_m[0], minor, update.clear_m, open_margin_m, avoid)
    if update.surroundings is not None:  # the palm over what stands beside it: the other way where that clears it
        palm = palm_depth(update.surroundings, T, p[:2], closing, top, depth)
        if palm < depth - 0.001:
            other = fit_fingers(major_yaw, update.extent_m[0], minor, update.clear_m, open_margin_m, (*avoid, closing))
            if other[0] != closing and palm_depth(update.surroundings, T, p[:2], other[0], top, depth) >= depth - 0.001:
                closing, open_width, fingers = other
                fingers += ", turned: the palm clears what stands beside it that way"
            else:  # as deep all the same: a shallow grip slips, and contact sensing stops a palm that lands
                fingers += f", the palm may meet something beside it {(depth - palm) * 1000:.0f} mm before the grasp pose"
    tcp_z = top - depth + g.finger_length_m / 2
    return GraspGeometry(np.array([p[0], p[1], tcp_z]), closing, open_width, top, top - height, fingers)


def palm_depth(around: HeightMap, T_base_arm: np.ndarray, centre_m, closing_yaw_rad: float, top_z_m: float, depth_m: float) -> float:
    """How far below the object's top (``top_z_m``, ``base_link``) the finger tips may go, at most
    ``depth_m``, with the palm's underside ``PALM_SPARE_M`` above the highest thing ``around`` shows
    under the palm's outline (the palm centred on ``centre_m``, its width along the closing
    direction, ``PALM_SPARE_M`` wider each way). The object's own points are not in ``around``."""
    g = ROBOT.gripper
    step = around.cell_m / 2
    along = np.arange(-g.palm_width_m / 2 - PALM_SPARE_M, g.palm_width_m / 2 + PALM_SPARE_M + 1e-9, step)
    across = np.arange(-g.palm_depth_m / 2 - PALM_SPARE_M, g.palm_depth_m / 2 + PALM_SPARE_M + 1e-9, step)
    a, b = (v.ravel() for v in np.meshgrid(along, across))
    c, s = math.cos(closing_yaw_rad), math.sin(closing_yaw_rad)
    base = np.column_stack([centre_m[0] + a * c - b * s, centre_m[1] + a * s + b * c, np.zeros(len(a)), np.ones(len(a))])
    arm = base @ np.linalg.inv(T_base_arm).T
    heights = around.highest_m(arm[:, 0], arm[:, 1])
    seen = np.isfinite(heights)
    if not seen.any():
        return depth_m
    z = (np.column_stack([arm[seen, 0], arm[seen, 1], heights[seen], np.ones(int(seen.sum()))]) @ T_base_arm.T)[:, 2]
    highest = float(z.max())
    # the palm's underside is the finger length above the tips: tips at top - depth
    return float(min(depth_m, top_z_m + g.finger_length_m - highest - PALM_SPARE_M))


def fit_fingers(major_yaw: float, major: float, minor: float, clear: tuple[float, float] | None,
                open_margin_m: float, avoid: tuple[float, ...] = ()) -> tuple[float, float, str]:
    """The closing direction, opening and why (yaw rad, width m, text) for an object ``major`` x
    ``minor`` whose major axis points along ``major_yaw``: across its narrow side, opened
    ``open_margin_m`` wider (at least 5 cm). With ``clear`` (the track's room beside it, from its
    centre across its minor and its major axis), each side's gap (from the object's side to the
    nearest thing beside it) is fitted: where a finger fits with ``FINGER_SPARE_M`` to the object
    and ``ROOM_SAFETY_M`` to the neighbour, the opening is narrowed to keep that; where it fits
    with less, the finger goes down the middle of the gap; of the two directions, the one whose
    finger keeps the most room (the narrow side by 5 mm's preference). Where no finger fits
    either gap, the narrow side, as without ``clear``.

    ``avoid``: closing directions (yaw rad, either sign) on which a finger met something on the
    way down (a neighbour the depth did not show: a black one, one taller than the object, the
    palm over it). Those within ``AVOID_RAD`` are not taken again while another fits: the other
    axis, then the diagonals (the object's width across them, no room measured there). Where
    no other direction is left (each met a contact, or is too wide for the gripper), the choice as without ``avoid``."""
    g = ROBOT.gripper
    chosen = _fit_axes(major_yaw, major, minor, clear, open_margin_m, avoid)
    if chosen is not None or not avoid:
        return chosen if chosen is not None else _fit_axes(major_yaw, major, minor, clear, open_margin_m, ())  # type: ignore[return-value]
    for turn in (math.pi / 4, -math.pi / 4):  # the diagonals
        yaw = major_yaw + math.pi / 2 + turn
        across = major * abs(math.sin(turn)) + minor * abs(math.cos(turn))  # a box's width that way (a round one's is less)
        if across + 2 * FINGER_SPARE_M <= g.max_width_m and not _avoided(yaw, avoid):
            width = min(g.max_width_m, max(across + open_margin_m, 0.05))
            return yaw, width, f"diagonally, {math.degrees(turn):+.0f} deg off the narrow side (a finger met something on the way down across both sides)"
    yaw, width, how = _fit_axes(major_yaw, major, minor, clear, open_margin_m, ())  # type: ignore[misc]
    return yaw, width, how + " (no other way left: each met something on the way down or is too wide for the gripper)"


def _avoided(yaw: float, avoid: tuple[float, ...]) -> bool:
    """Whether the closing direction ``yaw`` is within ``AVOID_RAD`` of one in ``avoid`` (the
    fingers are symmetric: yaw and yaw + pi are one direction)."""
    return any(abs((yaw - a + math.pi / 2) % math.pi - math.pi / 2) < AVOID_RAD for a in avoid)


def _fit_axes(major_yaw: float, major: float, minor: float, clear: tuple[float, float] | None,
              open_margin_m: float, avoid: tuple[float, ...]) -> tuple[float, float, str] | None:
    """``fit_fingers`` across the object's two axes, those in ``avoid`` left out (None: none left)."""
    g = ROBOT.gripper
    narrow = major_yaw + math.pi / 2
    if clear is None:
        for yaw, across, side in ((narrow, minor, "narrow"), (major_yaw, major, "long")):
            if not _avoided(yaw, avoid) and (side == "narrow" or across + 2 * FINGER_SPARE_M <= g.max_width_m):
                why = "no room measured beside it" + (", the narrow side met something on the way down" if side == "long" else "")
                return yaw, min(g.max_width_m, max(across + open_margin_m, 0.05)), f"across the {side} side ({why})"
        return None
    best: tuple[float, float, str] | None = None
    best_score = -math.inf
    if not _avoided(narrow, avoid):
        best = (narrow, min(g.max_width_m, max(minor + open_margin_m, 0.05)),
                f"across the narrow side: no room for a finger beside either side "
                f"({clear[0] * 1000:.0f} and {clear[1] * 1000:.0f} mm from its centre)")
    for yaw, across, room, preference, side in ((narrow, minor, clear[0], 0.005, "narrow"),
                                                (major_yaw, major, clear[1], 0.0, "long")):
        if _avoided(yaw, avoid):
            continue
        want = min(g.max_width_m, max(across + open_margin_m, 0.05))
        slack = room - across / 2 - g.finger_thickness_m  # the gap beside the object, less a finger
        if across + 2 * FINGER_SPARE_M > g.max_width_m or slack < FINGER_MIN_SLACK_M:
            continue
        if slack >= FINGER_SPARE_M + ROOM_SAFETY_M:
            width = min(want, 2 * (room - g.finger_thickness_m - ROOM_SAFETY_M))
            score = min((width - across) / 2, FINGER_SPARE_M + ROOM_SAFETY_M)
            how = f", narrowed to the room beside it ({room * 1000:.0f} mm from its centre)" if width < want else ""
        else:  # tight: the finger down the middle of the gap
            width, score = min(across + slack, g.max_width_m), slack / 2
            how = f", the fingers down the middle of a {(room - across / 2) * 1000:.0f} mm gap"
        if score + preference > best_score:
            best, best_score = (yaw, width, f"across the {side} side{how}"), score + preference
    if best is None and _avoided(narrow, avoid):  # the narrow side met something, and the long one has no room measured for a finger
        across = major
        if across + 2 * FINGER_SPARE_M <= g.max_width_m and not _avoided(major_yaw, avoid):
            best = (major_yaw, min(g.max_width_m, max(across + open_margin_m, 0.05)),
                    "across the long side (the narrow side met something on the way down)")
    return best


@dataclass(frozen=True)
class GraspPlan:
    pregrasp: np.ndarray  # joints at the start of the approach line
    line: list[np.ndarray]  # joints along it, the grasp pose last
    axis: np.ndarray  # the approach direction (base_link)
    distance_m: float  # the approach line's length
    mode: Approach  # top, oblique or front


def plan_grasp(ik: ArmIK, geometry: GraspGeometry, approach: Approach = "auto", distance_m: float = 0.12, steps: int = 4,
               seed: np.ndarray | None = None) -> GraspPlan:
    """The grasp pose and a straight approach line to it, from ``distance_m`` back along the
    approach or as far back as the arm reaches (down to ``MIN_PREGRASP_M``); ``auto``: top-down;
    ``oblique``: tilted outwards (it reaches farther; the grasp raised by as much as the tilt
    lowers a finger, ``oblique_grasp``), what the grasp takes where the base cannot bring a
    target into the top-down reach. ``GraspStop`` (``out_of_reach``, with the standoff
    pose where the base should stand for a top-down grasp) if there is none: a standoff for the
    grasp pose, or, where the grasp pose reaches and the line does not, for the shortest line's
    start (higher up, so nearer)."""
    mode: Approach = "top" if approach == "auto" else approach
    plan, why, hardest = _plan_line(ik, oblique_grasp(ik, geometry) if mode == "oblique" else geometry, mode, distance_m, steps, seed)
    if plan is not None:
        return plan
    try:
        stand = ik.standoff(hardest, "top" if mode == "oblique" else mode)
    except IKError:
        stand = None
    raise GraspStop(GraspOutcome.OUT_OF_REACH, why, stand)


def oblique_grasp(ik: ArmIK, geometry: GraspGeometry) -> GraspGeometry:
    """``geometry`` for the ``oblique`` approach: the tilted fingers closing along a direction
    that leans with the tilt put one pad lower by up to half the opening times the tilt's sine;
    the grasp is raised by that, so that the lower finger tip stays where a top-down one would."""
    axis = ik.approach_axis(geometry.grasp_m, "oblique")
    c = np.array([math.cos(geometry.closing_yaw_rad), math.sin(geometry.closing_yaw_rad), 0.0])
    tilted = c - (c @ axis) * axis
    drop = geometry.open_width_m / 2 * abs(tilted[2]) / float(np.linalg.norm(tilted))
    return replace(geometry, grasp_m=geometry.grasp_m + np.array([0.0, 0.0, drop]))


def _plan_line(ik: ArmIK, geometry: GraspGeometry, mode: Approach, distance_m: float, steps: int,
               seed: np.ndarray | None) -> tuple[GraspPlan | None, str, np.ndarray]:
    """One approach mode's plan, or None with why and the point the base must bring into reach
    (the grasp, or the line's start where the grasp reaches and the line does not)."""
    hardest = geometry.grasp_m
    try:
        grasp = ik.solve(geometry.grasp_m, mode, geometry.closing_yaw_rad, seed=seed)
        axis = ik.approach_axis(geometry.grasp_m, grasp.approach)
        hardest = geometry.grasp_m - axis * MIN_PREGRASP_M
        why = ""
        for distance in np.arange(distance_m, MIN_PREGRASP_M - 1e-9, -0.02):
            line: list[np.ndarray] = []
            try:
                for f in np.linspace(0.0, 1.0, steps + 1)[1:]:  # from the grasp back along the approach
                    point = geometry.grasp_m - axis * distance * f
                    line.append(ik.solve(point, mode, geometry.closing_yaw_rad, seed=line[-1] if line else grasp.q,
                                         tolerance_m=WAYPOINT_TOL_M).q)
            except IKError as exc:
                why = f"no {mode} approach line to the grasp: {exc}"
                continue
            line.reverse()
            return GraspPlan(line[0], [*line[1:], grasp.q], axis, float(distance), mode), "", hardest
    except IKError as exc:
        why = str(exc)
    return None, why, hardest


def gaze(q: np.ndarray, point_m, pan: bool = False) -> np.ndarray:
    """``q`` (a look pose) with the wrist pitch (and with ``pan`` the arm's yaw too) that points
    the camera's optical axis nearest at ``point_m`` (the arm's base frame), the pitch within
    ``GAZE_PITCH_RAD``: a target far off sits at the top of a view looking down, and a base
    driving up to it, or round a table to it, would lose it out of the image; the other joints
    stay. Coordinate descent over the two joints, each on a grid of ``GAZE_STEP_RAD``."""
    point = np.asarray(point_m, dtype=float)
    out = np.array(q, dtype=float)
    pitch_joint, yaw_joint = ROBOT.joints[3], ROBOT.joints[0]
    pitches = np.arange(max(GAZE_PITCH_RAD[0], pitch_joint.lower_rad), min(GAZE_PITCH_RAD[1], pitch_joint.upper_rad) + 1e-9, GAZE_STEP_RAD)
    if pan:
        out[0] = float(np.clip(math.atan2(point[1], point[0]), yaw_joint.lower_rad, yaw_joint.upper_rad))
    for _ in range(2 if pan else 1):
        out[3] = min(pitches, key=lambda p: _off_axis(out, 3, float(p), point))
        if pan:
            yaws = np.clip(out[0] + np.arange(-0.2, 0.2 + 1e-9, GAZE_STEP_RAD), yaw_joint.lower_rad, yaw_joint.upper_rad)
            out[0] = min(yaws, key=lambda y: _off_axis(out, 0, float(y), point))
    return out


def _off_axis(q: np.ndarray, joint: int, value: float, point: np.ndarray) -> float:
    """The angle between the camera's optical axis and ``point``, with ``q[joint]`` at ``value``."""
    trial = q.copy()
    trial[joint] = value
    T = fk(trial, "camera")
    to = point - T[:3, 3]
    return math.acos(float(np.clip(T[:3, 2] @ to / max(float(np.linalg.norm(to)), 1e-9), -1.0, 1.0)))
