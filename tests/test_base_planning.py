"""The base's footprint, costmap, A* planner, Regulated Pure Pursuit and collision monitor, on
hand-built grids and a unicycle integrator (pure logic: no bus, no twin)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from common.errors import ConfigError, MobigraspError
from common.robot import ROBOT
from services.base.collision import CollisionMonitor, CollisionMonitorParams, Gate
from services.base.controller import CollisionAheadError, ControllerInputError, RegulatedPurePursuit, simulate_collision, wrap_angle
from services.base.footprint import circumscribed_radius_m, footprint_collides, footprint_in_world, footprint_polygon, inscribed_radius_m, points_in_footprint
from services.base.grid import GridGeometry, OccupancyMap
from services.base.planner import LETHAL, Costmap, CostmapParams, GoalBlockedError, NoPathError, Path, PlanningError, StartBlockedError, plan_path

RES = 0.05
HALF_L, HALF_W = ROBOT.base.length_m / 2, ROBOT.base.width_m / 2


def grid(size_m: float = 10.0) -> GridGeometry:
    n = int(round(size_m / RES))
    return GridGeometry(RES, 0.0, 0.0, n, n)


def fill(occupied: np.ndarray, g: GridGeometry, x0: float, x1: float, y0: float, y1: float, value: bool = True) -> None:
    """Mark the cells whose centres lie in [x0, x1) x [y0, y1) (m)."""
    xs, ys = g.cell_to_world(np.arange(g.height)[:, None], np.arange(g.width)[None, :])
    occupied[(xs >= x0) & (xs < x1) & (ys >= y0) & (ys < y1)] = value


def l_room(wall_closed: bool = False) -> tuple[GridGeometry, np.ndarray]:
    """An L-shaped room (bottom arm x 0.5..9.5, y 0.5..3.5; left arm x 0.5..3.5, y 0.5..9.5), with a
    wall across the left arm at y 6.0..6.1 from x 0.5 to 2.3: a 1.2 m gap on the right, unless closed."""
    g = grid(10.0)
    occupied = np.ones(g.shape, bool)
    fill(occupied, g, 0.5, 9.5, 0.5, 3.5, False)
    fill(occupied, g, 0.5, 3.5, 0.5, 9.5, False)
    fill(occupied, g, 0.5, 3.5 if wall_closed else 2.3, 6.0, 6.1)
    return g, occupied


def exact_clearance_m(points_xy: np.ndarray, g: GridGeometry, occupied: np.ndarray) -> np.ndarray:
    """Distance from each point to the nearest occupied cell's square (only border cells matter)."""
    border = occupied & (cv2.dilate((~occupied).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0)
    cx, cy = g.cell_to_world(*np.nonzero(border))
    dx = np.maximum(np.abs(points_xy[:, 0:1] - cx[None]) - RES / 2, 0.0)
    dy = np.maximum(np.abs(points_xy[:, 1:2] - cy[None]) - RES / 2, 0.0)
    return np.hypot(dx, dy).min(axis=1)


# ------------------------------------------------------------------------------------ footprint
def test_footprint_geometry():
    corners = footprint_polygon()
    assert corners.shape == (4, 2)
    np.testing.assert_allclose(np.abs(corners), [[HALF_L, HALF_W]] * 4)
    np.testing.assert_allclose(np.abs(footprint_polygon(0.1)), [[HALF_L + 0.1, HALF_W + 0.1]] * 4)
    assert inscribed_radius_m() == pytest.approx(0.23)
    assert circumscribed_radius_m() == pytest.approx(math.hypot(0.31, 0.23))
    assert circumscribed_radius_m(0.05) == pytest.approx(math.hypot(0.36, 0.28))
    pts = np.array([[0.0, 0.0], [0.30, 0.22], [0.32, 0.0], [0.0, -0.24], [-0.31, 0.23], [np.nan, 0.0]])
    assert points_in_footprint(pts).tolist() == [True, True, False, False, True, False]
    assert points_in_footprint(pts, padding_m=0.02).tolist() == [True, True, True, True, True, False]
    with pytest.raises(ConfigError):
        footprint_polygon(-0.5)


def test_footprint_collides_follows_the_pose():
    point = np.array([[1.3, 0.0]])
    assert footprint_collides(point, (1.0, 0.0, 0.0))
    assert not footprint_collides(point, (1.0, 0.0, math.pi / 2))  # now its side faces the point: 0.23 m
    corners = footprint_in_world((2.0, 1.0, math.pi / 2))
    np.testing.assert_allclose(corners.min(axis=0), [2.0 - HALF_W, 1.0 - HALF_L])


# -------------------------------------------------------------------------------------- costmap
def test_costmap_inflation_distances_and_costs():
    g = grid(4.0)
    occupied = np.zeros(g.shape, bool)
    fill(occupied, g, 2.0, 2.05, 0.0, 4.0)  # a wall whose face is at x = 2.05
    costmap = Costmap(g, occupied)
    xs = 2.05 + np.array([0.025, 0.125, 0.225, 0.275, 0.475, 0.775, 0.825])  # cell centres right of it
    np.testing.assert_allclose(costmap.distance_to_obstacle_m(xs, np.full(xs.shape, 2.0)),
                               xs - 2.05, atol=1e-5)
    assert costmap.lethal_radius_m == pytest.approx(inscribed_radius_m() + 0.03)
    free = costmap.is_free(xs, np.full(xs.shape, 2.0))
    assert free.tolist() == [False, False, False, True, True, True, True]
    cost = costmap.cost_at(xs, np.full(xs.shape, 2.0))
    assert cost[:3].tolist() == [LETHAL] * 3
    assert cost[3] == pytest.approx(0.99 * math.exp(-5.0 * (0.275 - 0.26)), rel=1e-4)
    assert cost[3] > cost[4] > cost[5] > 0.0 and cost[6] == 0.0  # decays, 0 past the 0.8 m radius
    assert costmap.cost_at(-1.0, 2.0) == LETHAL and costmap.distance_to_obstacle_m(5.0, 2.0) == 0.0


def test_costmap_points_unknown_and_map():
    g = grid(4.0)
    unknown = np.zeros(g.shape, bool)
    fill(unknown, g, 0.0, 1.0, 0.0, 4.0)
    costmap = Costmap(g, np.zeros(g.shape, bool), unknown, obstacle_points_xy_world=np.array([[3.0, 3.0], [9.0, 9.0]]))
    assert not costmap.is_free(3.0, 3.0) and costmap.distance_to_obstacle_m(3.0, 3.0) == 0.0
    assert costmap.distance_to_obstacle_m(3.0 + 0.525, 3.025) == pytest.approx(0.475, abs=1e-5)  # face at 3.05
    assert costmap.cost_at(0.5, 0.5) == pytest.approx(0.25) and costmap.is_free(0.5, 0.5)
    strict = Costmap(g, np.zeros(g.shape, bool), unknown, params=CostmapParams(unknown_cost=1.0))
    assert not strict.is_free(0.5, 0.5) and strict.pose_collides(1.2, 2.0, 0.0) and not strict.pose_collides(1.5, 2.0, 0.0)
    empty = Costmap(g, np.zeros(g.shape, bool))
    assert empty.distance_to_obstacle_m(2.0, 2.0) == math.inf and empty.cost_at(2.0, 2.0) == 0.0
    occupancy = OccupancyMap(g)
    occupancy.log_odds[40, 10] = OccupancyMap.L_MAX
    occupancy.log_odds[40, 30] = OccupancyMap.L_MIN
    from_map = Costmap.from_map(occupancy)
    assert not from_map.is_free(0.525, 2.025) and from_map.cost_at(1.525, 2.025) == 0.0
    assert from_map.cost_at(3.5, 3.5) == pytest.approx(0.25)  # never observed: unknown
    with pytest.raises(MobigraspError):
        Costmap(g, np.zeros((3, 3), bool))
    with pytest.raises(ConfigError):
        CostmapParams(unknown_cost=2.0)


def test_pose_collides_with_the_true_rectangle():
    g = grid(4.0)
    occupied = np.zeros(g.shape, bool)
    fill(occupied, g, 2.0, 3.0, 0.0, 4.0)  # a table whose edge is at x = 2.0
    costmap = Costmap(g, occupied)
    five_cm_off = (2.0 - 0.05 - HALF_L, 2.0)
    one_cm_in = (2.0 + 0.01 - HALF_L, 2.0)
    assert not costmap.pose_collides(*five_cm_off, 0.0)
    assert costmap.distance_to_obstacle_m(*five_cm_off) < circumscribed_radius_m()  # the circle cannot tell
    assert costmap.pose_collides(*one_cm_in, 0.0)
    assert not costmap.pose_collides(2.0 - 0.3, 2.0, math.pi / 2)  # side on: 0.23 m half width fits in 0.3 m
    assert costmap.pose_collides(2.0 - 0.3, 2.0, 0.0)  # facing it: the front is 1 cm into the table
    assert costmap.is_free(2.0 - 0.3, 2.0)  # ...though the inscribed circle says free
    assert not costmap.pose_collides(2.0 - 0.36, 2.0, math.radians(10))  # turned 10 deg: front corner 0.35 m
    assert costmap.pose_collides(2.0 - 0.36, 2.0, math.radians(30))  # turned 30 deg: corner 0.38 m reaches it
    assert costmap.pose_collides(0.1, 2.0, 0.0)  # off the grid


# ------------------------------------------------------------------------------------------ A*
def test_astar_goes_through_the_gap_of_an_l_shaped_room():
    g, occupied = l_room()
    costmap = Costmap(g, occupied)
    start, goal = (8.5, 2.0), (1.0, 8.5)
    path = plan_path(costmap, start, goal)
    np.testing.assert_allclose(path.points_xy_m[0], start)
    np.testing.assert_allclose(path.points_xy_m[-1], goal)
    steps = np.hypot(*np.diff(path.points_xy_m, axis=0).T)
    assert steps.max() <= 0.05 + 1e-9 and steps.min() > 0.03
    assert np.all(exact_clearance_m(path.points_xy_m, g, occupied) >= inscribed_radius_m())
    crossing = path.points_xy_m[np.argmin(np.abs(path.points_xy_m[:, 1] - 6.05))]
    assert 2.3 + inscribed_radius_m() < crossing[0] < 3.5 - inscribed_radius_m()
    # lower bound by hand: the taut string from the start round the L's inner corner (3.5, 3.5) and
    # the wall's end (2.3, 6.0)-(2.3, 6.1) to the goal; the robot's true shortest path is a little longer
    string = np.array([start, (3.5, 3.5), (2.3, 6.0), (2.3, 6.1), goal])
    taut_m = float(np.hypot(*np.diff(string, axis=0).T).sum())
    assert taut_m <= path.length_m <= 1.10 * taut_m
    assert path.length_m == pytest.approx(path.arc_length_m[-1])


def test_astar_refuses_a_closed_wall():
    g, occupied = l_room(wall_closed=True)
    with pytest.raises(NoPathError, match=r"\(8\.500, 2\.000\) m"):
        plan_path(Costmap(g, occupied), (8.5, 2.0), (1.0, 8.5))
    assert issubclass(NoPathError, PlanningError) and issubclass(PlanningError, MobigraspError)
    assert issubclass(PlanningError, RuntimeError)


def test_start_too_close_escapes_to_the_nearest_free_cell():
    g, occupied = l_room()
    costmap = Costmap(g, occupied)
    start = (0.6, 2.0)  # 0.1 m from the left wall: lethal for the centre
    assert not costmap.is_free(*start)
    path = plan_path(costmap, start, (8.5, 2.0))
    np.testing.assert_allclose(path.points_xy_m[0], start)
    free = costmap.is_free(path.points_xy_m[:, 0], path.points_xy_m[:, 1])
    first_free = int(np.argmax(free))
    assert free[first_free:].all() and path.points_xy_m[first_free, 0] - 0.5 < 0.35
    with pytest.raises(StartBlockedError, match=r"\(5\.000, 5\.000\) m"):
        plan_path(costmap, (5.0, 5.0), (8.5, 2.0))  # deep inside the wall block
    with pytest.raises(StartBlockedError, match="off the map"):
        plan_path(costmap, (-1.0, 2.0), (8.5, 2.0))


def test_goal_blocked_is_refused_or_moved_within_tolerance():
    g, occupied = l_room()
    costmap = Costmap(g, occupied)
    goal = (9.4, 2.0)  # 0.1 m from the end wall
    with pytest.raises(GoalBlockedError, match=r"\(9\.400, 2\.000\) m"):
        plan_path(costmap, (2.0, 2.0), goal)
    path = plan_path(costmap, (2.0, 2.0), goal, goal_tolerance_m=0.3)
    end = path.points_xy_m[-1]
    assert math.hypot(end[0] - goal[0], end[1] - goal[1]) <= 0.3 and costmap.is_free(*end)
    with pytest.raises(GoalBlockedError):
        plan_path(costmap, (2.0, 2.0), (6.0, 6.0), goal_tolerance_m=0.3)


def test_path_helpers():
    path = Path(np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]), goal_yaw_rad=math.pi)
    assert path.length_m == pytest.approx(3.0) and path.goal_xy_m == (0.0, 1.0)
    np.testing.assert_allclose(path.point_at_arc_length(1.5), [1.0, 0.5])
    np.testing.assert_allclose(path.point_at_arc_length(10.0), [0.0, 1.0])
    assert path.project(0.5, 0.9, start_index=0) == (2, pytest.approx(2.5))  # the top leg, not the bottom one
    assert path.project(0.5, 0.4, start_index=0, search_ahead_m=1.0) == (0, pytest.approx(0.5))
    assert path.nearest_index_ahead(0.1, 0.9, start_index=1) == 3
    assert path.remaining_length_m(2.5) == pytest.approx(0.5)
    with pytest.raises(MobigraspError):
        Path(np.zeros((0, 2)))


