"""The benchmarks' judgement of which objects count, kept out of the services they score.

``graspable`` asks the motion service's own planner whether it can plan a grasp of an object seen
perfectly (its true centre, top, support and narrow side): a planner-based judge, so an object
the planner cannot handle leaves the benchmark's denominator. It stays here, apart from the twin
(``services/sim/truth.py``, ground truth only) and from the services, until an independent
geometric judge replaces it."""

from __future__ import annotations

import numpy as np

from common.schemas import FrameRef, TrackUpdate
from services.motion.config import MotionSettings
from services.motion.grasp_plan import GraspStop, grasp_geometry, plan_grasp
from services.motion.ik import ArmIK
from services.sim.scene import ObjectSpec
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
