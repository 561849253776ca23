"""The twin: deterministic scenes, objects that stay put, sensors that look like the real ones,
and gripper physics that holds (and crushes) objects. The scripted grasp reads ground truth and
solves its own IK: test-only, the motion service does this for real."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from common.robot import ROBOT
from common.robot.kinematics import T_base_arm, fk
from services.sim.scene import build_mjcf, footprint_polygon, make_scene, separation_m
from services.sim.sensors import LidarCaster, WristCamera
from services.sim.twin import GripperCommand, Twin

LOWER = np.array([j.lower_rad for j in ROBOT.joints])
UPPER = np.array([j.upper_rad for j in ROBOT.joints])
LOOK = (0.0, -0.2, 0.9, 1.6, 0.0)


def _tcp_error(q: np.ndarray, target: np.ndarray) -> np.ndarray:
    T = T_base_arm() @ fk(q, "tcp")
    return np.r_[target - T[:3, 3], 0.2 * np.cross(T[:3, 2], (0.0, 0.0, -1.0))]


def top_down_ik(target_base: np.ndarray, guess) -> np.ndarray:
    """Damped least squares: TCP at ``target_base`` (base_link), tool pointing down."""
    q = np.array(guess, dtype=float)
    for _ in range(300):
        e = _tcp_error(q, target_base)
        if np.linalg.norm(e) < 1e-6:
            break
        J = np.stack([-(_tcp_error(q + dq, target_base) - e) / 1e-6 for dq in np.eye(5) * 1e-6], axis=1)
        q = np.clip(q + J.T @ np.linalg.solve(J @ J.T + 1e-3 * np.eye(6), e), LOWER, UPPER)
    assert np.linalg.norm(_tcp_error(q, target_base)) < 1e-4, "the test's IK did not converge"
    return q


def align_fingers(q: np.ndarray, quat_wxyz: np.ndarray) -> np.ndarray:
    """Pick the wrist roll that puts the fingers' closing axis across a box's faces."""
    w, x, y, z = quat_wxyz
    box_yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    best, best_q = math.inf, q
    for roll in np.linspace(LOWER[4], UPPER[4], 701):
        candidate = q.copy()
        candidate[4] = roll
        axis = (T_base_arm() @ fk(candidate, "tcp"))[:3, 0]
        d = (math.atan2(axis[1], axis[0]) - box_yaw) % (math.pi / 2)
        d = min(d, math.pi / 2 - d)
        if d < best - 1e-9:
            best, best_q = d, candidate
    return best_q


def run_arm(twin: Twin, target, seconds: float) -> None:
    """Move the arm for ``seconds``, re-sending the gripper command every 0.1 s as a controller
    client does (the twin's gripper watchdog holds after 0.5 s without one)."""
    twin.set_arm_target(target)
    for _ in range(int(seconds / 0.1)):
        twin.set_gripper(twin.gripper)
        twin.step(int(0.1 / twin.dt))


def scripted_grasp(twin: Twin, obj: str, force_n: float, lift_m: float = 0.10) -> float:
    """Open, go above, descend, close in velocity mode (force-limited), lift. Returns the lift."""
    pos, quat = twin.object_pose(obj)
    z0 = pos[2]
    yaw = math.atan2(pos[1], pos[0] - ROBOT.base.arm_mount_xyz_m[0])
    q_grasp = align_fingers(top_down_ik(pos + (0, 0, 0.005), [yaw, 0.7, 0.8, 1.6, 0.0]), quat)
    q_above = top_down_ik(pos + (0, 0, lift_m), q_grasp)
    q_above[4] = q_grasp[4]
    twin.set_gripper(GripperCommand("position", width_m=0.08))
    run_arm(twin, q_above, 2.0)
    run_arm(twin, q_grasp, 1.5)
    twin.set_gripper(GripperCommand("velocity", velocity_m_s=-0.05, force_limit_n=force_n))
    run_arm(twin, q_grasp, 0.8)
    run_arm(twin, q_above, 2.0)
    return float(twin.object_pose(obj)[0][2] - z0)


def test_same_seed_same_scene_and_seeds_differ():
    assert make_scene(11) == make_scene(11)
    assert build_mjcf(make_scene(11)) == build_mjcf(make_scene(11))
    assert make_scene(11) != make_scene(12)
    outdoor = make_scene(11, "outdoor")
    assert not any(b.name.startswith("wall") for b in outdoor.boxes) and any(b.name.startswith("obstacle") for b in outdoor.boxes)
    kinds = {o.kind for seed in range(20) for o in make_scene(seed).objects}
    assert {"cube", "cup", "egg", "ball", "can"} <= kinds  # varied shapes, each with its crush force


def test_a_cluttered_table_has_6_to_10_objects_some_in_contact_none_overlapping_and_leaves_the_spread_scene_alone():
    touching, total = 0, 0
    for seed in range(10):
        clutter = make_scene(seed, layout="clutter")
        assert clutter.boxes == make_scene(seed).boxes  # the same room
        assert 6 <= len(clutter.objects) <= 10, seed
        outlines = [footprint_polygon(o.shape, o.half_size_m, o.position_m[:2], o.yaw_rad) for o in clutter.objects]
        gaps = [min(separation_m(a, b) for j, b in enumerate(outlines) if j != i) for i, a in enumerate(outlines)]
        assert min(gaps) >= 0.0, seed  # no two overlap
        touching += sum(g < 0.005 for g in gaps)  # in contact: under 5 mm, no finger fits between
        total += len(gaps)
    assert touching >= total / 3, (touching, total)
    assert make_scene(3, layout="clutter") == make_scene(3, layout="clutter")
    assert make_scene(3) == make_scene(3)


def test_the_separation_of_two_outlines_is_their_gap():
    a = footprint_polygon("box", (0.02, 0.02, 0.02), (0.0, 0.0), 0.0)
    b = footprint_polygon("box", (0.02, 0.02, 0.02), (0.05, 0.0), 0.0)
    assert separation_m(a, b) == pytest.approx(0.01)
    assert separation_m(a, footprint_polygon("sphere", (0.02, 0.02, 0.02), (0.03, 0.0), 0.0)) < 0  # they overlap


@pytest.mark.parametrize("seed,layout", [(0, "spread"), (1, "spread"), (2, "spread"), (3, "spread"), (1, "clutter"), (8, "clutter")])
def test_objects_settle_and_stay_put(seed, layout):
    twin = Twin(make_scene(seed, layout=layout))
    twin.step(250)  # they are placed 2 mm above the table
    settled = {name: twin.object_pose(name)[0] for name in twin.object_names}
    twin.step(1000)
    for name, before in settled.items():
        assert np.linalg.norm(twin.object_pose(name)[0] - before) < 1e-3, name


def test_wrist_camera_matches_the_description_and_sees_the_object():
    twin = Twin(make_scene(1))
    run_arm(twin, LOOK, 2.0)
    camera = WristCamera(twin.model)
    color, depth = camera.render(twin.data)
    c = ROBOT.camera.color
    assert color.shape == (c.height_px, c.width_px, 3) and color.dtype == np.uint8
    assert depth.shape == (c.height_px, c.width_px) and depth.dtype == np.uint16
    # Project the cube's true centre with the description's intrinsics and the FK camera pose:
    # the depth there is its distance (so intrinsics, hand-eye transform and joint state agree).
    q, _, _ = twin.joint_state()
    T_world_camera = T_base_arm() @ fk(q, "camera")
    top = twin.object_pose("obj0_cube")[0] + (0, 0, twin.spec.objects[0].half_size_m[2])
    p = np.linalg.inv(T_world_camera) @ np.r_[top, 1.0]
    u, v = c.fx_px * p[0] / p[2] + c.cx_px, c.fy_px * p[1] / p[2] + c.cy_px
    assert 0 <= u < c.width_px and 0 <= v < c.height_px
    patch = depth[int(v) - 3:int(v) + 4, int(u) - 3:int(u) + 4].astype(float) * ROBOT.camera.depth_scale_m
    assert np.median(patch[patch > 0]) == pytest.approx(p[2], abs=0.01)
    camera.close()


def test_depth_noise_grows_with_distance_and_stops_at_min_range():
    from services.sim.sensors import _NoiseBank, d415_depth

    rng = np.random.default_rng(0)
    bank = _NoiseBank(120, 160, rng)
    color = np.full((120, 160, 3), 128, np.uint8)
    spreads = []
    for z in (0.5, 1.0, 2.0):
        d = d415_depth(np.full((120, 160), z, np.float32), color, ROBOT.camera, bank).astype(float) / 1000
        spreads.append(np.std(d[d > 0]))
    assert spreads[0] < spreads[1] < spreads[2] and spreads[2] / spreads[1] == pytest.approx(4.0, rel=0.35)
    near = d415_depth(np.full((120, 160), 0.1, np.float32), color, ROBOT.camera, bank)
    assert (near == 0).all()  # below the D415's minimum range
    dark = d415_depth(np.full((120, 160), 1.0, np.float32), np.zeros_like(color), ROBOT.camera, bank)
    assert 0.4 < (dark == 0).mean() < 0.8  # holes on dark surfaces


def test_lidar_sees_the_table_ahead_and_the_back_wall_behind_at_their_distances():
    spec = make_scene(2)
    twin = Twin(spec)
    lidar = LidarCaster(twin.model)
    ranges = lidar.scan(twin.model, twin.data, twin.rng)
    assert ranges.shape == (ROBOT.lidar.beams,) and ranges.dtype == np.float32
    assert lidar.angle_increment * (ROBOT.lidar.beams - 1) == pytest.approx(math.radians(270))
    # straight ahead: the work table's near apron (the lidar's plane is below the table top)
    apron = next(b for b in spec.boxes if b.name == "work_table_apron1")
    assert apron.center_m[2] - apron.half_size_m[2] < ROBOT.lidar.mount_xyz_m[2] < apron.center_m[2] + apron.half_size_m[2]
    expected = apron.center_m[0] - apron.half_size_m[0] - ROBOT.lidar.mount_xyz_m[0]
    ahead = ranges[ROBOT.lidar.beams // 2 - 5: ROBOT.lidar.beams // 2 + 6]
    assert np.nanmedian(ahead) == pytest.approx(expected, abs=0.03)
    # turned around, the back wall
    twin.place_base(0.0, 0.0, math.pi)
    wall = next(b for b in spec.boxes if b.name == "wall_back")
    expected = -(wall.center_m[0] + wall.half_size_m[0]) - ROBOT.lidar.mount_xyz_m[0]
    assert ranges_at(lidar.scan(twin.model, twin.data, twin.rng), lidar, 0.0) == pytest.approx(expected, abs=0.05)
    valid = ranges[np.isfinite(ranges)]
    assert valid.min() >= ROBOT.lidar.min_range_m and valid.max() <= ROBOT.lidar.max_range_m


def test_base_slips_and_its_odometry_drifts():
    twin = Twin(make_scene(0))
    for _ in range(20):  # 2 s backing away from the table at 0.3 m/s, turning at 0.3 rad/s, commands at 10 Hz
        twin.set_base_velocity(-0.3, 0.3)
        twin.step(50)
    x, y, yaw = twin.base_pose()
    b = ROBOT.base
    assert x < -0.3 and yaw == pytest.approx(b.slip_angular * 0.3 * 2.0, abs=0.08)  # the tracks slip in turns
    odom = twin.odom
    assert odom[2] == pytest.approx(0.3 * 2.0, abs=0.08)  # the encoders do not see the slip
    assert abs(odom[2] - yaw) > 0.05
    twin.step(int(1.0 / twin.dt))  # no command for 1 s: the motor controllers stop
    assert abs(twin.base_velocity()[0]) < 1e-6


def test_scripted_grasp_lifts_the_cube_and_current_rises_on_contact():
    twin = Twin(make_scene(1, n_objects=1))
    twin.set_gripper(GripperCommand("position", width_m=0.08))
    twin.step(250)
    twin.set_gripper(GripperCommand("velocity", velocity_m_s=-0.05, force_limit_n=15.0))
    twin.step(100)  # closing on nothing: only friction
    free_current = twin.gripper_state()[2]
    lifted = scripted_grasp(twin, "obj0_cube", force_n=15.0)
    width, _, current, force = twin.gripper_state()
    assert lifted > 0.06, f"cube lifted only {lifted:.3f} m"
    assert current > 3 * free_current and current == pytest.approx(15.0 / ROBOT.gripper.force_per_amp_n_a, abs=0.15)
    assert width < 2 * twin.spec.objects[0].half_size_m[0] + 0.01  # the fingers are on the cube
    assert not twin.crushed[0]


def test_the_fingers_go_to_a_position_no_faster_than_the_gripper_moves():
    """The position loop under the motor controller's velocity limit (the ODrive driver sets the
    gripper's top speed as vel_limit): opening from closed, the fingers go no faster than that
    and end where told. Without the limit an opening finger swung out at 1 m/s and crushed the egg
    beside it (bench/pick.py --moving)."""
    g = ROBOT.gripper
    twin = Twin(make_scene(1, n_objects=1))
    twin.set_gripper(GripperCommand("position", width_m=0.0))
    twin.step(int(1.5 / twin.dt))
    assert twin.gripper_state()[0] < 0.002
    twin.set_gripper(GripperCommand("position", width_m=0.08))
    rates = []
    for _ in range(int(1.5 / 0.01)):
        twin.step(int(0.01 / twin.dt))
        rates.append(twin.gripper_state()[1])
    assert max(rates) <= g.velocity_m_s * 1.05 and max(rates) > 0.8 * g.velocity_m_s, max(rates)
    assert twin.gripper_state()[0] == pytest.approx(0.08, abs=0.002)


def test_gripper_watchdog_holds_when_commands_stop():
    twin = Twin(make_scene(1, n_objects=1))
    twin.set_gripper(GripperCommand("position", width_m=0.08))
    twin.step(250)
    twin.set_gripper(GripperCommand("velocity", velocity_m_s=-0.05, force_limit_n=30.0))
    twin.step(int(0.4 / twin.dt))  # still commanded: closing
    closing_width = twin.gripper_state()[0]
    assert closing_width < 0.07
    twin.step(int(1.0 / twin.dt))  # no command for a second: the controller holds where it is
    width, velocity, _, force = twin.gripper_state()
    assert abs(velocity) < 1e-3 and abs(force) <= 5.0 and width > 0.0


def test_squeezing_past_the_crush_force_marks_it_crushed():
    spec = make_scene(1, n_objects=1)
    fragile = dataclasses.replace(spec, objects=(dataclasses.replace(spec.objects[0], crush_force_n=5.0),))
    twin = Twin(fragile)
    twin.step(250)
    scripted_grasp(twin, "obj0_cube", force_n=25.0)
    assert twin.crushed[0] and twin.peak_squeeze_n[0] > 5.0
    gentle = Twin(dataclasses.replace(spec, objects=(dataclasses.replace(spec.objects[0], crush_force_n=5.0),)))
    gentle.step(250)
    scripted_grasp(gentle, "obj0_cube", force_n=3.0)
    assert not gentle.crushed[0] and 0 < gentle.peak_squeeze_n[0] < 5.0


def test_a_press_is_the_robots_net_push_down_not_a_held_objects_tilted_pads():
    """``peak_press_n`` (what crushes an object a finger lands on): closed fingers pushed 1 cm into
    a cube's top press it hard; a cube held and tilted in the grip is pressed by neither pad (one
    pushes down, the other up, and friction carries its weight): the two cancel in the object."""
    held = Twin(make_scene(1, n_objects=1))
    held.step(250)
    assert scripted_grasp(held, "obj0_cube", force_n=28.0) > 0.06
    held.peak_press_n[0] = 0.0
    q = held.data.qpos[held._arm_qpos].copy()
    q[3] += 0.4  # the wrist pitched 23 degrees with the cube in the grip
    run_arm(held, q, 1.5)
    assert held.peak_squeeze_n[0] > 10.0 and held.peak_press_n[0] < 1.0, (held.peak_squeeze_n[0], held.peak_press_n[0])

    pushed = Twin(make_scene(1, n_objects=1))
    pushed.step(250)
    pos, _ = pushed.object_pose("obj0_cube")
    top = pos[2] + pushed.spec.objects[0].half_size_m[2]
    yaw = math.atan2(pos[1], pos[0] - ROBOT.base.arm_mount_xyz_m[0])

    def tips_at(z: float) -> np.ndarray:
        return top_down_ik(np.array([pos[0], pos[1], z + ROBOT.gripper.finger_length_m / 2]), [yaw, 0.7, 0.8, 1.6, 0.0])

    pushed.set_gripper(GripperCommand("position", width_m=0.0))
    run_arm(pushed, tips_at(top + 0.05), 2.0)
    assert pushed.peak_press_n[0] < 0.5
    run_arm(pushed, tips_at(top - 0.01), 1.5)
    assert pushed.peak_press_n[0] > 10.0


def test_exported_scene_file_loads_in_mujoco(tmp_path):
    import subprocess
    import sys

    import mujoco

    from tests.support.stack import ROOT

    path = tmp_path / "scene.xml"
    subprocess.run([sys.executable, "-m", "common.cli", "sim", "--export-scene", str(path), "--seed", "9"], cwd=ROOT, check=True, timeout=60)
    model = mujoco.MjModel.from_xml_path(str(path))
    assert model.body("obj0_cube").id > 0 and path.read_text() == build_mjcf(make_scene(9))


def ranges_at(ranges: np.ndarray, lidar: LidarCaster, angle_rad: float) -> float:
    """The median range of the beams around ``angle_rad`` (lidar frame)."""
    i = int(round((angle_rad - lidar.angle_min) / lidar.angle_increment))
    return float(np.nanmedian(ranges[i - 5: i + 6]))


def test_the_parked_crate_does_not_change_the_world_the_sensors_see():
    """Parked, the crate must not grow the model's extent (the renderer's near plane scales with
    it: the wrist camera would clip what is close) nor be seen by the lidar."""
    import re

    import mujoco

    from services.sim.scene import build_mjcf

    xml = build_mjcf(make_scene(0))
    without = mujoco.MjModel.from_xml_string(re.sub(r'    <body name="prop".*?</body>\n', "", xml, flags=re.S))
    twin = Twin(make_scene(0))
    assert twin.model.stat.extent == pytest.approx(without.stat.extent)
    lidar = LidarCaster(twin.model)
    before = lidar.scan(twin.model, twin.data, np.random.default_rng(0))
    twin.place_prop((0.0, 1.0))  # to the robot's left, in view of the lidar
    seen = lidar.scan(twin.model, twin.data, np.random.default_rng(0))
    twin.place_prop(None)
    again = lidar.scan(twin.model, twin.data, np.random.default_rng(0))
    assert (np.isfinite(seen) & (np.nan_to_num(before, nan=99.0) - seen > 0.1)).sum() > 20  # the crate is seen when placed
    assert np.allclose(np.nan_to_num(again, nan=-1), np.nan_to_num(before, nan=-1))
