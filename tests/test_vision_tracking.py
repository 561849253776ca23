"""Eye-in-hand tracking in the twin: the arm moves, the camera with it; the tracker follows the
target from FK and the last 3D estimate, reports it lost when it leaves the view, and finds it
again when it comes back. Errors are against the twin's ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from common.robot import ROBOT
from common.schemas import PromptPoint, SegmentationPrompt
from services.sim.sensors import WristCamera
from services.sim.truth import capture, sway, view, visible_centroid_arm, visible_objects
from services.vision.rgbd_segmenter import RGBDSegmenter
from services.vision.tracker import Tracker

LOOK = np.array([0.0, -0.2, 0.9, 1.6, 0.0])


@pytest.mark.slow
def test_tracks_through_arm_motion_loses_out_of_view_and_reacquires():
    frame, _, geoms, twin = view(1)
    obj, _, (x, y) = next(visible_objects(twin, geoms))
    segmenter = RGBDSegmenter()
    tracker = Tracker(segmenter)
    mask = segmenter.predict(segmenter.set_image(frame), SegmentationPrompt(points=(PromptPoint(x_px=x, y_px=y),)))[0].mask
    start = tracker.start("target-1", frame, mask)
    assert not start.lost and start.confidence > 0.5
    camera = WristCamera(twin.model)
    errors, lost, seq = [], 0, 2
    for i in range(40):  # the arm sways (all five joints) at ~30 frames per second
        twin.set_arm_target(sway(i))
        twin.step(17)
        frame, z, geoms = capture(twin, camera, seq)
        seq += 1
        update = tracker.update(frame)
        truth = geoms == twin.model.geom(obj.name).id
        assert truth.sum() > 500, "the test's motion keeps the target in view"
        errors.append(np.linalg.norm(np.array(update.point_base_m) - visible_centroid_arm(frame, z, truth)))
        lost += update.lost
        assert update.mask is not None and update.mask[truth].mean() > 0.8
    assert lost == 0 and np.median(errors) < 0.01 and max(errors) < 0.02

    twin.set_arm_target(LOOK + np.array([1.5, 0.0, 0.0, 0.0, 0.0]))  # turn away: the target leaves the view
    for _ in range(45):
        twin.step(17)
        frame, _, _ = capture(twin, camera, seq)
        seq += 1
        update = tracker.update(frame)
    assert update.lost and update.mask is None and update.confidence < 0.2 and update.age_ms > 100

    twin.set_arm_target(LOOK)  # back: the tracker finds it again
    for _ in range(60):
        twin.step(17)
        frame, _, _ = capture(twin, camera, seq)
        seq += 1
        update = tracker.update(frame)
        if not update.lost:
            break
    assert not update.lost and update.mask is not None and update.age_ms == 0
    camera.close()


def test_odom_point_applies_the_base_pose():
    from common.schemas import Odometry, Pose2D
    from services.vision.service import odom_point

    odom = Odometry(stamp_ns=1, pose=Pose2D(x_m=1.0, y_m=2.0, yaw_rad=np.pi / 2), linear_m_s=0.0, angular_rad_s=0.0)
    x, y, z = odom_point(odom, (0.5, 0.0, 0.1))
    mount = ROBOT.base.arm_mount_xyz_m
    assert (x, y, z) == pytest.approx((1.0, 2.0 + 0.5 + mount[0], 0.1 + mount[2]))


async def test_a_track_is_carried_in_the_map_where_slam_corrects_the_odometry():
    """The base's map pose at a scan and the odometry at the scan's stamp give the odometry frame
    in the map; a track started with that known is carried in the map (the odometry at each
    frame's time, corrected): after a turn whose odometry says 60 degrees where SLAM saw 51 (a
    crawler's slip), the arm's frame is where the map says. One started before is carried in the
    odometry frame for its life (a switch would jump it)."""
    import math
    from types import SimpleNamespace

    from common.robot.kinematics import T_odom_arm
    from common.robot.pose_history import PoseHistory
    from common.schemas import Odometry, Pose2D
    from services.vision.service import VisionService

    def odometry(stamp_ns: int, x: float, y: float, yaw: float, frame: str = "odom") -> Odometry:
        return Odometry(stamp_ns=stamp_ns, frame_id=frame, pose=Pose2D(x_m=x, y_m=y, yaw_rad=yaw), linear_m_s=0.0, angular_rad_s=0.0)

    history = PoseHistory()
    history.append(0, (0.0, 0.0, 0.0))
    history.append(100, (0.0, 0.0, math.radians(60)))  # what the tracks turned

    class Poses:
        def __aiter__(self):
            async def gen():
                yield odometry(100, 0.02, -0.01, math.radians(51), "map")  # what the scan matching saw
            return gen()

    vision = SimpleNamespace(odom_history=history, T_map_odom=None, _carry_in_map=False,
                             bus=SimpleNamespace(subscribe=lambda key, policy: Poses()))
    assert np.allclose(VisionService._T_world_arm(vision, 100), T_odom_arm((0.0, 0.0, math.radians(60))))  # no map pose yet
    await VisionService._follow_map(vision)
    assert vision.T_map_odom is not None
    assert np.allclose(VisionService._T_world_arm(vision, 100), T_odom_arm((0.0, 0.0, math.radians(60))))  # a track of before: odometry
    vision._carry_in_map = True
    assert np.allclose(VisionService._T_world_arm(vision, 100), T_odom_arm((0.02, -0.01, math.radians(51))))
    assert VisionService._T_world_arm(SimpleNamespace(odom_history=PoseHistory(), T_map_odom=None, _carry_in_map=True), 5) is None


def test_a_target_first_seen_cut_by_the_border_is_still_found_when_seen_whole():
    """Seed 4's orange cup, the arm turned so that the image's border cuts it: the estimate from
    the part in view is 6 cm from where the whole view puts it, more than the jump gate allows.
    Turned back to where the camera sees it whole, the tracker takes the new view all the same
    (the gate widens by the size seen after a cut view), and its point is over the cup's centre;
    without the widening it is a miss."""
    from services.sim.truth import LOOK_POSE_RAD, true_centre_arm
    from services.vision.segmentation import cut_by_border

    _, _, _, twin = view(4)
    camera = WristCamera(twin.model)
    segmenter = RGBDSegmenter()
    cup = twin.model.geom("obj1_cup").id
    frames = {}
    for seq, pan in enumerate((0.35, 0.0)):
        q = np.array(LOOK_POSE_RAD, dtype=float)
        q[0] += pan
        twin.set_arm_target(q)
        twin.step(400)
        frame, _, geoms = capture(twin, camera, seq)
        ys, xs = np.nonzero(geoms == cup)
        frames[pan] = frame, (float(np.median(xs)), float(np.median(ys)))
    camera.close()
    centre = true_centre_arm(twin, "obj1_cup")
    cut, (x, y) = frames[0.35]
    mask = segmenter.predict(segmenter.set_image(cut), SegmentationPrompt(points=(PromptPoint(x_px=x, y_px=y),)))[0].mask
    assert cut_by_border(mask)
    for widened in (True, False):
        tracker = Tracker(segmenter)
        start = tracker.start("cup", cut, mask)
        assert tracker.track is not None and tracker.track.cut
        tracker.track.cut = widened
        update = tracker.update(frames[0.0][0])
        if widened:
            assert update.mask is not None and update.age_ms == 0 and not tracker.track.cut
            assert np.linalg.norm(np.subtract(update.point_base_m, start.point_base_m)) > tracker.max_jump_m  # the jump it took
            assert np.linalg.norm(np.subtract(update.point_base_m, centre)[:2]) < 0.01  # over the cup's centre
        else:
            assert update.mask is None and update.age_ms > 0