# ----------------------------------------------------------------------------------- controller
def drive(controller: RegulatedPurePursuit, path: Path, pose, costmap=None, dt: float = 0.05, max_steps: int = 1500):
    """Closed loop with a unicycle whose speeds follow the command within the base's accel limits.
    Returns the poses and the commands."""
    base = ROBOT.base
    x, y, yaw = pose
    v = w = 0.0
    poses, commands = [(x, y, yaw)], []
    for _ in range(max_steps):
        out = controller.compute((x, y, yaw), (v, w), path, costmap, dt)
        commands.append(out)
        if out.status == "arrived":
            break
        v += float(np.clip(out.linear_m_s - v, -base.max_linear_accel_m_s2 * dt, base.max_linear_accel_m_s2 * dt))
        w += float(np.clip(out.angular_rad_s - w, -base.max_angular_accel_rad_s2 * dt, base.max_angular_accel_rad_s2 * dt))
        x, y, yaw = x + v * math.cos(yaw) * dt, y + v * math.sin(yaw) * dt, wrap_angle(yaw + w * dt)
        poses.append((x, y, yaw))
    return np.array(poses), commands


def assert_within_limits(commands, dt: float = 0.05) -> None:
    base = ROBOT.base
    v = np.array([0.0] + [c.linear_m_s for c in commands])
    w = np.array([0.0] + [c.angular_rad_s for c in commands])
    assert np.abs(v).max() <= base.max_linear_m_s + 1e-9 and np.abs(w).max() <= base.max_angular_rad_s + 1e-9
    assert np.abs(np.diff(v)).max() <= base.max_linear_accel_m_s2 * dt + 1e-9
    assert np.abs(np.diff(w)).max() <= base.max_angular_accel_rad_s2 * dt + 1e-9


