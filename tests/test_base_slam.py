"""The base's map and SLAM without processes: grid geometry, map_server files (and their errors),
scan integration, scan matching, SLAM against the twin's ground truth while odometry drifts,
localization on a saved map, and the navigation goal's logic (the approach's stand pose, a lost
target, recoveries)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.schemas import LidarScan, NavigationGoal, Pose2D
from services.base.grid import UNKNOWN, GridGeometry, MapFileError, OccupancyMap
from services.base.navigation import MAX_DETOUR_M, STAND_SLACK_M, NavigationEnded, NavigationParams, NavigationRun
from services.base.planner import Costmap
from services.base.slam import LikelihoodField, Slam, SlamSettings, compose, inverse, match_scan, transform_points
from services.sim.scene import make_scene
from services.sim.sensors import LidarCaster
from services.sim.twin import Twin
from tests.support.rooms import room_obstacles


def test_cells_and_world_points_agree_and_poses_compose():
    g = GridGeometry(0.05, -1.0, -2.0, 40, 80)
    rows, cols = g.world_to_cell([-1.0, -0.976, 0.99], [-2.0, -1.951, 1.99])
    assert rows.tolist() == [0, 0, 79] and cols.tolist() == [0, 0, 39]
    x, y = g.cell_to_world(rows, cols)
    assert x.tolist() == pytest.approx([-0.975, -0.975, 0.975]) and y.tolist() == pytest.approx([-1.975, -1.975, 1.975])
    assert g.contains([0, 80, -1], [0, 0, 0]).tolist() == [True, False, False]
    a, b = np.array([1.0, 2.0, 0.5]), np.array([-0.3, 0.4, -1.2])
    assert compose(compose(a, b), inverse(b)) == pytest.approx(a)
    assert transform_points(a, np.array([[0.0, 0.0], [1.0, 0.0]]))[1] == pytest.approx([1 + math.cos(0.5), 2 + math.sin(0.5)])


def test_the_pose_history_gives_the_pose_at_a_stamp_the_yaw_the_short_way_round():
    from common.robot.pose_history import PoseHistory

    history = PoseHistory(keep=3)
    assert history.at(5) is None and history.latest() is None
    history.append(100, (0.0, 0.0, 3.1))
    history.append(200, (1.0, 2.0, -3.1))  # across +-pi: 0.083 rad of turn, not 6.2
    assert history.at(150) == pytest.approx([0.5, 1.0, 3.1 + (2 * math.pi - 6.2) / 2])
    assert history.at(50) == pytest.approx([0.0, 0.0, 3.1]) and history.at(999) == pytest.approx([1.0, 2.0, -3.1])
    history.append(150, (9.0, 9.0, 0.0))  # older than the newest: dropped, the order stands
    history.append(300, (2.0, 2.0, 0.0))
    history.append(400, (3.0, 2.0, 0.0))  # keeps 3: the first is gone
    assert len(history) == 3 and history.at(100) == pytest.approx([1.0, 2.0, -3.1])


def test_a_scan_frees_what_the_beams_cross_marks_what_they_hit_and_leaves_the_rest_unknown():
    m = OccupancyMap.empty(6.0, 0.05)
    angles = np.linspace(-0.3, 0.3, 61)
    wall = np.stack([np.full_like(angles, 2.0), 2.0 * np.tan(angles)], axis=1)  # a wall 2 m ahead
    m.integrate((0.0, 0.0), wall)
    cells = m.to_ros()
    g = m.geometry

    def at(x, y):
        r, c = g.world_to_cell(x, y)
        return int(cells[r, c])
    assert 0 <= at(1.0, 0.0) < 50 and at(2.0, 0.0) > 50 and at(2.6, 0.0) == UNKNOWN and at(1.0, 1.5) == UNKNOWN


def test_a_map_saved_as_pgm_and_yaml_loads_back_the_same(tmp_path):
    m = OccupancyMap.empty(4.0, 0.05, center_xy_m=(1.0, -0.5))
    angles = np.linspace(-math.pi, math.pi, 720, endpoint=False)
    ring = np.stack([1.5 * np.cos(angles) + 1.0, 1.5 * np.sin(angles) - 0.5], axis=1)
    for _ in range(5):  # seen often enough for the free cells to be saved as free (map_server's free_thresh)
        m.integrate((1.0, -0.5), ring)
    path = m.save(tmp_path / "ring")
    text = path.read_text()
    assert "image: ring.pgm" in text and "mode: trinary" in text and "origin: [-1, -2.5, 0.0]" in text
    back = OccupancyMap.load(path)
    assert back.geometry == m.geometry
    assert np.array_equal(back.occupied(), m.occupied()) and np.array_equal(back.unknown(), m.unknown())
    ros = m.to_ros()
    again = OccupancyMap.from_ros(m.geometry, ros).to_ros()
    assert np.array_equal(again == UNKNOWN, ros == UNKNOWN) and np.abs(again.astype(int) - ros).max() <= 1


@pytest.mark.parametrize("yaml_text, expected", [
    ("resolution: 0.05\norigin: [0, 0, 0]\n", "has no 'image'"),
    ("image: x.pgm\norigin: [0, 0, 0]\n", "has no 'resolution'"),
    ("image: x.pgm\nresolution: 0.05\norigin: [0, 0, 0.5]\n", "rotated origin"),
    ("image: x.pgm\nresolution: 7\norigin: [0, 0, 0]\n", "resolution 7"),
    ("image: x.pgm\nresolution: 0.05\norigin: [0, 0]\n", "origin must be"),
    ("image: missing.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n", "cannot be read"),
    ("- just\n- a list\n", "not a YAML mapping"),
])
def test_a_bad_map_file_is_refused_naming_what_is_wrong(tmp_path, yaml_text, expected):
    (tmp_path / "m.yaml").write_text(yaml_text)
    with pytest.raises(MapFileError, match=expected):
        OccupancyMap.load(tmp_path / "m.yaml")
    with pytest.raises(MapFileError, match="does not exist"):
        OccupancyMap.load(tmp_path / "nowhere.yaml")


def _room_field(sigma_m: float) -> tuple[LikelihoodField, np.ndarray]:
    g = GridGeometry(0.05, -3.0, -3.0, 120, 120)
    occupied = np.zeros(g.shape, bool)
    occupied[10, 10:110] = occupied[109, 10:110] = occupied[10:110, 10] = occupied[10:60, 109] = True  # an open-sided room
    occupied[60:110, 80] = True
    rows, cols = np.nonzero(occupied)
    return LikelihoodField(occupied, g, sigma_m), np.stack(g.cell_to_world(rows, cols), axis=1)


def test_a_scan_is_matched_back_onto_the_walls_from_a_wrong_guess():
    fine, walls = _room_field(0.05)
    coarse, _ = _room_field(0.15)
    truth = np.array([0.3, -0.2, 0.2])
    points = transform_points(inverse(truth), walls[::3])  # the walls as seen from the true pose
    pose, score = match_scan([coarse, fine], points, truth + (0.08, -0.06, 0.05))
    assert np.abs(pose[:2] - truth[:2]).max() < 0.01 and abs(pose[2] - truth[2]) < 0.005 and score > 0.9


def _scan(twin: Twin, lidar: LidarCaster, sequence: int) -> LidarScan:
    return LidarScan(stamp_ns=twin.time_ns, sequence=sequence, angle_min_rad=lidar.angle_min, angle_increment_rad=lidar.angle_increment,
                     range_min_m=lidar.spec.min_range_m, range_max_m=lidar.spec.max_range_m, scan_time_s=0.025,
                     ranges_m=lidar.scan(twin.model, twin.data, twin.rng))


def _drive(twin: Twin, lidar: LidarCaster, slam: Slam, plan) -> tuple[list[float], float]:
    errors, seq = [], 0
    for v, w, seconds in plan:
        end = twin.time_s + seconds
        while twin.time_s < end:
            twin.set_base_velocity(v, w)
            twin.step(12)  # 40 Hz scans
            seq += 1
            loc = slam.update(_scan(twin, lidar, seq), tuple(twin.odom))
            errors.append(math.dist(loc.pose[:2], twin.base_pose()[:2]))
    odom_error = math.dist(twin.odom[:2], twin.base_pose()[:2])
    return errors, odom_error


PLAN = [(-0.3, 0.0, 2.0), (0.0, 0.8, 2.0), (0.3, 0.0, 3.0), (0.0, -0.8, 2.0), (-0.3, 0.0, 1.5)]  # back, turn, on: clear of everything


def test_slam_stays_on_the_true_pose_while_odometry_drifts_and_its_map_has_the_walls():
    twin = Twin(make_scene(0))
    lidar = LidarCaster(twin.model)
    slam = Slam(OccupancyMap.empty(16.0, 0.05))
    slam.set_pose((0.0, 0.0, 0.0), tuple(twin.odom))
    errors, odom_error = _drive(twin, lidar, slam, PLAN)
    assert twin.collisions == 0
    assert odom_error > 0.15  # the tracks slip: odometry alone is lost by this much
    assert np.median(errors) < 0.015 and max(errors) < 0.03
    g, truth = room_obstacles(0)
    occupied = np.argwhere(slam.map.occupied())
    x, y = slam.map.geometry.cell_to_world(occupied[:, 0], occupied[:, 1])
    r, c = g.world_to_cell(x, y)
    import cv2

    near = cv2.dilate(truth.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    assert near[r, c].mean() > 0.95  # what it marks is where the room's walls and furniture are


def test_localization_on_a_saved_map_finds_the_pose_from_a_rough_initial_guess(tmp_path):
    twin = Twin(make_scene(1))
    lidar = LidarCaster(twin.model)
    mapping = Slam(OccupancyMap.empty(16.0, 0.05))
    mapping.set_pose((0.0, 0.0, 0.0), tuple(twin.odom))
    _drive(twin, lidar, mapping, PLAN[:2])
    path = mapping.map.save(tmp_path / "room")
    localizing = Slam(OccupancyMap.load(path), SlamSettings(mapping=False))
    truth = np.array(twin.base_pose())
    localizing.set_pose(truth + (0.06, -0.05, 0.04), tuple(twin.odom))  # where the operator clicked, roughly
    errors, _ = _drive(twin, lidar, localizing, [(0.2, 0.0, 1.0)])
    assert errors[-1] < 0.02
    assert localizing.map.version == 0  # localization does not write into the saved map


def _run(goal: NavigationGoal, target, clock, **params) -> NavigationRun:
    return NavigationRun(goal, NavigationParams(**params), target, clock=lambda: clock[0])


def test_the_approach_stands_off_the_target_facing_it_and_follows_it():
    clock = [0.0]
    seen = [(np.array([2.0, 1.0]), 0.0, False)]
    run = _run(NavigationGoal(mode="approach", track_id="t1", standoff_m=0.5), lambda: seen[0], clock)
    stand = run.goal_pose(np.array([0.0, 1.0, 0.3]))
    assert stand == pytest.approx([1.5, 1.0, 0.0])  # 0.5 m before the target, facing it
    for i in range(6):  # the target moves 20 cm: the stand pose follows (the median of the newest views)
        clock[0] += 0.1
        seen[0] = (np.array([2.0, 1.2 + 0.001 * i]), 0.0, False)
        stand = run.goal_pose(np.array([0.0, 1.0, 0.3]))
    heading = math.atan2(0.2, 2.0)
    assert stand[:2] == pytest.approx([2.0 - 0.5 * math.cos(heading), 1.2 - 0.5 * math.sin(heading)], abs=0.01)
    bearing = _run(NavigationGoal(mode="approach", track_id="t1", standoff_m=0.5, standoff_bearing_rad=0.3), lambda: seen[0], clock)
    stand = bearing.goal_pose(np.array([0.0, 1.2, 0.0]))
    assert stand[2] == pytest.approx(-0.3, abs=0.02)  # the target 0.3 rad to the left of straight ahead


def test_an_approach_stands_where_the_base_has_room_round_the_target():
    """The target near a table's far edge, the base behind the table: the line from the base
    would stand it on the table, so the stand pose goes round to where the footprint is free,
    facing the target, and stays on that line as the base drives."""
    g = GridGeometry(0.05, -2.0, -2.0, 80, 80)
    x, y = g.cell_to_world(*np.mgrid[0:80, 0:80])
    table = (x >= -0.6) & (x <= 0.1) & (y >= -0.4) & (y <= 0.4)
    costmap = Costmap(g, table)
    clock = [0.0]
    run = _run(NavigationGoal(mode="approach", track_id="t1", standoff_m=0.45), lambda: (np.array([0.0, 0.0]), 0.0, False), clock)
    behind = np.array([-1.5, 0.05, 0.0])
    assert run.goal_pose(behind)[:2] == pytest.approx([-0.45, 0.0], abs=0.02)  # without the costmap: on the table
    stand = run.goal_pose(behind, lambda: costmap)
    line = math.atan2(-stand[1], -stand[0])
    assert not costmap.pose_collides(stand[0] - 0.08 * math.cos(line), stand[1] - 0.08 * math.sin(line), stand[2])  # room, 8 cm back
    assert costmap.pose_collides(-0.45 - 0.08, 0.0, 0.0)  # which the line from behind has not
    near = _run(NavigationGoal(mode="approach", track_id="t1", standoff_m=0.35), lambda: (np.array([0.13, 0.0]), 0.0, False), clock)
    front = near.goal_pose(np.array([1.5, 0.0, math.pi]), lambda: costmap)  # its front 3 cm from the edge, in the next cell: the line stands
    assert front[:2] == pytest.approx([0.48, 0.0])
    assert math.hypot(*stand[:2]) == pytest.approx(0.45, abs=1e-6) and stand[0] > 0.0  # the table's free side
    assert abs(math.remainder(math.atan2(-stand[1], -stand[0]) - stand[2], 2 * math.pi)) < 1e-6  # facing the target
    assert run.goal_pose(np.array([-1.2, 0.7, 0.5]), lambda: costmap) == pytest.approx(stand)  # on the way round: the same line


def test_a_far_approach_takes_a_line_with_room_at_the_reach_it_must_come_to_next():
    """A target 10 cm in from a table's east edge, the base north of the table: the far view (0.75 m)
    has room on the line from the base, but from there the base could not come within the arm's
    reach (0.45 m: its front would be 29 cm into the table): with ``reach_m`` the line goes round to
    the east side, where both stands have room; where no line has room, the base stands where it
    stops nearest."""
    g = GridGeometry(0.05, -2.0, -2.0, 80, 80)
    x, y = g.cell_to_world(*np.mgrid[0:80, 0:80])
    table = Costmap(g, (x >= -0.6) & (x <= 0.1) & (y >= -0.4) & (y <= 0.4))
    target, clock, north = np.array([0.0, 0.0]), [0.0], np.array([0.0, 1.5, -1.0])
    lines = {}
    for reach in (None, 0.45):
        run = _run(NavigationGoal(mode="approach", track_id="t1", standoff_m=0.75, reach_m=reach), lambda: (target, 0.0, False), clock)
        stand = run.goal_pose(north, lambda: table)
        assert math.hypot(*stand[:2]) == pytest.approx(0.75, abs=1e-6)
        lines[reach] = line = math.atan2(-stand[1], -stand[0])
        assert run._short_of(target, line, 0.75, table, run.p.stand_padding_m) == 0.0
    assert lines[None] == pytest.approx(-math.pi / 2)  # the line from the base
    assert run._short_of(target, lines[None], 0.45, table, run.p.stand_padding_m) > 0.25  # ...from which it would stop 29 cm short of the reach
    assert abs(lines[0.45]) > math.radians(150)  # from the east
    assert run._short_of(target, lines[0.45], 0.45, table, run.p.stand_padding_m) <= STAND_SLACK_M
    inside = np.array([-0.25, 0.05])  # 35 cm in from the table's edges (a table in the middle): nowhere has room
    run = _run(NavigationGoal(mode="approach", track_id="t1", standoff_m=0.4), lambda: (inside, 0.0, False), clock)
    base = np.array([1.5, 0.6, math.pi])
    stand = run.goal_pose(base, lambda: table)
    line = math.atan2(inside[1] - stand[1], inside[0] - stand[0])
    heading = math.atan2(inside[1] - base[1], inside[0] - base[0])  # the lines tried: this one, and 10 deg steps round
    shorts = [run._short_of(inside, heading + math.radians(d), 0.4, table, run.p.stand_padding_m) for d in range(-180, 180, 10)]
    assert min(shorts) > STAND_SLACK_M and run._short_of(inside, line, 0.4, table, run.p.stand_padding_m) == min(shorts)


def test_a_near_approach_by_the_table_keeps_the_line_from_the_base():
    """The base by a table's near edge (its apron 10 cm before the base's front), the target on the
    table 20 degrees to the left and 4 cm beyond the standoff (pushed out of the arm's reach): a near
    goal stands on the line from the base and creeps up as far as the bare footprint goes (the arm's
    tilt makes up the rest); the stop margin that a goal from far keeps at its stands would send it
    round the table's corner for the few centimetres it keeps the base back. A line round the
    target keeps the margin, near or far: with the apron 5 cm nearer, where the bare footprint has
    no room on the line from the base either, the near goal goes round to a line whose stand has
    room with the margin (a line the bare footprint only just fits, off the base's heading, is one
    the base cannot turn onto without touching the table's edge)."""
    g = GridGeometry(0.05, -2.0, -2.0, 80, 80)
    x, y = g.cell_to_world(*np.mgrid[0:80, 0:80])
    table = Costmap(g, (x >= 0.41) & (x <= 0.85) & (y >= -0.3) & (y <= 0.43))
    target, clock, start = np.array([0.547, 0.214]), [0.0], np.array([0.0, 0.0, 0.0])
    direct = math.atan2(target[1], target[0])
    lines = {}
    for reach in (None, 0.3):
        run = _run(NavigationGoal(mode="approach", track_id="t1", standoff_m=0.49, reach_m=reach), lambda: (target, 0.0, False), clock)
        stand = run.goal_pose(start, lambda: table)
        lines[reach] = math.atan2(target[1] - stand[1], target[0] - stand[0])
        assert math.hypot(*(target - stand[:2])) == pytest.approx(0.49, abs=1e-6)
    assert lines[None] == pytest.approx(direct)  # the near goal: the line from the base
    assert abs(lines[0.3] - direct) > math.radians(20)  # the same stand kept by the stop margin: round the corner
    nearer = Costmap(g, (x >= 0.36) & (x <= 0.85) & (y >= -0.3) & (y <= 0.43))
    run = _run(NavigationGoal(mode="approach", track_id="t1", standoff_m=0.49), lambda: (target, 0.0, False), clock)
    stand = run.goal_pose(start, lambda: nearer)
    line = math.atan2(target[1] - stand[1], target[0] - stand[0])
    assert run._short_of(target, direct, 0.49, nearer, 0.0) > STAND_SLACK_M  # no room on the line from the base
    assert abs(line - direct) > math.radians(5)
    assert run._short_of(target, line, 0.49, nearer, run.p.stand_padding_m) <= STAND_SLACK_M


def test_the_time_budget_grows_with_a_way_round_by_a_bounded_detour():
    """The budget is given for the straight line; a plan round a wall adds the time of its extra
    length, up to ``MAX_DETOUR_M`` more: a goal still never runs for ever."""
    g = GridGeometry(0.05, -3.0, -3.0, 120, 120)
    x, y = g.cell_to_world(*np.mgrid[0:120, 0:120])
    for wall_to, capped in ((0.5, False), (1.5, True)):
        wall = Costmap(g, (np.abs(x) <= 0.05) & (y <= wall_to))  # between start and goal, open above
        clock = [0.0]
        run = _run(NavigationGoal(mode="pose", pose=Pose2D(x_m=1.0, y_m=0.0, yaw_rad=0.0)), None, clock)
        run.tick(np.array([-1.0, 0.0, 0.0]), (0.0, 0.0), lambda: wall, 0.05)
        assert run.path is not None and run.path.length_m > 2.5  # round the wall's end
        straight = run.p.time_budget_s + run.p.time_per_m_s * 2.0
        extra = min(run.path.length_m - 2.0, MAX_DETOUR_M) if not capped else MAX_DETOUR_M
        assert run._deadline == pytest.approx(straight + run.p.time_per_m_s * extra)
    assert run.path.length_m - 2.0 > MAX_DETOUR_M  # the long way round: capped


def test_a_lost_or_unseen_target_ends_the_approach_and_no_progress_ends_blocked():
    clock = [0.0]
    goal = NavigationGoal(mode="approach", track_id="t1", standoff_m=0.5)
    free = Costmap(GridGeometry(0.05, -2.0, -2.0, 80, 80), np.zeros((80, 80), bool))
    seen = [(np.array([2.0, 0.0]), 0.0, False)]
    lost = _run(goal, lambda: seen[0], clock, track_stale_s=1.0, lost_wait_s=1.0)
    assert lost.tick(np.zeros(3), (0.0, 0.0), lambda: free, 0.05).linear_m_s > 0.0  # seen: it drives
    seen[0] = (np.array([2.0, 0.0]), 0.2, True)  # the tracker lost it: the base stands while it searches
    for _ in range(19):
        clock[0] += 0.05
        tick = lost.tick(np.zeros(3), (0.0, 0.0), lambda: free, 0.05)
        assert (tick.linear_m_s, tick.angular_rad_s, tick.phase) == (0.0, 0.0, "planning")
    seen[0] = (np.array([2.0, 0.1]), 0.0, False)  # found again within the second: on its way
    clock[0] += 0.05
    assert lost.tick(np.zeros(3), (0.0, 0.0), lambda: free, 0.05).linear_m_s > 0.0
    clock[0] += 0.8  # no fresh view for a while (the tracker misses, it has not yet said lost): still driving
    assert lost.tick(np.zeros(3), (0.0, 0.0), lambda: free, 0.05).linear_m_s > 0.0
    seen[0] = (np.array([2.0, 0.1]), 0.2, True)  # then lost: the search gets its second, with the base standing
    assert lost.tick(np.zeros(3), (0.0, 0.0), lambda: free, 0.05).linear_m_s == 0.0
    clock[0] += 0.9
    assert lost.tick(np.zeros(3), (0.0, 0.0), lambda: free, 0.05).linear_m_s == 0.0
    clock[0] += 0.2  # not found for over a second: the goal ends
    with pytest.raises(NavigationEnded) as end:
        lost.tick(np.zeros(3), (0.0, 0.0), lambda: free, 0.05)
    assert end.value.outcome == "lost_target" and "lost t1" in end.value.reason
    clock[0] = 0.0
    never = _run(goal, lambda: None, clock, track_stale_s=1.0)
    never.goal_pose(np.zeros(3))
    clock[0] = 1.5
    with pytest.raises(NavigationEnded, match="no fresh view of t1"):
        never.goal_pose(np.zeros(3))

    # a pose goal behind a closed wall: plans fail, three recoveries (replan, back off, turn), then blocked
    g = GridGeometry(0.05, -2.0, -2.0, 80, 80)
    occupied = np.zeros(g.shape, bool)
    occupied[:, 50] = True
    costmap = Costmap(g, occupied)
    clock[0] = 0.0
    run = _run(NavigationGoal(mode="pose", pose=Pose2D(x_m=1.5, y_m=0.0, yaw_rad=0.0)), None, clock, backoff_s=0.2, turn_s=0.2)
    phases = []
    with pytest.raises(NavigationEnded) as end:
        for _ in range(200):
            tick = run.tick(np.zeros(3), (0.0, 0.0), lambda: costmap, 0.05)
            phases.append((tick.phase, tick.linear_m_s < 0, tick.angular_rad_s != 0))
            clock[0] += 0.05
    assert end.value.outcome == "blocked" and run.recoveries == 3
    assert ("recovering", True, False) in phases and ("recovering", False, True) in phases  # it backed off and turned


def test_a_slow_turn_in_place_is_progress_and_a_base_that_does_not_turn_is_not():
    """Turning to the goal's heading by a wall (the collision monitor lets it turn at a fraction
    of the asked rate) moves the base nowhere, but closes the angle: no recovery while it does;
    the same turn with the base not turning starts one after ``progress_timeout_s``."""
    free = Costmap(GridGeometry(0.05, -2.0, -2.0, 80, 80), np.zeros((80, 80), bool))

    def ticks(turn_rad_s: float) -> list[str]:
        clock = [0.0]
        run = _run(NavigationGoal(mode="pose", pose=Pose2D(x_m=0.0, y_m=0.0, yaw_rad=3.0)), None, clock, progress_timeout_s=2.0)
        pose, phases = np.zeros(3), []
        for _ in range(300):  # 15 s: at 0.2 rad/s, the turn of 3 rad takes all of it
            tick = run.tick(pose.copy(), (0.0, turn_rad_s), lambda: free, 0.05)
            phases.append(tick.phase)
            pose[2] += turn_rad_s * 0.05
            clock[0] += 0.05
        return phases

    assert "recovering" not in ticks(0.2)
    stuck = ticks(0.0)
    assert "recovering" in stuck and stuck.index("recovering") == pytest.approx(2.0 / 0.05, abs=3)


def test_an_approach_held_short_on_its_last_straight_ends_blocked_without_recoveries():
    """The collision monitor holds the base a few centimetres from a table's edge, short of the
    stand pose: backing off and creeping up again ends where it stopped, so the approach ends
    ``blocked`` after ``progress_timeout_s``, saying how far short, with no recovery tried."""
    clock = [0.0]
    free = Costmap(GridGeometry(0.05, -2.0, -2.0, 80, 80), np.zeros((80, 80), bool))
    run = _run(NavigationGoal(mode="approach", track_id="t1", standoff_m=0.68), lambda: (np.array([0.8, 0.0]), 0.0, False), clock,
               progress_timeout_s=2.0)
    phases = []
    with pytest.raises(NavigationEnded) as end:
        for _ in range(200):  # the base stays where it is: 0.12 m short of the stand pose, facing the target
            phases.append(run.tick(np.zeros(3), (0.0, 0.0), lambda: free, 0.05).phase)
            clock[0] += 0.05
    assert end.value.outcome == "blocked" and "0.12 m short" in end.value.reason
    assert "recovering" not in phases and run.recoveries == 0
    assert len(phases) == pytest.approx(2.0 / 0.05, abs=3)

    def held(pose, standoff_m: float = 0.5) -> tuple[list[str], NavigationEnded | None]:
        clock[0] = 0.0
        run = _run(NavigationGoal(mode="approach", track_id="t1", standoff_m=standoff_m), lambda: (np.array([0.8, 0.0]), 0.0, False), clock,
                   progress_timeout_s=2.0, track_stale_s=100.0, lost_wait_s=100.0)
        phases = []
        try:
            for _ in range(80):
                phases.append(run.tick(np.array(pose), (0.0, 0.0), lambda: free, 0.05).phase)
                clock[0] += 0.05
        except NavigationEnded as exc:
            return phases, exc
        return phases, None

    # at the stand pose, 0.5 rad off its heading, the turn held: as near as it gets, the arm turns the rest
    phases, end = held([0.3, 0.0, 0.5])
    assert end is not None and end.outcome == "blocked" and "at the stand pose" in end.reason and "recovering" not in phases
    # 3 cm short of it, turned 1.2 rad away (turning in place to face the last 3 cm), held: the same
    phases, end = held([0.27, 0.0, 1.2])
    assert end is not None and end.outcome == "blocked" and "at the stand pose (0.03 m)" in end.reason and "recovering" not in phases
    # on the way, facing away from the target, the turn held (its corners by a table): it backs off to turn
    phases, end = held([0.0, 0.0, 2.0])
    assert end is None and "recovering" in phases
    # held 0.25 m short: farther than ``held_near_m``, something on the way (a table's corner), not the edge it stands at: recoveries
    phases, end = held([0.0, 0.0, 0.0], standoff_m=0.55)
    assert end is None and "recovering" in phases


def test_an_approach_round_a_corner_plans_instead_of_driving_the_straight_line_through_it():
    """Within ``direct_m`` of the stand pose the base drives the straight line, unless the
    footprint would meet something on it (a post by the way, a table's corner): then it plans."""
    g = GridGeometry(0.05, -2.0, -2.0, 80, 80)
    x, y = g.cell_to_world(*np.mgrid[0:80, 0:80])
    post = Costmap(g, (x >= 0.15) & (x <= 0.25) & (y >= 0.4) & (y <= 0.5))
    clock = [0.0]
    run = _run(NavigationGoal(mode="approach", track_id="t1", standoff_m=0.3), lambda: (np.array([0.6, 0.6]), 0.0, False), clock,
               direct_m=0.7)  # the stand goes 10 deg round (its footprint 3 cm off the post): 0.61 m off
    start = np.array([0.0, 0.0, math.pi / 4])
    run.tick(start, (0.0, 0.0), lambda: post, 0.05)
    stand, path = run.stand, run.path
    assert stand is not None and path is not None
    straight = math.hypot(stand[0], stand[1])
    assert straight < run.p.direct_m and not run._line_free(start, stand, lambda: post)  # near, but the line meets the post
    assert len(path) > 2 and path.length_m > straight + 0.05  # a plan round it, not the two-point line
    assert not post.lethal_at(path.points_xy_m[:, 0], path.points_xy_m[:, 1]).any()
