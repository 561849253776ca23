"""The benchmarks' judgement of which objects count, kept out of the services they score.

``graspable`` asks the motion service's own planner whether it can plan a grasp of an object seen
perfectly (its true centre, top, support and narrow side): a planner-based judge, so an object
the planner cannot handle leaves the benchmark's denominator. It stays here, apart from the twin
(``services/sim/truth.py``, ground truth only) and from the services.

``pickable`` is the independent judge: from the scene's ground truth and the robot description
only (no planner, no IK of ours), it says whether this gripper could pick an object from any
base pose in its room, and if not, why: too wide for the fingers, too flat for them, boxed in by
its neighbours (no closing direction leaves room for both fingers beside it), out of the arm's
reach in height, or no free base pose within the arm's reach (walls, furniture)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.schemas import FrameRef, TrackUpdate
from services.motion.config import MotionSettings
from services.motion.grasp_plan import GraspStop, grasp_geometry, plan_grasp
from services.motion.ik import ArmIK
from services.sim.scene import ObjectSpec, footprint_polygon, separation_m
from services.sim.truth import object_pose_yaw, world_to_arm
from services.sim.twin import Twin


def true_grasp(twin: Twin, obj: ObjectSpec):
    """The grasp the motion service would plan for ``obj`` if vision saw it perfectly (its true
    centre, top, support, height and narrow side, ``base_link`` frame): a ``GraspGeometry``."""
    position, yaw = object_pose_yaw(twin, obj)
    hx, hy, hz = obj.half_size_m
    major = yaw if hx >= hy else yaw + np.pi / 2
    top_arm = world_to_arm(twin, (position[0], position[1], position[2] + hz))
    update = TrackUpdate(stamp_ns=0, track_id="truth", frame_ref=FrameRef(sequence=0, stamp_ns=0), point_base_m=tuple(top_arm.tolist()),
                         extent_m=(2 * max(hx, hy), 2 * min(hx, hy), 0.0), major_axis_base=(float(np.cos(major)), float(np.sin(major)), 0.0),
                         top_z_m=float(top_arm[2]), support_z_m=float(top_arm[2] - 2 * hz), confidence=1.0, age_ms=0.0)
    return grasp_geometry(update, 2 * hz, MotionSettings.model_fields["open_margin_m"].default)


def graspable(twin: Twin, obj: ObjectSpec, ik=None) -> bool:
    """Whether the motion service can plan a grasp of ``obj`` from where the base stands."""
    try:
        plan_grasp(ik or ArmIK(), true_grasp(twin, obj))
        return True
    except GraspStop:
        return False


# ------------------------------------------------------------------------------ the geometric judge
FINGER_CLEARANCE_M = 0.01
"""The fingers must open this much wider than the object's narrow side (both pads clear it)."""
MIN_HEIGHT_M = 0.015
"""An object lower than this leaves the finger tips nothing to close on above the support."""
REACH_MARGIN_M = 0.01
"""The arm is not asked to reach fully stretched: its upper and fore arm reach this much less than
their length (for the base's stopping error)."""
BASE_CLEARANCE_M = 0.03
"""The base's footprint must keep this far from every obstacle of the room."""


GRASP_TILT_RAD = math.radians(30.0)
"""The grasps the judge allows: top-down, or tilted up to this much outwards (the motion
service's ``oblique`` approach tilts as much)."""


def grasp_reach_m(top_z_m: float, tilt_rad: float = GRASP_TILT_RAD) -> float | None:
    """How far from the arm's axis (horizontally, world or base frame alike) the tool reaches an
    object's top at ``top_z_m`` (the base on the floor), pointing down or tilted outwards by up
    to ``tilt_rad``, from the description's DH model: the wrist pitch joint stands the wrist
    link and the tool back along the tool's axis from the top, and the upper and fore arm
    (shoulder pitch to wrist pitch) must span the rest, less ``REACH_MARGIN_M``. None where the
    height is out of their reach."""
    from common.robot.description import ROBOT

    j = ROBOT.joints
    shoulder_z = ROBOT.base.arm_mount_xyz_m[2] + j[0].d_m
    wrist = ROBOT.gripper.tcp_from_flange_m + j[4].d_m  # tool point to wrist pitch joint
    span = j[1].a_m + j[2].a_m - REACH_MARGIN_M
    best = None
    for tilt in np.linspace(0.0, tilt_rad, 7):
        dz = top_z_m + wrist * math.cos(tilt) - shoulder_z
        if abs(dz) < span:
            reach = math.sqrt(span * span - dz * dz) + wrist * math.sin(tilt) + j[0].a_m
            best = reach if best is None else max(best, reach)
    return best