def test_pure_pursuit_follows_an_s_curve_to_the_goal():
    xs = np.linspace(0.0, 6.0, 121)
    path = Path(np.stack([xs, 0.6 * np.sin(2 * math.pi * xs / 6.0)], axis=1))
    poses, commands = drive(RegulatedPurePursuit(), path, (0.0, 0.0, 0.0))
    assert commands[-1].status == "arrived"
    assert math.hypot(poses[-1, 0] - 6.0, poses[-1, 1]) <= 0.05
    assert_within_limits(commands)
    cross_track = [math.hypot(*(path.point_at_arc_length(path.project(px, py)[1]) - (px, py))) for px, py, _ in poses]
    assert max(cross_track) < 0.15
    assert max(c.linear_m_s for c in commands) > 0.4  # it did not crawl
    assert {c.status for c in commands} <= {"driving", "aligning", "arrived"}


def test_pure_pursuit_turns_in_place_for_a_goal_behind():
    path = Path(np.array([[0.0, 0.0], [-2.0, 0.0]]))
    poses, commands = drive(RegulatedPurePursuit(), path, (0.0, 0.0, 0.0))
    assert commands[0].status == "rotating"
    rotating = [i for i, c in enumerate(commands) if c.status == "rotating"]
    assert all(abs(commands[i].linear_m_s) < 1e-9 for i in rotating)
    assert np.hypot(*poses[rotating[-1]][:2]) < 0.02  # turned on the spot
    assert commands[-1].status == "arrived" and math.hypot(poses[-1, 0] + 2.0, poses[-1, 1]) <= 0.05
    assert_within_limits(commands)


