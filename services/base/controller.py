"""Path following for the skid-steer base: Nav2's Regulated Pure Pursuit (Macenski et al., 2023),
with rotation in place for large heading errors and at the goal, and a forward simulation of a
command for collisions. Metres, radians, seconds; poses are (x_m, y_m, yaw_rad) in the path's frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import model_validator

from common.errors import MobigraspError
from common.robot import ROBOT
from common.runtime.settings import Params, Positive
from services.base.footprint import HALF_LENGTH_M, HALF_WIDTH_M, circumscribed_radius_m, inscribed_radius_m
from services.base.frames import wrap
from services.base.planner import Costmap, Path

ControlStatus = Literal["driving", "rotating", "aligning", "arrived"]


class ControllerInputError(MobigraspError, ValueError):
    """A pose, velocity or control period given to the controller is not finite or not positive."""


class CollisionAheadError(MobigraspError, RuntimeError):
    """The command the controller would send drives the footprint into an obstacle soon; the
    message gives the pose (m, rad) and the time to contact (s). The caller should stop and replan."""


class PurePursuitParams(Params):
    """Regulated Pure Pursuit settings (Nav2 names in the comments); units in the names."""

    desired_linear_m_s: Positive = 0.5
    max_linear_m_s: Positive = ROBOT.base.max_linear_m_s
    max_angular_rad_s: Positive = ROBOT.base.max_angular_rad_s
    max_linear_accel_m_s2: Positive = ROBOT.base.max_linear_accel_m_s2
    max_angular_accel_rad_s2: Positive = ROBOT.base.max_angular_accel_rad_s2
    lookahead_time_s: float = 1.5
    """Lookahead = |v| * this, clamped to [min, max] (lookahead_time, use_velocity_scaled_lookahead_dist)."""
    min_lookahead_m: Positive = 0.3
    max_lookahead_m: float = 0.9
    regulated_min_radius_m: Positive = 0.9
    """Turns tighter than this radius slow down in proportion (regulated_linear_scaling_min_radius)."""
    min_regulated_linear_m_s: float = 0.1
    """Floor of the curvature and proximity regulation (regulated_linear_scaling_min_speed)."""
    proximity_slowdown_distance_m: Positive = 0.3
    """Footprint clearance below which the speed scales down with the clearance (cost_scaling_dist)."""
    approach_distance_m: Positive = 0.6
    """Path left below which the speed scales down to the goal (approach_velocity_scaling_dist)."""
    min_approach_linear_m_s: float = 0.05
    rotate_to_heading_min_angle_rad: float = math.radians(45.0)
    """Heading error to the carrot above which the base turns in place first."""
    rotate_to_heading_exit_angle_rad: float = math.radians(15.0)
    """...and turns until the error is below this (hysteresis, so it does not chatter at 45°)."""
    rotate_to_heading_angular_rad_s: Positive = 1.0
    rotation_gain_per_s: Positive = 3.0
    """Turn rate per radian of error near the target heading, 1/s: lands on the angle, no overshoot."""
    goal_position_tolerance_m: Positive = 0.05
    goal_yaw_tolerance_rad: Positive = 0.05
    collision_horizon_s: float = 1.0
    """How far ahead a command is simulated for collisions (0: no check); capped at the carrot."""

    @model_validator(mode="after")
    def _ranges(self) -> PurePursuitParams:
        if not self.desired_linear_m_s <= self.max_linear_m_s:
            raise ValueError(f"desired_linear_m_s={self.desired_linear_m_s} must be in (0, max_linear_m_s]")
        if not self.min_lookahead_m <= self.max_lookahead_m:
            raise ValueError("min_lookahead_m must not exceed max_lookahead_m")
        return self


@dataclass(frozen=True)
class ControlOutput:
    """One command for the base, m/s and rad/s, and what the controller is doing."""

    linear_m_s: float
    angular_rad_s: float
    status: ControlStatus
    turn_left_rad: float = 0.0
    """Turning in place (``rotating``, ``aligning``): the angle still to turn, rad (its size)."""


wrap_angle = wrap  # an angle in (-pi, pi], rad (the base's one helper, frames.py)


class RegulatedPurePursuit:
    """Follows a ``Path``. It keeps its last command (acceleration limits apply to it), the progress
    along the current path, and whether it is turning in place or has reached the goal position;
    a new ``Path`` object starts afresh. Call ``reset`` when something else moved the base."""

    def __init__(self, params: PurePursuitParams = PurePursuitParams()) -> None:
        self.params = params
        self.reset()

    def reset(self, linear_m_s: float = 0.0, angular_rad_s: float = 0.0) -> None:
        """Forget the path; the base now moves at (linear m/s, angular rad/s)."""
        self._last = (float(linear_m_s), float(angular_rad_s))
        self._path: Path | None = None
        self._progress_index = 0
        self._rotating = False
        self._at_goal_position = False

    def compute(self, pose: tuple[float, float, float], velocity: tuple[float, float], path: Path,
                costmap: Costmap | None = None, dt: float = 0.05) -> ControlOutput:
        """The next command for the base at ``pose`` moving at ``velocity`` (measured (m/s, rad/s):
        it sets the lookahead), ``dt`` s after the previous call. With a costmap, speed drops near
        obstacles and the command is checked for collisions (``CollisionAheadError``)."""
        x, y, yaw = (float(v) for v in pose)
        measured_linear = float(velocity[0])
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(yaw) and math.isfinite(measured_linear)):
            raise ControllerInputError(f"pose {pose} or velocity {velocity} is not finite")
        if not (math.isfinite(dt) and dt > 0.0):
            raise ControllerInputError(f"control period dt={dt} s must be > 0")
        if path is not self._path:
            self._path, self._progress_index, self._rotating, self._at_goal_position = path, 0, False, False
        p = self.params
        gx, gy = path.goal_xy_m
        goal_distance = math.hypot(gx - x, gy - y)
        goal_ahead_m = (gx - x) * math.cos(yaw) + (gy - y) * math.sin(yaw)
        # inside the tolerance it creeps on until the goal is abeam (or half the tolerance away),
        # rather than stopping on the tolerance's edge
        if self._at_goal_position or (goal_distance <= p.goal_position_tolerance_m
                                      and (goal_ahead_m <= 0.0 or goal_distance <= p.goal_position_tolerance_m / 2)):
            return self._settle_at_goal(yaw, path.goal_yaw_rad, dt)

        lookahead_m = min(max(abs(measured_linear) * p.lookahead_time_s, p.min_lookahead_m), p.max_lookahead_m)
        self._progress_index, s_robot = path.project(x, y, self._progress_index, search_ahead_m=2.0 * p.max_lookahead_m)
        remaining_m = path.remaining_length_m(s_robot)
        carrot = self._carrot(path, x, y, yaw, s_robot, lookahead_m)
        c, s = math.cos(yaw), math.sin(yaw)
        dx, dy = carrot[0] - x, carrot[1] - y
        carrot_x, carrot_y = c * dx + s * dy, -s * dx + c * dy
        heading_error = math.atan2(carrot_y, carrot_x)

        if abs(heading_error) > p.rotate_to_heading_min_angle_rad:
            self._rotating = True
        elif abs(heading_error) < p.rotate_to_heading_exit_angle_rad:
            self._rotating = False
        if self._rotating:
            out = self._limited(0.0, self._turn_rate(heading_error), dt, "rotating", abs(heading_error))
            self._check_collision(x, y, yaw, out, costmap, max_angle_rad=abs(heading_error))
            return out

        curvature = 2.0 * carrot_y / max(carrot_x ** 2 + carrot_y ** 2, 1e-9)
        linear = p.desired_linear_m_s
        radius = 1.0 / abs(curvature) if curvature != 0.0 else math.inf
        if radius < p.regulated_min_radius_m:
            linear *= radius / p.regulated_min_radius_m
        if costmap is not None:
            clearance = float(costmap.distance_to_obstacle_m(x, y)) - inscribed_radius_m()
            if clearance < p.proximity_slowdown_distance_m:
                linear *= max(clearance, 0.0) / p.proximity_slowdown_distance_m
        linear = max(linear, p.min_regulated_linear_m_s)
        approach = max(p.desired_linear_m_s * remaining_m / p.approach_distance_m, p.min_approach_linear_m_s)
        # and never faster than it can brake to a stop by the goal
        braking = math.sqrt(2.0 * p.max_linear_accel_m_s2 * remaining_m)
        linear = min(linear, max(min(approach, braking), p.min_approach_linear_m_s))
        angular = linear * curvature
        if abs(angular) > p.max_angular_rad_s:  # keep the curvature: slow down instead
            angular = math.copysign(p.max_angular_rad_s, angular)
            linear = abs(angular / curvature)
        out = self._limited(linear, angular, dt, "driving")
        self._check_collision(x, y, yaw, out, costmap, max_distance_m=lookahead_m)
        return out

    def _carrot(self, path: Path, x: float, y: float, yaw: float, s_robot: float, lookahead_m: float) -> np.ndarray:
        """The lookahead point: ``lookahead_m`` of arc length ahead of the robot's projection. Near the
        end it runs on past the goal along the last segment (Nav2 interpolate_curvature_after_goal), so
        the curvature stays bounded, unless the goal is already behind the base."""
        remaining = path.remaining_length_m(s_robot)
        if remaining >= lookahead_m or len(path) < 2:
            return path.point_at_arc_length(s_robot + lookahead_m)
        goal = path.points_xy_m[-1]
        if (goal[0] - x) * math.cos(yaw) + (goal[1] - y) * math.sin(yaw) <= 0.0:
            return goal
        direction = goal - path.points_xy_m[-2]
        return goal + direction / np.hypot(*direction) * (lookahead_m - remaining)

    def _settle_at_goal(self, yaw: float, goal_yaw_rad: float | None, dt: float) -> ControlOutput:
        """At the goal position: brake, turn to the goal heading, then report arrival."""
        self._at_goal_position = True
        yaw_error = 0.0 if goal_yaw_rad is None else wrap_angle(goal_yaw_rad - yaw)
        # aim at half the tolerance, so that braking the turn does not end on the tolerance's edge
        if abs(yaw_error) > self.params.goal_yaw_tolerance_rad / 2:
            return self._limited(0.0, self._turn_rate(yaw_error), dt, "aligning", abs(yaw_error))
        out = self._limited(0.0, 0.0, dt, "aligning", abs(yaw_error))
        return out if (out.linear_m_s, out.angular_rad_s) != (0.0, 0.0) else ControlOutput(0.0, 0.0, "arrived")

    def _turn_rate(self, error_rad: float) -> float:
        """Turn rate towards an angle error: capped, slowing so it can brake on the angle."""
        p = self.params
        rate = min(p.rotate_to_heading_angular_rad_s, math.sqrt(2.0 * p.max_angular_accel_rad_s2 * abs(error_rad)),
                   p.rotation_gain_per_s * abs(error_rad))
        return math.copysign(rate, error_rad)

    def _limited(self, linear: float, angular: float, dt: float, status: ControlStatus, turn_left_rad: float = 0.0) -> ControlOutput:
        """A command within the speed limits and reachable from the last one within ``dt``."""
        p = self.params
        last_linear, last_angular = self._last
        dv, dw = p.max_linear_accel_m_s2 * dt, p.max_angular_accel_rad_s2 * dt
        linear = min(max(linear, last_linear - dv, -p.max_linear_m_s), last_linear + dv, p.max_linear_m_s)
        angular = min(max(angular, last_angular - dw, -p.max_angular_rad_s), last_angular + dw, p.max_angular_rad_s)
        self._last = (linear, angular)
        return ControlOutput(linear, angular, status, turn_left_rad)

    def _check_collision(self, x: float, y: float, yaw: float, out: ControlOutput, costmap: Costmap | None,
                         max_distance_m: float = math.inf, max_angle_rad: float = math.inf) -> None:
        horizon = self.params.collision_horizon_s
        if costmap is None or horizon <= 0.0:
            return
        t_contact = simulate_collision((x, y, yaw), out.linear_m_s, out.angular_rad_s, horizon, costmap,
                                       max_distance_m=max_distance_m, max_angle_rad=max_angle_rad)
        if t_contact < math.inf:
            raise CollisionAheadError(f"command ({out.linear_m_s:.2f} m/s, {out.angular_rad_s:.2f} rad/s) from "
                                      f"({x:.3f}, {y:.3f}) m, yaw {yaw:.2f} rad touches an obstacle in {t_contact:.2f} s")


def simulate_collision(pose: tuple[float, float, float], linear_m_s: float, angular_rad_s: float, horizon_s: float,
                       obstacles: Costmap | np.ndarray, *, padding_m: float = 0.0, max_distance_m: float = math.inf,
                       max_angle_rad: float = math.inf, step_m: float = 0.02) -> float:
    """Seconds until the (padded) footprint, driving the constant command (m/s, rad/s) from ``pose``
    (exact arcs), first touches an obstacle: obstacle cells of a ``Costmap``, or obstacle points
    (N, 2, m, the frame of ``pose``). ``math.inf`` when nothing is touched within ``horizon_s`` or
    before ``max_distance_m`` / ``max_angle_rad`` of travel; 0.0 when the pose already touches.
    Poses are sampled so no footprint point moves more than about ``step_m`` between samples, and
    the time returned is the last sample still clear: early by at most one step, never late."""
    x0, y0, yaw0 = (float(v) for v in pose)
    v, w = float(linear_m_s), float(angular_rad_s)
    duration = float(horizon_s)
    if abs(v) > 1e-9:
        duration = min(duration, max_distance_m / abs(v))
    if abs(w) > 1e-9:
        duration = min(duration, max_angle_rad / abs(w))
    corner_speed = abs(v) + abs(w) * circumscribed_radius_m(padding_m)
    n = 0 if corner_speed < 1e-9 or duration <= 0.0 else int(math.ceil(duration * corner_speed / step_m))
    times = np.linspace(0.0, max(duration, 0.0), n + 1)
    yaws = yaw0 + w * times
    if abs(w) > 1e-9:
        xs = x0 + v / w * (np.sin(yaws) - math.sin(yaw0))
        ys = y0 - v / w * (np.cos(yaws) - math.cos(yaw0))
    else:
        xs, ys = x0 + v * times * math.cos(yaw0), y0 + v * times * math.sin(yaw0)
    if isinstance(obstacles, Costmap):
        # only poses within reach of an obstacle (or off the grid: distance 0) need the rectangle test
        reach_m = circumscribed_radius_m(padding_m) + obstacles.geometry.resolution_m
        for k in np.flatnonzero(np.asarray(obstacles.distance_to_obstacle_m(xs, ys)) <= reach_m):
            if obstacles.pose_collides(xs[k], ys[k], yaws[k], padding_m):
                return float(times[max(k - 1, 0)])
        return math.inf
    pts = np.asarray(obstacles, dtype=float).reshape(-1, 2)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) == 0:
        return math.inf
    c, s = np.cos(yaws)[:, None], np.sin(yaws)[:, None]
    dx, dy = pts[None, :, 0] - xs[:, None], pts[None, :, 1] - ys[:, None]
    hit = ((np.abs(c * dx + s * dy) <= HALF_LENGTH_M + padding_m) & (np.abs(-s * dx + c * dy) <= HALF_WIDTH_M + padding_m)).any(axis=1)
    first = np.flatnonzero(hit)
    return float(times[max(first[0] - 1, 0)]) if first.size else math.inf