@dataclass(frozen=True)
class Verdict:
    pickable: bool
    reason: str
    base_pose: tuple[float, float, float] | None = None
    """A base pose (x, y, yaw; world) it could be picked from."""


def closing_directions(obj: ObjectSpec, neighbours: tuple[ObjectSpec, ...] = ()) -> list[float]:
    """The world yaws along which this gripper's fingers, opened ``FINGER_CLEARANCE_M`` wider
    than the object across that direction, fit beside ``obj`` without touching a neighbour (true
    outlines; the fingers reach down beside the object, so every neighbour counts): a box's two
    face normals where its side fits the opening, a round object's every 15 degrees."""
    from common.robot.description import ROBOT

    g = ROBOT.gripper
    hx, hy, _ = obj.half_size_m
    xy = obj.position_m[:2]
    if obj.shape == "box":
        candidates = [(obj.yaw_rad, 2 * hx), (obj.yaw_rad + math.pi / 2, 2 * hy)]
    else:  # an ellipse's width across direction a (in its own frame)
        candidates = [(obj.yaw_rad + a, 2 * math.hypot(hx * math.cos(a), hy * math.sin(a))) for a in np.radians(np.arange(0.0, 180.0, 15.0))]
    outlines = [footprint_polygon(n.shape, n.half_size_m, n.position_m[:2], n.yaw_rad) for n in neighbours]
    free = []
    for yaw, across in candidates:
        if across > g.max_width_m - FINGER_CLEARANCE_M:
            continue
        u = np.array([math.cos(yaw), math.sin(yaw)])
        offset = across / 2 + FINGER_CLEARANCE_M / 2 + g.finger_thickness_m / 2
        fingers = [footprint_polygon("box", (g.finger_thickness_m / 2, g.finger_depth_m / 2, 0.0), tuple(np.asarray(xy) + side * offset * u), yaw)
                   for side in (1, -1)]
        if all(separation_m(f, o) > 0.0 for f in fingers for o in outlines):
            free.append(float(yaw))
    return free


def pickable(seed: int, obj: ObjectSpec, room=None, angle_step_deg: float = 10.0, radius_step_m: float = 0.02,
             neighbours: tuple[ObjectSpec, ...] = ()) -> Verdict:
    """Whether this gripper could pick ``obj`` (top-down or tilted) from some base pose in the room of
    ``seed``: its narrow side fits the open fingers, it is tall enough for them, some closing
    direction leaves room for both fingers between it and its ``neighbours`` (the other objects
    on the table), the arm reaches its top, and a base pose facing it with the object within the
    arm's reach leaves the base's footprint free of the room's obstacles
    (``tests.support.rooms.room_obstacles``: walls, furniture, table tops). Ground truth and the
    robot description only."""
    from common.robot.description import ROBOT
    from tests.support.rooms import room_obstacles

    hx, hy, hz = obj.half_size_m
    narrow = 2 * min(hx, hy)
    opening = ROBOT.gripper.max_width_m
    if narrow > opening - FINGER_CLEARANCE_M:
        return Verdict(False, f"too wide: its narrow side is {narrow * 1000:.0f} mm, the fingers open {opening * 1000:.0f} mm")
    if 2 * hz < MIN_HEIGHT_M:
        return Verdict(False, f"too flat: {2 * hz * 1000:.0f} mm tall")
    if neighbours and not closing_directions(obj, neighbours):
        return Verdict(False, "boxed in: no closing direction leaves room for both fingers between it and its neighbours")
    base = ROBOT.base
    top_z = obj.position_m[2] + hz
    far = grasp_reach_m(top_z)
    if far is None:
        return Verdict(False, f"out of the arm's reach in height: its top at {top_z:.2f} m")
    near = base.length_m / 2 - base.arm_mount_xyz_m[0] + max(hx, hy)  # the object in front of the base, not under it
    if far <= near:
        return Verdict(False, f"out of the arm's reach: its top at {top_z:.2f} m leaves no reach beyond the base's front")
    g, occupied = room if room is not None else room_obstacles(seed)
    for r in np.arange(near, far, radius_step_m):
        for a in np.radians(np.arange(0.0, 360.0, angle_step_deg)):
            arm_x = obj.position_m[0] - r * math.cos(a)
            arm_y = obj.position_m[1] - r * math.sin(a)
            x = arm_x - base.arm_mount_xyz_m[0] * math.cos(a)
            y = arm_y - base.arm_mount_xyz_m[0] * math.sin(a)
            if _footprint_free(g, occupied, x, y, a, base.length_m / 2 + BASE_CLEARANCE_M, base.width_m / 2 + BASE_CLEARANCE_M):
                return Verdict(True, "pickable", (float(x), float(y), float(a)))
    return Verdict(False, "no free base pose within the arm's reach (walls, furniture)")