def test_pure_pursuit_aligns_the_final_yaw():
    path = Path(np.array([[0.0, 0.0], [2.0, 0.0]]), goal_yaw_rad=math.pi / 2)
    poses, commands = drive(RegulatedPurePursuit(), path, (0.0, 0.05, 0.0))
    statuses = [c.status for c in commands]
    assert "aligning" in statuses and statuses[-1] == "arrived"
    assert abs(wrap_angle(poses[-1, 2] - math.pi / 2)) <= 0.05
    assert math.hypot(poses[-1, 0] - 2.0, poses[-1, 1]) <= 0.06  # the turn itself moves it a little
    assert_within_limits(commands)


def test_pure_pursuit_regulates_speed_for_curvature_and_obstacles():
    straight = Path(np.array([[0.0, 0.0], [5.0, 0.0]]))
    tight = Path(np.array([[0.0, 0.0], [0.3, 0.0], [0.3, 3.0]]))
    g = grid(6.0)
    occupied = np.zeros(g.shape, bool)
    fill(occupied, g, 0.0, 6.0, 0.0, 2.7)  # a wall whose face is 0.3 m below the path at y = 3.0
    near_wall = Path(np.array([[1.0, 3.0], [5.0, 3.0]]))
    speeds = {}
    for name, path, pose, costmap in (("straight", straight, (0.0, 0.0, 0.0), None), ("tight", tight, (0.0, 0.0, 0.0), None),
                                      ("near_wall", near_wall, (1.0, 3.0, 0.0), Costmap(g, occupied))):
        controller = RegulatedPurePursuit()
        controller.reset(linear_m_s=0.5)
        speeds[name] = controller.compute(pose, (0.5, 0.0), path, costmap, 0.05).linear_m_s
    assert speeds["straight"] == pytest.approx(0.5)
    assert speeds["tight"] < 0.47 and speeds["near_wall"] < 0.47  # as low as one control period allows
    with pytest.raises(ControllerInputError):
        RegulatedPurePursuit().compute((0.0, 0.0, 0.0), (0.0, 0.0), straight, None, 0.0)


