"""Where and how to grasp, as pure functions of what the track says: the grasp pose from a track
update (``grasp_geometry``) and a straight approach line to it solved with the arm's IK
(``plan_grasp``). No bus, no clock, no arm: the phase runner (``grasp.py``) calls these, and the
tests and the benchmarks' judge (``bench/judge.py``) call them on synthetic or true tracks."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np

from common.errors import MobigraspError
from common.robot import ROBOT
from common.robot.kinematics import T_base_arm, fk
from common.schemas import GraspOutcome, HeightMap, TrackUpdate
from services.motion.check import Box
from services.motion.ik import OBLIQUE_TILT_RAD, OBLIQUE_TILTS_RAD, Approach, ArmIK, IKError, Standoff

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
MIN_GRIP_DEPTH_M = 0.018  # a grasp made shallower to keep the palm clear still closes this far below the object's top
SHALLOW_GRIP_SHARE = 0.4  # and over at least this share of its height
SWEEP_STEP_M = 0.005  # the approach line's samples for ``approach_sweep``, and the fingers' and palm's points
SWEEP_TOL_M = 0.002  # a point this little below the height seen over its cell is not taken for a hit (the depth's noise)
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
    around: HeightMap | None = None
    """What stands beside the object (the track's ``surroundings``, the arm base frame), for
    ``approach_sweep``."""
    outline: tuple[float, float, float] | None = None
    """The object's footprint as a box: its major axis's yaw and its major and minor size (rad, m)."""
    others: tuple[GraspGeometry, ...] = ()
    """The grasps closing the other ways ``fit_fingers`` would take next, in its order: where a
    tilted approach's fingers would sweep through something, ``plan_grasp`` takes the first clear."""
    palm_meets_m: float = 0.0
    """How far before the grasp pose the palm may meet what stands beside the object (a grasp
    that goes as deep all the same, ``palm_depth``), m; 0: nothing seen in its way."""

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
    stands beside the object before the grasp pose (``palm_depth``), the fingers close the first
    other way (of ``fit_fingers``'s) whose palm clears it there; where none does, the grasp is
    made shallower to keep the palm clear, if the fingers still close ``MIN_GRIP_DEPTH_M`` and
    ``SHALLOW_GRIP_SHARE`` of its height below its top (an object against a taller one); else as
    deep all the same, the plan's text saying the palm may meet it (contact sensing stops it).
    The other ways go into ``others``, for a tilted approach's sweep (``plan_grasp``)."""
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
    outline = (major_yaw, float(update.extent_m[0]), float(minor))
    ways: list[tuple[float, float, str]] = []  # fit_fingers' choices in its order: (closing, opening, why)
    while len(ways) < 4:
        way = fit_fingers(major_yaw, update.extent_m[0], minor, update.clear_m, open_margin_m, (*avoid, *(w[0] for w in ways)))
        if ways and _avoided(way[0], tuple(w[0] for w in ways)):
            break  # no other way left
        ways.append(way)
        if update.surroundings is None:
            break  # one way: the others are for the palm and a tilted approach's sweep, which need the surroundings

    def grasp(way: tuple[float, float, str], tips_depth: float, how: str = "") -> GraspGeometry:
        tcp = np.array([p[0], p[1], top - tips_depth + g.finger_length_m / 2])
        return GraspGeometry(tcp, way[0], way[1], top, top - height, way[2] + how, update.surroundings, outline)

    if update.surroundings is None:
        return grasp(ways[0], depth)
    # the palm over what stands beside the object: the first way whose palm clears it, else
    # shallower where enough of the object stays between the fingers, else as deep all the same
    palms = [palm_depth(update.surroundings, T, p[:2], way[0], top, depth) for way in ways]
    clear = [i for i, palm in enumerate(palms) if palm >= depth - 0.001]
    if clear:
        order = clear + [i for i in range(len(ways)) if i not in clear]
        first = grasp(ways[order[0]], depth, ", turned: the palm clears what stands beside it that way" if order[0] else "")
    else:
        order = sorted(range(len(ways)), key=lambda i: -palms[i])
        best = order[0]
        if palms[best] >= max(MIN_GRIP_DEPTH_M, SHALLOW_GRIP_SHARE * height):
            first = grasp(ways[best], palms[best], f", {(depth - palms[best]) * 1000:.0f} mm less deep: the palm clears what stands beside it so")
        else:  # as deep: too little would stay between the fingers, and contact sensing stops a palm that lands
            first = replace(grasp(ways[0], depth, f", the palm may meet something beside it {(depth - palms[0]) * 1000:.0f} mm before the grasp pose"),
                            palm_meets_m=depth - palms[0])
            order = list(range(len(ways)))
    others = tuple(grasp(ways[i], depth) for i in order[1:])
    return replace(first, others=others)


class SweepHit(NamedTuple):
    """What ``approach_sweep`` found in the way: which part meets what, how deep (``what``), and
    how far up the approach line from the grasp pose (``up_m``)."""

    what: str
    up_m: float


def approach_sweep(geometry: GraspGeometry, tcp_rotation: np.ndarray, axis: np.ndarray, distance_m: float,
                   T_base_arm: np.ndarray) -> SweepHit | None:
    """Where the open fingers or the palm, coming down the approach line (``distance_m`` along
    ``axis`` to ``geometry.grasp_m``, the hand turned as ``tcp_rotation``, all ``base_link``), pass
    through something: what ``geometry.around`` shows standing beside the object, or the object's
    own footprint box (``outline``) below its top (a finger landing on it). None where nothing is met (or nothing is known
    of the surroundings). A tilted line shifts the fingers sideways as they come down, so that a
    finger clear of everything at the grasp pose may land on a taller neighbour or on the object's
    top on the way; the points within one cell sideways of where they end are the room's
    (``fit_fingers``, from the depth at full resolution, not this map's cells), and are left
    out, as are the points within half a cell of a finger's or the palm's side (the map's
    cells hold the highest point anywhere over them). The hit (``SweepHit``) says which part, how
    deep, and how far up the line."""
    around = geometry.around
    if around is None:
        return None
    g = ROBOT.gripper
    inset = around.cell_m / 2
    axis = np.asarray(axis, dtype=float) / max(float(np.linalg.norm(axis)), 1e-9)
    horizontal = math.hypot(axis[0], axis[1])
    if horizontal * distance_m < around.cell_m:
        return None  # a straight-down line: the room beside the object says all (``fit_fingers``, ``palm_depth``)

    def box(x0: float, x1: float, y: float, z0: float, z1: float) -> np.ndarray:
        xs = np.linspace(x0 + inset, x1 - inset, max(2, int(math.ceil((x1 - x0 - 2 * inset) / SWEEP_STEP_M)) + 1))
        ys = np.linspace(-y + inset, y - inset, max(2, int(math.ceil((2 * y - 2 * inset) / SWEEP_STEP_M)) + 1))
        zs = np.linspace(z0, z1, max(2, int(math.ceil((z1 - z0) / SWEEP_STEP_M)) + 1))
        return np.stack(np.meshgrid(xs, ys, zs), axis=-1).reshape(-1, 3)

    half_open, half_l = geometry.open_width_m / 2, g.finger_length_m / 2
    parts = {  # in the TCP frame: x the closing direction, z along the fingers to their tips
        "a finger": np.concatenate([box(half_open, half_open + g.finger_thickness_m, g.finger_depth_m / 2, -half_l, half_l),
                                    box(-half_open - g.finger_thickness_m, -half_open, g.finger_depth_m / 2, -half_l, half_l)]),
        "the palm": box(-g.palm_width_m / 2, g.palm_width_m / 2, g.palm_depth_m / 2, -half_l - g.palm_length_m, -half_l),
    }
    back = np.arange(distance_m, -1e-9, -SWEEP_STEP_M)  # how far back along the line each sample is
    back = back[back * horizontal >= around.cell_m]
    if not len(back):
        return None
    to_arm = np.linalg.inv(T_base_arm)
    yaw, major, minor = geometry.outline if geometry.outline is not None else (0.0, 0.0, 0.0)
    u = np.array([math.cos(yaw), math.sin(yaw)])
    for name, local in parts.items():
        rotated = local @ np.asarray(tcp_rotation, dtype=float).T
        pts = (geometry.grasp_m[None, None, :] - back[:, None, None] * axis[None, None, :] + rotated[None, :, :]).reshape(-1, 3)
        arm = np.column_stack([pts, np.ones(len(pts))]) @ to_arm.T
        seen = around.highest_m(arm[:, 0], arm[:, 1])
        # the map's heights are in the arm frame; so are the points' (z up in both)
        depth_in = np.where(np.isfinite(seen), seen - arm[:, 2], -np.inf)
        rel = pts[:, :2] - geometry.grasp_m[:2]
        inside = (np.abs(rel @ u) < major / 2) & (np.abs(rel @ np.array([-u[1], u[0]])) < minor / 2) & (pts[:, 2] < geometry.top_z_m)
        own = np.where(inside, geometry.top_z_m - pts[:, 2], -np.inf)
        for what, into in (("something beside it", depth_in), ("the object itself", own)):
            if float(into.max()) > SWEEP_TOL_M:
                k = int(np.argmax(into))
                up = float(back[k // len(local)])
                return SweepHit(f"{name} would pass {into[k] * 1000:.0f} mm into {what} {up * 1000:.0f} mm up the approach line", up)
    return None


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
    geometry: GraspGeometry | None = None  # the grasp it is planned for (of the candidates, raised for ``oblique``)
    swept: tuple[float, ...] = ()  # closing directions passed over: their tilted fingers would sweep through something
    sweep: str = ""  # what the planned approach's fingers may meet on the way (``approach_sweep``), where no way clears
    sweep_up_m: float = 0.0  # ... and how far up the line from the grasp pose
    tilt_rad: float = 0.0  # an ``oblique`` approach's tilt (``ik.OBLIQUE_TILTS_RAD``)


def plan_grasp(ik: ArmIK, geometry: GraspGeometry, approach: Approach = "auto", distance_m: float = 0.12, steps: int = 4,
               seed: np.ndarray | None = None, tilt_rad: float | None = None) -> GraspPlan:
    """The grasp pose and a straight approach line to it, from ``distance_m`` back along the
    approach or as far back as the arm reaches (down to ``MIN_PREGRASP_M``); ``auto``: top-down;
    ``oblique``: tilted outwards (it reaches farther; the grasp raised by as much as the tilt
    lowers a finger, ``oblique_grasp``), what the grasp takes where the base cannot bring a
    target into the top-down reach: the least of ``OBLIQUE_TILTS_RAD`` (or ``tilt_rad``) that
    reaches and whose fingers sweep clear of what stands beside the object (``_clear_sweep``),
    else the least that reaches. A tilted approach's closing is the first of the geometry's
    (``others``) whose fingers sweep clear. ``GraspStop`` (``out_of_reach``, with the standoff
    pose where the base should stand for a top-down grasp) if there is none: a standoff for the
    grasp pose, or, where the grasp pose reaches and the line does not, for the shortest line's
    start (higher up, so nearer)."""
    mode: Approach = "top" if approach == "auto" else approach
    tilts = (OBLIQUE_TILTS_RAD if tilt_rad is None else (tilt_rad,)) if mode == "oblique" else (0.0,)
    first: GraspPlan | None = None
    why, hardest = "", geometry.grasp_m
    for tilt in tilts:  # the least tilt that reaches and sweeps clear
        aimed = oblique_grasp(ik, geometry, tilt) if mode == "oblique" else geometry
        plan, why, hardest = _plan_line(ik, aimed, mode, distance_m, steps, seed, tilt)
        if plan is None:
            continue
        if mode != "oblique":  # top-down or front: the sweep is a tilted line's (its fingers shift as they come down)
            return replace(plan, geometry=aimed)
        plan = _clear_sweep(ik, plan, aimed, geometry, steps, seed)
        if not plan.sweep:
            return plan
        first = first or plan
    if first is not None:  # none sweeps clear: the least tilt that reaches
        return first
    try:
        stand = ik.standoff(hardest, "top" if mode == "oblique" else mode)
    except IKError:
        stand = None
    raise GraspStop(GraspOutcome.OUT_OF_REACH, why, stand)


def _clear_sweep(ik: ArmIK, plan: GraspPlan, aimed: GraspGeometry, geometry: GraspGeometry, steps: int,
                 seed: np.ndarray | None) -> GraspPlan:
    """An ``oblique`` ``plan`` whose fingers would sweep through something on the way down
    (``approach_sweep``) is planned again for the next of ``geometry.others`` (closing another
    way), until one is clear; where none is, the first, its ``sweep`` saying what it may meet
    (contact sensing stops the arm there)."""
    swept: list[float] = []
    first: GraspPlan | None = None
    for candidate in (geometry, *geometry.others):
        if candidate is not geometry:
            aimed = oblique_grasp(ik, candidate, plan.tilt_rad)
            found, _, _ = _plan_line(ik, aimed, plan.mode, plan.distance_m, steps, seed, plan.tilt_rad)
            if found is None:
                continue
        else:
            found = plan
        hit = approach_sweep(aimed, (T_base_arm() @ fk(found.line[-1], "tcp"))[:3, :3], found.axis, found.distance_m, T_base_arm())
        if hit is None:
            return replace(found, geometry=aimed, swept=tuple(swept))
        if first is None:
            first = replace(found, geometry=aimed, sweep=hit.what, sweep_up_m=hit.up_m)
        swept.append(candidate.closing_yaw_rad)
    assert first is not None  # the first candidate is the plan given
    return first


def oblique_grasp(ik: ArmIK, geometry: GraspGeometry, tilt_rad: float = OBLIQUE_TILT_RAD) -> GraspGeometry:
    """``geometry`` for the ``oblique`` approach tilted ``tilt_rad``: the tilted fingers closing
    along a direction that leans with the tilt put one pad lower by up to half the opening times
    the tilt's sine; the grasp is raised by that, so that the lower finger tip stays where a
    top-down one would."""
    axis = ik.approach_axis(geometry.grasp_m, "oblique", tilt_rad)
    c = np.array([math.cos(geometry.closing_yaw_rad), math.sin(geometry.closing_yaw_rad), 0.0])
    tilted = c - (c @ axis) * axis
    drop = geometry.open_width_m / 2 * abs(tilted[2]) / float(np.linalg.norm(tilted))
    return replace(geometry, grasp_m=geometry.grasp_m + np.array([0.0, 0.0, drop]))


def _plan_line(ik: ArmIK, geometry: GraspGeometry, mode: Approach, distance_m: float, steps: int,
               seed: np.ndarray | None, tilt_rad: float = 0.0) -> tuple[GraspPlan | None, str, np.ndarray]:
    """One approach mode's plan (``oblique``: tilted ``tilt_rad``), or None with why and the point
    the base must bring into reach (the grasp, or the line's start where the grasp reaches and
    the line does not)."""
    hardest = geometry.grasp_m
    try:
        grasp = ik.solve(geometry.grasp_m, mode, geometry.closing_yaw_rad, seed=seed, tilt_rad=tilt_rad)
        axis = ik.approach_axis(geometry.grasp_m, grasp.approach, tilt_rad)
        hardest = geometry.grasp_m - axis * MIN_PREGRASP_M
        why = ""
        for distance in np.arange(distance_m, MIN_PREGRASP_M - 1e-9, -0.02):
            line: list[np.ndarray] = []
            try:
                for f in np.linspace(0.0, 1.0, steps + 1)[1:]:  # from the grasp back along the approach
                    point = geometry.grasp_m - axis * distance * f
                    line.append(ik.solve(point, mode, geometry.closing_yaw_rad, seed=line[-1] if line else grasp.q,
                                         tolerance_m=WAYPOINT_TOL_M, tilt_rad=tilt_rad).q)
            except IKError as exc:
                why = f"no {mode} approach line to the grasp: {exc}"
                continue
            line.reverse()
            return GraspPlan(line[0], [*line[1:], grasp.q], axis, float(distance), mode, tilt_rad=tilt_rad if mode == "oblique" else 0.0), "", hardest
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
