"""placo IK on the generated URDF and ruckig streaming: random reachable targets solved within
1 mm (checked with our own DH FK, an independent model), the approach and the closing axis as
asked, unreachable targets refused with a standoff that makes them reachable; trajectories within
every limit, a target moved mid-motion followed without a stop, a halt that stops."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from common.robot import ROBOT
from common.robot.kinematics import T_base_arm, fk
from services.motion.ik import ArmIK, IKError
from services.motion.service import frozen
from services.motion.trajectory import JointStreamer, TrajectoryError
from services.sim.truth import reachable_grasp_targets


@pytest.fixture(scope="module")
def ik() -> ArmIK:
    return ArmIK()


def test_random_reachable_targets_are_solved_within_a_millimetre(ik):
    for target in reachable_grasp_targets(12):
        result = ik.solve(target, "top", closing_yaw_rad=0.4)
        assert result.ok and result.approach == "top"
        tcp = T_base_arm() @ fk(result.q, "tcp")  # our DH model, not the URDF placo read
        assert np.linalg.norm(tcp[:3, 3] - target) < 0.001
        assert math.degrees(math.acos(np.clip(-tcp[2, 2], -1, 1))) < 5.0  # pointing down
        assert result.closing_error_rad is not None and result.closing_error_rad < math.radians(3)
        lower = np.array([j.lower_rad for j in ROBOT.joints])
        upper = np.array([j.upper_rad for j in ROBOT.joints])
        assert np.all(result.q >= lower - 1e-6) and np.all(result.q <= upper + 1e-6)


def test_front_approach_when_top_down_cannot(ik):
    target = np.array([0.62, 0.0, 0.55])  # high and far: the tool cannot point down there
    with pytest.raises(IKError, match="top approach"):
        ik.solve(target, "top")
    result = ik.solve(target, "auto")
    assert result.approach == "front" and result.position_error_m < 0.001


def test_unreachable_targets_get_a_standoff_that_reaches_them(ik):
    target = np.array([1.4, 0.5, 0.35])
    with pytest.raises(IKError, match="not reachable"):
        ik.solve(target, "auto")
    stand = ik.standoff(target, "top")
    c, s = math.cos(stand.yaw_rad), math.sin(stand.yaw_rad)
    T_now_then = np.array([[c, -s, 0, stand.x_m], [s, c, 0, stand.y_m], [0, 0, 1, 0], [0, 0, 0, 1]])
    seen_from_there = (np.linalg.inv(T_now_then) @ np.append(target, 1.0))[:3]
    assert abs(seen_from_there[1]) < 1e-9  # the base faces it
    assert ik.solve(seen_from_there, "top").ok
    assert stand.distance_m == pytest.approx(math.hypot(stand.x_m, stand.y_m))


@pytest.mark.parametrize("bad", [[0.4, math.nan, 0.3], [0.4, 0.3], [[0.4, 0.0, 0.3]]])
def test_bad_targets_are_refused(ik, bad):
    with pytest.raises(IKError, match="three finite"):
        ik.solve(bad)


def _run(streamer: JointStreamer, change=None, steps: int = 2000) -> np.ndarray:
    rows = []
    for i in range(steps):
        if change is not None and i == change[0]:
            streamer.set_target(change[1])
        sp = streamer.step()
        rows.append(np.concatenate([sp.position, sp.velocity, sp.acceleration]))
        if sp.finished:
            break
    return np.array(rows)


def test_trajectories_stay_within_every_limit():
    rng = np.random.default_rng(1)
    lower = np.array([j.lower_rad for j in ROBOT.joints])
    upper = np.array([j.upper_rad for j in ROBOT.joints])
    vmax = np.array([j.velocity_rad_s for j in ROBOT.joints])
    amax = np.array([j.acceleration_rad_s2 for j in ROBOT.joints])
    jmax = np.array([j.jerk_rad_s3 for j in ROBOT.joints])
    for _ in range(10):
        s = JointStreamer(0.01)
        s.reset(rng.uniform(lower, upper))
        s.set_target(rng.uniform(lower, upper))
        rows = _run(s, change=(30, rng.uniform(lower, upper)))
        p, v, a = rows[:, :5], rows[:, 5:10], rows[:, 10:]
        assert np.all(p >= lower - 1e-9) and np.all(p <= upper + 1e-9)
        assert np.all(np.abs(v) <= vmax + 1e-6) and np.all(np.abs(a) <= amax + 1e-6)
        assert np.all(np.abs(np.diff(a, axis=0)) / 0.01 <= jmax + 1e-3)
        assert np.allclose(np.diff(p, axis=0), (v[1:] + v[:-1]) / 2 * 0.01, atol=1e-3)  # consistent, no jumps


def test_a_target_moved_mid_motion_is_followed_without_stopping():
    s = JointStreamer(0.01)
    s.reset([0.0, 0.3, 0.8, 1.2, 0.0])
    s.set_target([0.8, 0.6, 0.6, 1.4, 0.5])
    moved = np.array([0.9, 0.7, 0.5, 1.5, 0.6])  # a tracking update: the object is 5 cm further
    rows = _run(s, change=(40, moved))
    speed = np.abs(rows[:, 5:10]).max(axis=1)
    assert np.allclose(rows[-1, :5], moved, atol=1e-6)
    assert speed[5:-5].min() > 0.05  # it never came to rest between start and arrival


def test_a_step_ruckig_finds_no_trajectory_for_brakes_once_and_goes_on_to_the_target():
    """ruckig once threw on its first step in a far pick (the arm gazing at the target while the
    base drove: "error in step 1, dof: 3"), and the exception crashed the motion service. That
    step brakes on the velocity interface within the limits instead, and the next goes on to the
    target; ruckig failing on the brake too is a ``TrajectoryError`` (the service's controlled stop)."""
    import ruckig

    jmax = np.array([j.jerk_rad_s3 for j in ROBOT.joints])
    target = np.array([0.8, 0.6, 0.6, 1.4, 0.5])

    class Flaky:  # the streamer's ruckig, throwing ``fails`` times (on the position interface only, unless ``always``)
        def __init__(self, real, fails: int, always: bool = False) -> None:
            self.real, self.fails, self.always = real, fails, always

        def update(self, inp, out):
            if self.fails and (self.always or inp.control_interface == ruckig.ControlInterface.Position):
                self.fails -= 1
                raise ruckig.RuckigError("\n[ruckig] error in step 1, dof: 3 input: ...")
            return self.real.update(inp, out)

    s = JointStreamer(0.01)
    s.reset([0.0, 0.3, 0.8, 1.2, 0.0])
    s.set_target(target)
    head = _run(s, steps=20)
    s.otg = Flaky(s.otg, 1)
    rows = np.vstack([head, _run(s)])
    assert np.allclose(rows[-1, :5], target, atol=1e-6)  # there in the end
    assert np.all(np.abs(np.diff(rows[:, 10:], axis=0)) / 0.01 <= jmax + 1e-3)  # the brake within the jerk limits too
    s.set_target([0.0, 0.3, 0.8, 1.2, 0.0])
    _run(s, steps=20)
    s.otg = Flaky(s.otg, 2, always=True)
    with pytest.raises(TrajectoryError, match="nor one braking: \\[ruckig\\] error in step 1"):
        s.step()


def test_a_motion_ruckig_finds_no_trajectory_for_is_a_rejected_plan(monkeypatch):
    """The pre-execution check (``plan_motion``) of a motion ruckig cannot stream rejects it, as
    its callers expect of any motion it cannot pass (a retarget is refused, the arm keeps its
    target): a TrajectoryError out of a gaze's retarget in the base's drive aborted a far pick."""
    import services.motion.check as check

    class Failing(JointStreamer):
        def step(self):
            raise TrajectoryError("ruckig found no trajectory: [ruckig] error in step 1, dof: 3 input:")

    monkeypatch.setattr(check, "JointStreamer", Failing)
    with pytest.raises(check.PlanRejected, match="no trajectory to the target: ruckig found no trajectory"):
        check.check_motion([0.0, 0.3, 0.8, 1.2, 0.0], [0.3, 0.3, 0.8, 1.4, 0.0])


def test_halt_decelerates_to_rest_within_limits():
    s = JointStreamer(0.01)
    s.reset([0.0, 0.0, 0.0, 0.0, 0.0])
    s.set_target([1.5, 1.0, 1.0, 1.0, 1.0])
    for _ in range(60):
        s.step()
    s.halt()
    rows = _run(s, steps=300)
    assert np.abs(rows[-1, 5:10]).max() < 1e-6 and len(rows) < 150  # at rest, in at most 1.5 s
    assert np.all(np.abs(rows[:, 10:]) <= np.array([j.acceleration_rad_s2 for j in ROBOT.joints]) + 1e-6)
    with pytest.raises(TrajectoryError, match="finite"):
        s.set_target([0.0, math.inf, 0.0, 0.0, 0.0])
    with pytest.raises(TrajectoryError, match="speed_scale"):
        JointStreamer(0.01, speed_scale=1.5)


def test_pre_execution_check_accepts_a_clear_motion_and_says_why_it_rejects():
    from services.motion.check import Box, PlanRejected, _segment_distance, check_motion, check_pose
    from services.sim.config import LOOK_POSE_RAD

    ik = ArmIK()
    above = ik.solve([0.45, 0.05, 0.42], "top").q
    assert 0.3 < check_motion(LOOK_POSE_RAD, above) < 10.0
    with pytest.raises(PlanRejected, match="link2 comes within .* of the base"):
        check_pose([0.0, -1.6, -2.3, 0.0, 0.0])  # folded back into the chassis
    table = Box("table", (0.4, -0.4, 0.0), (0.9, 0.4, 0.35))
    into = ik.solve([0.45, 0.05, 0.30], "top").q  # the fingers would end in the table top
    with pytest.raises(PlanRejected, match=r"at t=\d+\.\d\d s fingers comes within .* of the table"):
        check_motion(LOOK_POSE_RAD, into, (table,))
    with pytest.raises(PlanRejected, match="joint1=.* leaves its range"):
        check_pose([0.0, 2.0, 0.0, 0.0, 0.0])
    rng = np.random.default_rng(0)  # the capsule distance against brute force
    for _ in range(50):
        p0, p1, q0, q1 = rng.normal(size=(4, 3))
        s = np.linspace(0, 1, 201)
        brute = np.min(np.linalg.norm((p0 + s[:, None] * (p1 - p0))[:, None] - (q0 + s[:, None] * (q1 - q0))[None], axis=2))
        assert _segment_distance(p0, p1, q0, q1) == pytest.approx(brute, abs=2e-3)


def _update(point_arm, extent, major=(1.0, 0.0, 0.0)):
    from common.schemas import FrameRef, TrackUpdate

    return TrackUpdate(stamp_ns=1, track_id="t", frame_ref=FrameRef(sequence=1, stamp_ns=1), point_base_m=tuple(point_arm),
                       extent_m=extent, major_axis_base=major, confidence=1.0, age_ms=0.0)


def test_the_grasp_comes_from_what_the_track_says():
    """Top from the visible points, the finger tips 8 mm above the bottom of an object as tall
    as its views showed (or as deep as the fingers go), the fingers across the narrow side, the
    gripper opened to the width plus the margin (within its range)."""
    from services.motion.grasp_plan import GraspStop, grasp_geometry

    g = ROBOT.gripper
    arm_point = np.array([0.45, 0.05, 0.10])
    base_point = (T_base_arm() @ np.append(arm_point, 1.0))[:3]
    short = grasp_geometry(_update(arm_point, (0.06, 0.04, 0.01), (math.cos(0.3), math.sin(0.3), 0.0)), 0.03, 0.03)
    top = base_point[2] + 0.005
    assert short.top_z_m == pytest.approx(top) and short.bottom_z_m == pytest.approx(top - 0.03)
    tips = short.grasp_m[2] - g.finger_length_m / 2
    assert tips == pytest.approx(short.bottom_z_m + 0.008)
    assert short.closing_yaw_rad == pytest.approx(0.3 + math.pi / 2)  # across the 4 cm side
    assert short.open_width_m == pytest.approx(0.07) and np.allclose(short.grasp_m[:2], base_point[:2])
    tall = grasp_geometry(_update(arm_point, (0.2, 0.09, 0.2)), 0.2, 0.03)
    assert tall.grasp_m[2] - g.finger_length_m / 2 == pytest.approx(tall.top_z_m - (g.finger_length_m - 0.005))  # fingers' depth
    assert tall.open_width_m == g.max_width_m  # wider than the gripper opens: fully open
    assert tall.support.hi[2] < tall.bottom_z_m  # the support surface box lies under the object
    # with the track's own top and support heights (arm frame): those, not the centroid's guess
    seen = _update(arm_point, (0.06, 0.04, 0.01)).model_copy(update={"top_z_m": 0.12, "support_z_m": 0.02})
    offset = T_base_arm()[2, 3]
    known = grasp_geometry(seen, 0.03, 0.03)
    assert known.top_z_m == pytest.approx(0.12 + offset) and known.bottom_z_m == pytest.approx(0.02 + offset)
    assert known.grasp_m[2] - g.finger_length_m / 2 == pytest.approx(0.12 + offset - (g.finger_length_m - 0.005))  # 10 cm tall: fingers' depth
    flat = grasp_geometry(seen.model_copy(update={"support_z_m": 0.115}), 0.03, 0.03)  # a "support" at the top: not believed
    assert flat.bottom_z_m == pytest.approx(0.12 + offset - 0.03)
    with pytest.raises(GraspStop, match="no 3D point"):
        grasp_geometry(_update(arm_point, (0.06, 0.04, 0.01)).model_copy(update={"point_base_m": None}), 0.03, 0.03)


def test_the_fingers_open_only_as_wide_as_the_room_beside_the_object_allows():
    """A neighbour beside the narrow side: the opening narrows to keep the fingers off it; with
    no room there, the fingers close across the other side where it has room; with no room on
    either, the narrow side as without the room (contact sensing stops a finger landing on it)."""
    from services.motion.grasp_plan import FINGER_SPARE_M, ROOM_SAFETY_M, fit_fingers

    g = ROBOT.gripper
    free = fit_fingers(0.3, 0.05, 0.04, None, 0.04)
    assert free[:2] == (pytest.approx(0.3 + math.pi / 2), pytest.approx(0.08)) and "no room measured" in free[2]
    assert fit_fingers(0.3, 0.05, 0.04, (0.07, 0.07), 0.04)[:2] == free[:2]  # room enough: as without it
    yaw, width, why = fit_fingers(0.3, 0.05, 0.04, (0.055, 0.03), 0.04)  # 5.5 cm from the centre across the narrow side
    assert yaw == pytest.approx(0.3 + math.pi / 2) and "narrowed" in why
    assert width / 2 + g.finger_thickness_m + ROOM_SAFETY_M == pytest.approx(0.055) and (width - 0.04) / 2 >= FINGER_SPARE_M
    yaw, width, why = fit_fingers(0.3, 0.045, 0.04, (0.022, 0.07), 0.04)  # touching across the narrow side: across the other
    assert yaw == pytest.approx(0.3) and width == pytest.approx(0.085) and why == "across the long side"
    yaw, width, why = fit_fingers(0.3, 0.05, 0.04, (0.04, 0.03), 0.04)  # a 2 cm gap beside the narrow side: the finger in its middle
    assert yaw == pytest.approx(0.3 + math.pi / 2) and width == pytest.approx(0.04 + (0.02 - g.finger_thickness_m)) and "middle" in why
    yaw, width, why = fit_fingers(0.3, 0.05, 0.04, (0.021, 0.026), 0.04)  # boxed in: no better choice
    assert (yaw, width) == free[:2] and "no room for a finger" in why


def test_a_closing_direction_whose_finger_met_something_is_not_taken_again():
    """After a contact on the way down (a neighbour the depth did not show, the palm over a taller
    one) the next attempt closes another way: the other axis, then a diagonal; with every way
    touched, the first choice again. Either sign of a direction is the same direction."""
    from services.motion.grasp_plan import fit_fingers

    narrow = 0.3 + math.pi / 2
    first = fit_fingers(0.3, 0.05, 0.04, (0.07, 0.07), 0.04)
    assert first[0] == pytest.approx(narrow)
    for touched in (narrow, narrow + math.pi, narrow - 0.2):  # the same direction, its reverse, a near one
        yaw, width, why = fit_fingers(0.3, 0.05, 0.04, (0.07, 0.07), 0.04, avoid=(touched,))
        assert yaw == pytest.approx(0.3) and width == pytest.approx(0.085) and "long side" in why, (touched, why)
    yaw, _, why = fit_fingers(0.3, 0.05, 0.04, None, 0.04, avoid=(narrow,))  # no room measured: the long side still
    assert yaw == pytest.approx(0.3) and "met something" in why
    yaw, width, why = fit_fingers(0.3, 0.03, 0.03, (0.07, 0.07), 0.04, avoid=(narrow, 0.3))  # both axes touched: a diagonal
    assert abs(yaw - narrow) == pytest.approx(math.pi / 4) and "diagonally" in why
    assert width == pytest.approx(min(ROBOT.gripper.max_width_m, 0.03 * math.sqrt(2) + 0.04))
    every = (narrow, 0.3, narrow + math.pi / 4, narrow - math.pi / 4)
    yaw, width, why = fit_fingers(0.3, 0.03, 0.03, (0.07, 0.07), 0.04, avoid=every)
    assert (yaw, width) == pytest.approx(fit_fingers(0.3, 0.03, 0.03, (0.07, 0.07), 0.04)[:2]) and "no other way" in why
    yaw, _, why = fit_fingers(0.3, 0.08, 0.04, (0.07, 0.07), 0.04, avoid=(narrow,))  # too long for the other ways: the narrow side again
    assert yaw == pytest.approx(narrow) and "no other way" in why


def _around(centre_arm, cell=0.005, half=0.07, support_z=0.0, stands=()):
    """A ``HeightMap`` (arm frame) around ``centre_arm``: the support everywhere, and each of
    ``stands`` ((x0, y0, x1, y1) in the arm frame, height z) as tall as it says."""
    from common.schemas import HeightMap

    n = int(round(2 * half / cell))
    origin = (centre_arm[0] - half, centre_arm[1] - half)
    heights = np.full((n, n), round(support_z * 1000), dtype=np.int16)
    xs = origin[0] + (np.arange(n) + 0.5) * cell
    ys = origin[1] + (np.arange(n) + 0.5) * cell
    for (x0, y0, x1, y1), z in stands:
        heights[np.ix_((ys >= y0) & (ys <= y1), (xs >= x0) & (xs <= x1))] = round(z * 1000)
    return HeightMap(origin_m=origin, cell_m=cell, heights_mm=heights)


def test_the_fingers_close_the_way_that_keeps_the_palm_clear_of_a_taller_neighbour():
    """What stands beside the object under the palm's outline (the track's surroundings): the
    fingers close the other way where the palm clears it there; where neither way does, shallower
    by as much if enough of the object stays between the fingers, else as deep as before (too
    shallow a grip slips), the plan saying the palm may meet it; with nothing beside it, across
    the narrow side as deep as the fingers go."""
    from services.motion.grasp_plan import MIN_GRIP_DEPTH_M, PALM_SPARE_M, SHALLOW_GRIP_SHARE, grasp_geometry, palm_depth

    g = ROBOT.gripper
    full = g.finger_length_m - 0.005
    centre = np.array([0.45, 0.0, 0.035])  # arm frame: the block's top at 0.07, on a support at 0.0
    block = _update(centre, (0.05, 0.048, 0.07)).model_copy(update={"top_z_m": 0.07, "support_z_m": 0.0})

    def depth(geometry) -> float:
        return geometry.top_z_m - (geometry.grasp_m[2] - g.finger_length_m / 2)

    free = grasp_geometry(block.model_copy(update={"surroundings": _around(centre)}), 0.07, 0.04)
    assert depth(free) == pytest.approx(full) and abs(math.sin(free.closing_yaw_rad)) == pytest.approx(1.0)  # across y
    assert "palm" not in free.fingers
    # an 11.5 cm post by the block's corner: under the palm closing across y, not across x
    post = ((centre[0] + 0.018, centre[1] + 0.03, centre[0] + 0.03, centre[1] + 0.05), 0.115)
    turned = grasp_geometry(block.model_copy(update={"surroundings": _around(centre, stands=(post,))}), 0.07, 0.04)
    assert abs(math.cos(turned.closing_yaw_rad)) == pytest.approx(1.0) and "turned" in turned.fingers, turned.fingers
    assert depth(turned) == pytest.approx(full)
    # a 10 cm can along the block's long side: under the palm either way
    can = ((centre[0] + 0.026, -0.027, centre[0] + 0.08, 0.027), 0.10)
    kept = grasp_geometry(block.model_copy(update={"surroundings": _around(centre, stands=(can,))}), 0.07, 0.04)
    assert abs(math.sin(kept.closing_yaw_rad)) == pytest.approx(1.0) and depth(kept) == pytest.approx(full)
    T = T_base_arm()
    top_base, can_base = ((T @ np.array([0.0, 0.0, z, 1.0]))[2] for z in (0.07, 0.10))
    clear_depth = top_base + g.finger_length_m - can_base - PALM_SPARE_M  # the palm's underside 5 mm over the can
    assert f"{(full - clear_depth) * 1000:.0f} mm before the grasp pose" in kept.fingers, kept.fingers
    assert kept.palm_meets_m == pytest.approx(full - clear_depth, abs=0.001)  # the approach slows before it
    assert palm_depth(_around(centre, stands=(can,)), T, kept.grasp_m[:2], math.pi / 2, top_base, 0.05) == pytest.approx(clear_depth, abs=0.001)
    # a 9 cm one: shallower by as much keeps the palm over it and 3 cm of the block between the
    # fingers (over the share of its height a grip needs): so, not into it
    lower = ((centre[0] + 0.026, -0.027, centre[0] + 0.08, 0.027), 0.09)
    shallow = grasp_geometry(block.model_copy(update={"surroundings": _around(centre, stands=(lower,))}), 0.07, 0.04)
    low_base = (T @ np.array([0.0, 0.0, 0.09, 1.0]))[2]
    assert depth(shallow) == pytest.approx(top_base + g.finger_length_m - low_base - PALM_SPARE_M, abs=0.001) and depth(shallow) < full
    assert depth(shallow) >= max(MIN_GRIP_DEPTH_M, SHALLOW_GRIP_SHARE * 0.07) and "less deep" in shallow.fingers, shallow.fingers


def test_a_grasp_plan_is_a_straight_checked_line_or_a_standoff(ik):
    """In reach: a top-down line from the pre-grasp pose down to the grasp, the wrist roll
    continuous along it; out of reach: ``out_of_reach`` with where the base should stand."""
    from services.motion.check import check_motion
    from services.motion.grasp_plan import GraspStop, grasp_geometry, plan_grasp

    geometry = grasp_geometry(_update((0.40, -0.05, 0.05), (0.05, 0.03, 0.05), (0.0, 1.0, 0.0)), 0.05, 0.03)
    plan = plan_grasp(ik, geometry, "auto", 0.12, 4)
    assert plan.mode == "top" and np.allclose(plan.axis, (0, 0, -1)) and len(plan.line) == 4
    points = [(T_base_arm() @ fk(q, "tcp"))[:3, 3] for q in [plan.pregrasp, *plan.line]]
    assert np.linalg.norm(points[-1] - geometry.grasp_m) < 0.001
    assert np.allclose([p[:2] for p in points], geometry.grasp_m[:2], atol=0.005)  # vertical, within the waypoints' 5 mm
    assert points[0][2] - geometry.grasp_m[2] == pytest.approx(plan.distance_m, abs=0.005)
    assert np.abs(np.diff([q[4] for q in [plan.pregrasp, *plan.line]])).max() < 0.2  # no wrist flip on the way down
    for a, b in zip([plan.pregrasp, *plan.line[:-1]], plan.line):
        check_motion(a, b, (geometry.support,))
    far = grasp_geometry(_update((1.2, 0.4, 0.05), (0.05, 0.03, 0.05)), 0.05, 0.03)
    with pytest.raises(GraspStop) as stop:
        plan_grasp(ik, far)
    assert stop.value.outcome == "out_of_reach" and stop.value.standoff is not None
    assert stop.value.standoff.distance_m > 0.5


def test_beyond_the_top_down_reach_the_grasp_tilts_outwards_and_keeps_the_finger_tips_as_high(ik):
    """Past the farthest top-down grasp, the ``oblique`` approach (what a grasp takes where the
    base cannot bring the target nearer) tilts 30 degrees outwards (the wrist link leaning back
    over the arm reaches farther); the fingers closing along the tilt, the lower pad's tip stays
    no lower than a top-down grasp's tips would be (the grasp raised)."""
    from services.motion.grasp_plan import GraspStop, grasp_geometry, plan_grasp
    from services.motion.ik import OBLIQUE_TILT_RAD, OBLIQUE_TILTS_RAD

    g = ROBOT.gripper

    def geometry(r: float):  # the major axis across the line from the arm: the fingers close along it, the worst case
        return grasp_geometry(_update((r, 0.0, 0.05), (0.05, 0.03, 0.05), (0.0, 1.0, 0.0)), 0.05, 0.03)
    top_reach = None
    for r in np.arange(0.40, 0.70, 0.01):
        try:
            plan_grasp(ik, geometry(r), "top")
        except GraspStop:
            top_reach = float(r)
            break
    assert top_reach is not None
    far = geometry(top_reach + 0.03)
    with pytest.raises(GraspStop):
        plan_grasp(ik, far)  # auto: top-down only
    reached = [tilt for tilt in OBLIQUE_TILTS_RAD if _plans(ik, far, "oblique", tilt)]
    assert reached
    for tilt in reached:
        plan = plan_grasp(ik, far, "oblique", tilt_rad=tilt)
        assert plan.mode == "oblique" and plan.tilt_rad == tilt
        assert math.acos(-plan.axis[2]) == pytest.approx(tilt, abs=1e-6) and plan.axis[0] > 0  # tilted outwards
        T = T_base_arm() @ fk(plan.line[-1], "tcp")
        tips = [T[:3, 3] + side * far.open_width_m / 2 * T[:3, 0] + g.finger_length_m / 2 * T[:3, 2] for side in (1.0, -1.0)]
        assert min(t[2] for t in tips) >= far.grasp_m[2] - g.finger_length_m / 2 - 0.002, tips
        assert np.linalg.norm(T[:3, 3][:2] - far.grasp_m[:2]) < 0.001  # over the object's centre
    # of the tilts, the least that reaches: farther out, more
    assert plan_grasp(ik, far, "oblique").tilt_rad == reached[0]
    farthest = None
    for r in np.arange(top_reach, top_reach + 0.2, 0.01):
        try:
            farthest = plan_grasp(ik, geometry(float(r)), "oblique")
        except GraspStop:
            break
    assert farthest is not None and farthest.tilt_rad == OBLIQUE_TILT_RAD


def test_collaborative_mode_keeps_the_tool_under_its_speed_cap():
    """A fast sweep: at full speed the TCP goes well over 250 mm/s; with the cap, the scale that
    ``plan_motion`` picks streams it (the very ruckig trajectory, through our FK) under 250 mm/s."""
    from services.motion.check import plan_motion

    start, target = (-1.2, 0.3, 0.8, 1.2, 0.0), (1.2, 0.5, 0.6, 1.0, 0.5)
    free = plan_motion(start, target, tool_speed_cap_m_s=math.inf)  # measured, not capped
    assert free.speed_scale == 1.0 and free.peak_tool_speed_m_s > 0.4
    capped = plan_motion(start, target, tool_speed_cap_m_s=0.25)
    assert capped.speed_scale < 1.0 and capped.peak_tool_speed_m_s <= 0.25 and capped.duration_s > free.duration_s
    streamer = JointStreamer(0.01, capped.speed_scale)
    streamer.reset(start)
    streamer.set_target(target)
    tcp = [(T_base_arm() @ fk(start, "tcp"))[:3, 3]]
    while not (sp := streamer.step()).finished:
        tcp.append((T_base_arm() @ fk(sp.position, "tcp"))[:3, 3])
    assert np.max(np.linalg.norm(np.diff(tcp, axis=0), axis=1) / 0.01) <= 0.25 + 1e-6
    assert len(capped.samples) > 10 and capped.samples[-1][0] == pytest.approx(capped.duration_s)


def test_a_contact_is_the_tool_pressing_along_its_motion_not_the_model_error_across_it():
    """The watch on the way down: the tool's force estimate changing along the motion (the tool
    pressing on what it runs into) is a contact; the same change across the motion (the gravity
    model's error in another pose, a servo lagging sideways) is not; without an axis, either is."""
    from services.motion.contact import ContactWatch

    class Sensor:
        def __init__(self) -> None:
            self.now = np.zeros(3)

        def force(self, q, effort, acceleration=None):
            return self.now

    for axis, push, contact in (((0, 0, -1), (0, 0, -8.0), True), ((0, 0, -1), (8.0, 0, 0), False), (None, (8.0, 0, 0), True),
                                ((0, 0, -1), (0, 0, 8.0), False)):
        sensor = Sensor()
        watch = ContactWatch(sensor, 6.0, axis=axis)  # type: ignore[arg-type]
        for _ in range(3):  # the reference, at rest
            assert watch.check(None, None) is None
        sensor.now = np.array(push)
        found = [watch.check(None, None) for _ in range(3)]
        assert (found[-1] is not None) == contact, (axis, push)


def test_an_estimate_swinging_from_state_to_state_is_not_a_contact_and_a_growing_one_is_found_as_soon():
    """The false contacts traced in bench/pick.py (no object touched): the estimate along the
    motion swinging up and down on alternate states (7.1, -5, 6.3 N ...), which the median of
    three took for a contact. A contact growing from state to state is found at the same state
    as before; a single spike is still not one."""
    from services.motion.contact import ContactWatch

    class Sensor:
        def __init__(self) -> None:
            self.now = np.zeros(3)

        def force(self, q, effort, acceleration=None):
            return self.now

    def first_contact(along: list[float]) -> int | None:
        sensor = Sensor()
        watch = ContactWatch(sensor, 6.0, axis=(0, 0, -1))  # type: ignore[arg-type]
        for _ in range(3):
            watch.check(None, None)
        for i, f in enumerate(along):
            sensor.now = np.array([0.0, 0.0, -f])
            if watch.check(None, None) is not None:
                return i
        return None

    assert first_contact([0.0, 7.1, -5.0, 6.3, -4.0, 6.8, -6.0, 6.6, -3.0]) is None  # swinging: no contact
    assert first_contact([0.0, 0.0, 9.0, 0.0, 0.0, 0.0]) is None  # one state's spike
    assert first_contact([0.0, 1.0, 3.0, 6.5, 9.0, 14.0]) == 4  # growing: when the median of three passes 6 N
    assert first_contact([0.0, 6.1, -3.0, 22.3, 30.0]) == 3  # landing hard after a swing: at once


def _pixel(q, point) -> tuple[float, float, float]:
    """(u, v, depth) of ``point`` (the arm's base frame) in the wrist camera at ``q``."""
    T = np.linalg.inv(fk(q, "camera"))
    p = T[:3, :3] @ np.asarray(point) + T[:3, 3]
    c = ROBOT.camera.color
    return c.fx_px * p[0] / p[2] + c.cx_px, c.fy_px * p[1] / p[2] + c.cy_px, p[2]


def test_the_gaze_pitches_the_wrist_to_bring_a_far_target_mid_view():
    from common.robot.description import LOOK_NEAR_RAD
    from services.motion.grasp_plan import gaze

    c = ROBOT.camera.color
    far = (1.1, 0.0, 0.14)  # on a table 1.1 m off: at the near look's top edge, about to leave it as the base drives
    u, v, z = _pixel(np.array(LOOK_NEAR_RAD), far)
    assert v < 50, (u, v, z)
    q = gaze(np.array(LOOK_NEAR_RAD), far)
    assert np.array_equal(np.delete(q, 3), np.delete(np.array(LOOK_NEAR_RAD), 3))  # the wrist pitch only
    u, v, z = _pixel(q, far)
    assert z > 0 and abs(v - c.cy_px) < 40 and 0 <= u < c.width_px, (u, v)
    near = (0.45, 0.0, 0.14)  # closing in, the wrist pitches back down
    assert gaze(q, near)[3] > q[3] + 0.2
    u, v, _ = _pixel(gaze(q, near), near)
    assert abs(v - c.cy_px) < 40, v
    beside = (0.3, -0.5, 0.14)  # the base going round a table: the target off to the right
    assert not 0 <= _pixel(q, beside)[0] < c.width_px
    turned = gaze(q, beside, pan=True)
    u, v, z = _pixel(turned, beside)
    assert z > 0 and abs(u - c.cx_px) < 40 and abs(v - c.cy_px) < 40, (u, v)
    assert np.array_equal(np.delete(turned, (0, 3)), np.delete(q, (0, 3)))


def test_a_mask_seen_at_the_edge_is_placed_from_its_depth_and_the_capture_pose():
    """Where a search turns the camera to look at a match cut by the image's border: the mask's
    centroid at its median depth, through the capture joint state, lands on the true point."""
    from common.testing import sample_rgbd_frame
    from services.motion.grasp import _mask_point

    frame = sample_rgbd_frame()
    k, depth_m = frame.intrinsics, 0.8
    mask = np.zeros(frame.depth.shape, bool)
    mask[200:240, 0:30] = True  # cut by the left border
    depth = np.zeros(frame.depth.shape, np.uint16)
    depth[mask] = round(depth_m / frame.depth_scale_m)
    frame = frame.model_copy(update={"depth": depth})
    camera = np.array([(14.5 - k.cx_px) / k.fx_px * depth_m, (219.5 - k.cy_px) / k.fy_px * depth_m, depth_m, 1.0])
    truth = (fk(frame.joint_state.position, "camera") @ camera)[:3]
    assert _mask_point(frame, mask) == pytest.approx(truth, abs=1e-3)
    assert np.isnan(_mask_point(frame.model_copy(update={"depth": np.zeros_like(depth)}), mask)).all()  # no depth: nowhere


def test_a_contact_at_the_bottom_of_the_approach_closes_there_and_one_above_is_retried():
    """The pads brushing the object's side in the last centimetre are the fingers around it: the
    grasp closes there. A finger on the object's top (as far above the grasp pose as the tips go
    below the top) or on a neighbour higher up is a miss to retry; for a low object the bottom
    centimetre shrinks to half the tips' depth."""
    from services.motion.grasp import CLOSE_ON_CONTACT_M, closes_at_contact
    from services.motion.grasp_plan import GraspGeometry

    half = ROBOT.gripper.finger_length_m / 2

    def aim(top_z: float, tips_z: float) -> GraspGeometry:
        return GraspGeometry(grasp_m=np.array([0.5, 0.0, tips_z + half]), closing_yaw_rad=0.0, open_width_m=0.08, top_z_m=top_z, bottom_z_m=tips_z - 0.008)

    egg = aim(top_z=0.432, tips_z=0.400)  # tips 32 mm below its top
    assert closes_at_contact(egg, 0.004) and closes_at_contact(egg, CLOSE_ON_CONTACT_M - 1e-4)
    assert not closes_at_contact(egg, CLOSE_ON_CONTACT_M + 1e-4) and not closes_at_contact(egg, 0.032)  # on its top
    flat = aim(top_z=0.410, tips_z=0.400)  # tips only 10 mm below its top
    assert closes_at_contact(flat, 0.004) and not closes_at_contact(flat, 0.006)


def test_the_lift_goes_straight_up_with_the_hand_as_it_grasped(ik):
    """Where the arm cannot lift the whole way top-down (the black can of scene 2, grasped at
    0.49 m ahead), it goes straight up top-down as far as it reaches so, and only then on up as the
    arm reaches: a lift that turned to a front approach from the start wedged the can against the
    table and crushed it."""
    from services.motion.grasp import straight_lift

    for grasped, least in (([0.49, -0.041, 0.411], 0.05), ([0.40, 0.25, 0.48], 0.02)):  # then high up at 0.4 m ahead: 2-4 cm
        grasp = ik.solve(np.array(grasped), "top", closing_yaw_rad=0.0)
        tcp = ik.tcp(grasp.q)[:3, 3]
        with pytest.raises(IKError):  # the whole lift is out of the top-down reach here...
            ik.solve(tcp + (0.0, 0.0, 0.10), "top", 0.0, seed=grasp.q)
        (q_off, off), (q_up, up) = straight_lift(ik, tcp, "top", 0.0, grasp.q, 0.10)
        assert least <= off < 0.10 and up == 0.10
        T_off, T_up = T_base_arm() @ fk(q_off, "tcp"), T_base_arm() @ fk(q_up, "tcp")  # our DH model
        assert np.linalg.norm(T_off[:3, 3] - (tcp + (0.0, 0.0, off))) < 0.002
        assert math.degrees(math.acos(np.clip(-T_off[2, 2], -1, 1))) < 5.0  # ...so first straight up, still pointing down
        for q_way in np.linspace(grasp.q, q_off, 6):  # (the joint-space move keeps the hand pointing down on the way)
            assert math.degrees(math.acos(np.clip(-(T_base_arm() @ fk(q_way, "tcp"))[2, 2], -1, 1))) < 5.0
        assert np.linalg.norm(T_up[:3, 3] - tcp - (0, 0, 0.10)) < 0.002  # then the rest of the way
    reachable = ik.solve(np.array([0.45, 0.0, 0.30]), "top", closing_yaw_rad=0.0)  # in the open: one straight lift
    (q, up), = straight_lift(ik, ik.tcp(reachable.q)[:3, 3], "top", 0.0, reachable.q, 0.10)
    assert up == 0.10 and math.degrees(math.acos(np.clip(-(T_base_arm() @ fk(q, "tcp"))[2, 2], -1, 1))) < 5.0
    with pytest.raises(IKError):  # nowhere near straight up that way: refused, not turned
        straight_lift(ik, np.array([0.62, 0.0, 0.55]), "top", 0.0, None, 0.10)


def test_a_stall_is_the_process_not_running_not_a_grasp_planning_on_a_loaded_machine():
    """The control loop's gap (``frozen``): a grasp's IK search (``computing``) holds the loop
    while the arm stands; on a loaded machine it takes longer and gets a share of the CPU. That
    ended grasps as "control loop stalled 0.66 s" in a cluttered bench run; a freeze or a
    starvation beyond the computation still ends them."""
    stall = 0.5
    assert not frozen(0.66, 0.12, 0.45, stall)  # the planning, starved by the other services
    assert not frozen(0.01, 0.0, 0.0, stall)  # a cycle
    assert frozen(1.2, 0.0, 0.0, stall)  # SIGSTOP: no CPU, nothing computed
    assert frozen(1.2, 0.1, 0.45, stall)  # starved well beyond the planning
    assert not frozen(1.2, 0.9, 0.0, stall)  # its own thread busy (a long decode): it ran


def test_a_tilted_approach_closes_the_way_whose_fingers_do_not_sweep_through_a_taller_neighbour(ik):
    """Beyond the top-down reach the approach tilts outwards, so the fingers come down from nearer
    the arm and shift outwards as they go: a finger clear of a taller neighbour at the grasp pose
    (nearer the arm than the object) lands on it on the way (seen in cluttered bench runs: the
    can beside a block, 26 mm taller). The sweep (``approach_sweep``, against the track's
    surroundings) passes that closing over for one whose fingers and palm stay clear; with
    nothing beside the object, the first choice stands; where no way clears, the first all the
    same, the plan saying what it may meet."""
    from services.motion.grasp_plan import approach_sweep, grasp_geometry, plan_grasp
    from services.motion.ik import OBLIQUE_TILT_RAD

    def update(r: float, stands=()):  # the major axis across the line from the arm: the fingers close along the tilt
        u = _update((r, 0.0, 0.025), (0.05, 0.03, 0.05), (0.0, 1.0, 0.0)).model_copy(update={"top_z_m": 0.05, "support_z_m": 0.0})
        return u.model_copy(update={"surroundings": _around((r, 0.0), stands=stands)})

    top_reach = next(float(r) for r in np.arange(0.40, 0.70, 0.01)
                     if not _plans(ik, grasp_geometry(update(r), 0.05, 0.03), "top"))
    r = top_reach + 0.03
    free = grasp_geometry(update(r), 0.05, 0.03)
    assert abs(math.cos(free.closing_yaw_rad)) == pytest.approx(1.0) and free.others  # along the tilt; the long side next
    plan = plan_grasp(ik, free, "oblique")
    assert plan.mode == "oblique" and not plan.swept and not plan.sweep
    assert plan.geometry is not None and plan.geometry.closing_yaw_rad == pytest.approx(free.closing_yaw_rad)
    # a post 3.5 cm taller than the object, 2 cm beyond the near finger's outer face at the grasp pose
    g = ROBOT.gripper
    near = r - free.open_width_m / 2 - g.finger_thickness_m - 0.02
    post = ((near - 0.03, -0.02, near, 0.02), 0.085)
    crowded = grasp_geometry(update(r, (post,)), 0.05, 0.03)
    assert crowded.closing_yaw_rad == pytest.approx(free.closing_yaw_rad)  # nothing in the way at the grasp pose itself
    least = plan_grasp(ik, crowded, "oblique")  # tilted less, the fingers shift less: clear of it as they are
    assert least.tilt_rad < OBLIQUE_TILT_RAD and not least.swept and not least.sweep
    first = plan_grasp(ik, crowded, "oblique", tilt_rad=OBLIQUE_TILT_RAD)  # tilted fully, the first choice's finger lands on it
    assert first.swept and _avoided_yaw(first.swept[0], free.closing_yaw_rad)
    assert first.geometry is not None and abs(math.sin(first.geometry.closing_yaw_rad)) == pytest.approx(1.0)  # across the long side
    assert not first.sweep
    full = plan_grasp(ik, free, "oblique", tilt_rad=OBLIQUE_TILT_RAD)
    assert full.geometry is not None
    T = T_base_arm() @ fk(full.line[-1], "tcp")
    hit = approach_sweep(replace(full.geometry, around=crowded.around), T[:3, :3], full.axis, full.distance_m, T_base_arm())
    assert hit is not None and "a finger" in hit.what and "beside it" in hit.what, hit  # the first choice's finger, on the post
    assert 0.0 < hit.up_m <= full.distance_m
    # a 15 cm wall along the near side, 1 cm from the object: every way and every tilt meets it
    walled = grasp_geometry(update(r, (((r - 0.09, -0.07, r - 0.035, 0.07), 0.15),)), 0.05, 0.03)
    blocked = plan_grasp(ik, walled, "oblique")
    assert "would pass" in blocked.sweep and blocked.geometry is not None and blocked.tilt_rad == least.tilt_rad  # the least tilt
    assert 0.0 < blocked.sweep_up_m <= blocked.distance_m  # where: the approach slows before it
    assert blocked.geometry.closing_yaw_rad == pytest.approx(walled.closing_yaw_rad)  # the first choice all the same
    # top-down, the fingers' path is where they end: the room beside the object says all
    assert approach_sweep(crowded, np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.0, -1.0]), 0.12, T_base_arm()) is None


def _plans(ik, geometry, approach, tilt_rad=None) -> bool:
    from services.motion.grasp_plan import GraspStop, plan_grasp

    try:
        plan_grasp(ik, geometry, approach, tilt_rad=tilt_rad)
        return True
    except GraspStop:
        return False


def _avoided_yaw(a: float, b: float) -> bool:
    return abs((a - b + math.pi / 2) % math.pi - math.pi / 2) < 1e-6