def test_simulate_collision_and_the_controller_check():
    ahead = np.array([[1.0, 0.0]])
    assert simulate_collision((0.0, 0.0, 0.0), 0.5, 0.0, 2.0, ahead) == pytest.approx((1.0 - HALF_L) / 0.5, abs=0.05)
    assert simulate_collision((0.0, 0.0, 0.0), -0.5, 0.0, 2.0, ahead) == math.inf
    assert simulate_collision((0.0, 0.0, 0.0), 0.5, 0.0, 1.0, ahead) == math.inf  # beyond the horizon
    beside = np.array([[0.0, 0.3]])  # outside the footprint, inside the circle its corners sweep
    t_turn = simulate_collision((0.0, 0.0, 0.0), 0.0, 1.0, 3.0, beside)
    assert 0.0 < t_turn < math.pi / 2
    g = grid(4.0)
    occupied = np.zeros(g.shape, bool)
    fill(occupied, g, 2.0, 3.0, 0.0, 4.0)
    costmap = Costmap(g, occupied)
    assert simulate_collision((1.0, 2.0, 0.0), 0.5, 0.0, 2.0, costmap) == pytest.approx((1.0 - HALF_L) / 0.5, abs=0.05)
    into_table = Path(np.array([[1.3, 2.0], [3.0, 2.0]]))
    controller = RegulatedPurePursuit()
    controller.reset(linear_m_s=0.5)
    with pytest.raises(CollisionAheadError, match="touches an obstacle"):
        controller.compute((1.3, 2.0, 0.0), (0.5, 0.0), into_table, costmap, 0.05)