FAR_DISTANCE_M = (0.8, 1.5)
"""``far_start``: the base's centre this far from the object (horizontally), m."""
FAR_TURN_RAD = math.pi / 2
"""``far_start``: the base turned up to this much away from facing the object, either way."""


def far_start(seed: int, obj: ObjectSpec, rng: np.random.Generator, room=None, tries: int = 400) -> tuple[float, float, float] | None:
    """A start pose (x, y, yaw; world) for a far pick of ``obj`` drawn with ``rng``: the base's
    centre ``FAR_DISTANCE_M`` from it, on a bearing where the base can stand and turn in place
    (its footprint's circle, ``BASE_CLEARANCE_M`` spare, free of the room's obstacles and tables:
    ``room_obstacles``), turned up to ``FAR_TURN_RAD`` from facing it. Ground truth and the robot
    description only; None if no draw of ``tries`` finds a free place."""
    from common.robot.description import ROBOT
    from tests.support.rooms import room_obstacles

    g, occupied = room if room is not None else room_obstacles(seed)
    radius = math.hypot(ROBOT.base.length_m, ROBOT.base.width_m) / 2 + BASE_CLEARANCE_M
    ox, oy = obj.position_m[:2]
    for _ in range(tries):
        distance, bearing = rng.uniform(*FAR_DISTANCE_M), rng.uniform(-math.pi, math.pi)
        x, y = ox + distance * math.cos(bearing), oy + distance * math.sin(bearing)
        if _disc_free(g, occupied, x, y, radius):
            facing = math.atan2(oy - y, ox - x)
            yaw = facing + rng.uniform(-FAR_TURN_RAD, FAR_TURN_RAD)
            return float(x), float(y), float(math.atan2(math.sin(yaw), math.cos(yaw)))
    return None


def _disc_free(g, occupied, x: float, y: float, radius: float) -> bool:
    """No occupied cell within ``radius`` of (x, y), and all of it on the room's grid."""
    span = int(math.ceil(radius / g.resolution_m)) + 1
    r0, c0 = g.world_to_cell(x, y)
    rows, cols = np.mgrid[int(r0) - span:int(r0) + span + 1, int(c0) - span:int(c0) + span + 1]
    cx, cy = g.cell_to_world(rows, cols)
    near = np.hypot(cx - x, cy - y) <= radius + g.resolution_m / 2
    if not g.contains(rows[near], cols[near]).all():
        return False
    return not occupied[rows[near], cols[near]].any()


def _footprint_free(g, occupied, x: float, y: float, yaw: float, half_length: float, half_width: float) -> bool:
    step = g.resolution_m / 2
    c, s = math.cos(yaw), math.sin(yaw)
    u = np.arange(-half_length, half_length + 1e-9, step)
    v = np.arange(-half_width, half_width + 1e-9, step)
    uu, vv = np.meshgrid(u, v)
    wx, wy = x + c * uu - s * vv, y + s * uu + c * vv
    r, col = g.fractional(wx.ravel(), wy.ravel())
    r, col = np.floor(r).astype(int), np.floor(col).astype(int)
    inside = (r >= 0) & (r < occupied.shape[0]) & (col >= 0) & (col < occupied.shape[1])
    if not inside.all():
        return False  # off the room's grid: outside
    return not occupied[r, col].any()