# ---------------------------------------------------------------------------- collision monitor
S = 1_000_000_000  # ns per s


def monitor_with(points, stamp_ns: int = 10 * S) -> CollisionMonitor:
    monitor = CollisionMonitor()
    monitor.update_scan(np.asarray(points, dtype=float), stamp_ns)
    return monitor


def test_monitor_stops_without_a_fresh_scan():
    assert CollisionMonitor().gate(0.3, 0.0, 10 * S) == Gate(0.0, 0.0, "stop", "no scan")
    monitor = monitor_with([[5.0, 0.0]])
    assert monitor.gate(0.3, 0.0, 10 * S + S // 10).action == "pass"
    stale = monitor.gate(0.3, 0.0, 10 * S + S // 2)
    assert (stale.action, stale.linear_m_s, stale.angular_rad_s) == ("stop", 0.0, 0.0)
    assert stale.reason.startswith("stale scan")


def test_monitor_stops_for_an_obstacle_appearing_close_ahead():
    monitor = monitor_with([[5.0, 0.0]])
    assert monitor.gate(0.5, 0.0, 10 * S) == Gate(0.5, 0.0, "pass", "clear")
    monitor.update_scan(np.array([[HALF_L + 0.10, 0.0], [-3.0, 1.0]]), 10 * S + S // 20)
    gate = monitor.gate(0.5, 0.0, 10 * S + S // 20)
    assert (gate.action, gate.linear_m_s, gate.angular_rad_s) == ("stop", 0.0, 0.0) and "approach" in gate.reason
    # from standstill it may creep on, slowly enough to keep a second before contact
    creep = monitor_with([[HALF_L + 0.10, 0.0]]).gate(0.5, 0.0, 10 * S)
    assert creep.action == "slow" and 0.0 < creep.linear_m_s <= 0.10 - 0.03 + 1e-9
    stop_zone = monitor_with([[HALF_L + 0.02, 0.1]]).gate(0.1, 0.0, 10 * S)
    assert stop_zone.action == "stop" and stop_zone.reason.startswith("stop zone")


def test_monitor_slows_in_the_slow_zone():
    gate = monitor_with([[HALF_L + 0.25, 0.0]]).gate(0.2, 0.1, 10 * S)
    assert gate.action == "slow" and gate.reason == "slow-down zone"
    assert (gate.linear_m_s, gate.angular_rad_s) == (pytest.approx(0.1), pytest.approx(0.05))  # to the 10 cm/s creep, not 0.4 of it
    beside = monitor_with([[0.1, HALF_W + 0.2]]).gate(0.3, 0.0, 10 * S)
    assert beside.action == "slow" and beside.linear_m_s == pytest.approx(0.12)  # 0.4 of it
    assert monitor_with([[5.0, 0.0]]).gate(-0.5, 0.0, 10 * S).linear_m_s == pytest.approx(-0.2)  # blind rear
    creep = monitor_with([[HALF_L + 0.25, 0.0]]).gate(0.15, 0.0, 10 * S)  # a creep is slowed to 10 cm/s, no lower
    assert creep.action == "slow" and creep.linear_m_s == pytest.approx(0.1)
    assert monitor_with([[HALF_L + 0.25, 0.0]]).gate(0.08, 0.0, 10 * S) == Gate(0.08, 0.0, "pass", "clear")


def test_monitor_lets_the_base_back_away_from_what_is_in_front():
    monitor = monitor_with([[HALF_L + 0.02, 0.0], [HALF_L + 0.02, 0.15]])
    assert monitor.gate(0.2, 0.0, 10 * S).action == "stop"
    assert monitor.gate(-0.15, 0.0, 10 * S) == Gate(-0.15, 0.0, "pass", "clear")
    behind = monitor_with([[-HALF_L - 0.02, 0.0]])
    assert behind.gate(0.3, 0.0, 10 * S) == Gate(0.3, 0.0, "pass", "clear")
    assert behind.gate(-0.1, 0.0, 10 * S).action == "stop"
    contact = monitor_with([[HALF_L - 0.02, 0.0]])
    assert contact.gate(-0.1, 0.0, 10 * S).action == "stop" and contact.gate(-0.1, 0.0, 10 * S).reason.startswith("contact")


def test_monitor_rotation_in_place_needs_the_swept_circle_clear_or_this_turn_clear():
    """A return inside the circle the corners sweep: the turn is simulated for a second at its
    rate (the footprint grown by the margin); one it meets stops it, one it does not meet in that
    turn lets it go on, slowed (the next command is checked again, a corner nearer)."""
    radius = circumscribed_radius_m()
    inside_circle = monitor_with([[0.0, HALF_W + 0.08]])  # 0.31 m from the centre: the corners sweep it
    assert HALF_W + 0.08 < radius
    stop = inside_circle.gate(0.0, 1.0, 10 * S)  # a front corner reaches it 0.93 rad into the turn
    assert (stop.action, stop.angular_rad_s) == ("stop", 0.0) and stop.reason.startswith("rotation") and "into this turn" in stop.reason
    small = inside_circle.gate(0.0, 0.5, 10 * S)  # half a radian in the second: clear of it
    assert small.action == "slow" and small.angular_rad_s == pytest.approx(0.2), small
    assert inside_circle.gate(0.3, 0.0, 10 * S).action != "stop"  # driving straight past it is fine
    # just off the front-left corner (a table's corner): turning into it stops, turning away goes on
    corner = math.atan2(HALF_W, HALF_L)
    by_corner = monitor_with([[(radius + 0.02) * math.cos(corner + 0.1), (radius + 0.02) * math.sin(corner + 0.1)]])
    assert by_corner.gate(0.0, 0.3, 10 * S).action == "stop"
    assert by_corner.gate(0.0, -0.3, 10 * S).action == "slow"
    assert monitor_with([[HALF_L + 0.02, 0.0]]).gate(0.0, 0.3, 10 * S).action == "stop"  # within the margin of the front: no turn
    slow = monitor_with([[0.0, radius + 0.1]]).gate(0.0, 0.5, 10 * S)
    assert slow.action == "slow" and slow.angular_rad_s == pytest.approx(0.2)
    assert monitor_with([[0.0, radius + 0.5]]).gate(0.0, -0.5, 10 * S) == Gate(0.0, -0.5, "pass", "clear")
    with pytest.raises(ConfigError):
        CollisionMonitorParams(stop_margin_m=0.5, slow_margin_m=0.3)


def test_planned_path_is_driven_to_the_goal_without_touching_anything():
    g, occupied = l_room()
    costmap = Costmap(g, occupied)
    path = plan_path(costmap, (8.5, 2.0), (1.0, 8.5), goal_yaw_rad=math.pi / 2)
    poses, commands = drive(RegulatedPurePursuit(), path, (8.5, 2.0, math.pi), costmap, max_steps=3000)
    assert commands[-1].status == "arrived" and math.hypot(poses[-1, 0] - 1.0, poses[-1, 1] - 8.5) <= 0.05
    assert abs(wrap_angle(poses[-1, 2] - math.pi / 2)) <= 0.05
    assert not any(costmap.pose_collides(*pose) for pose in poses)
    assert_within_limits(commands)


def test_the_velocity_limiter_ramps_speed_ups_and_obeys_a_stop_at_once():
    from services.base.drive import VelocityLimiter

    limiter = VelocityLimiter(max_linear_m_s=0.5, max_angular_rad_s=1.0, linear_accel_m_s2=0.8, angular_accel_rad_s2=2.0)
    ramp = [limiter.limit(1.0, 0.0, 0.05)[0] for _ in range(15)]  # a teleop's step to beyond full speed
    assert ramp[0] == pytest.approx(0.04) and ramp[5] == pytest.approx(0.24) and ramp[-1] == pytest.approx(0.5)
    assert all(b - a <= 0.04 + 1e-12 for a, b in zip(ramp, ramp[1:]))
    assert limiter.limit(0.0, 0.0, 0.05) == (0.0, 0.0)  # slowing down, to a stop: at once
    limiter.last = (0.3, 0.0)
    assert limiter.limit(-0.3, 0.0, 0.05)[0] == pytest.approx(-0.04)  # reversing: through zero, then ramped
    assert limiter.limit(float("nan"), float("inf"), 0.05) == (0.0, 0.0)  # not a number: nothing moves
    with pytest.raises(ConfigError, match="linear_accel_m_s2"):
        VelocityLimiter(linear_accel_m_s2=0.0)
