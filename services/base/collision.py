"""The last gate before the base's motors (Nav2 collision_monitor's idea): the latest scan, as
points in ``base_link``, decides whether a proposed command passes, is slowed, or stops.

Zones, for a command moving the base: contact (a point inside the footprint), stop (the footprint
plus ``stop_margin_m``) and slow-down (plus ``slow_margin_m``), both only in the half of the
footprint ahead in the direction of travel, so the base may always back away from what is in front;
and an approach check that simulates the command and keeps the base able to brake before contact.
A rotation in place sweeps the circumscribed circle: with that circle (plus a margin) empty it
passes; with a return inside it, the turn is simulated as the approach check does (the footprint
plus the margin turning at the command's rate for ``time_before_collision_s``, at least
``rotation_lookahead_rad``), and passes slowed if that turn meets nothing: a base square to a
table's edge 5 cm off may turn a little, and its corner is stopped before it reaches the edge.
Metres, seconds, nanosecond stamps of one clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Literal

import numpy as np
from pydantic import Field, model_validator

from common.robot import ROBOT
from common.runtime.settings import NonNegative, Params, Positive
from services.base.controller import simulate_collision
from services.base.footprint import circumscribed_radius_m, points_in_footprint

GateAction = Literal["pass", "slow", "stop"]
_STILL_LINEAR_M_S = 1e-3
"""Below this a command counts as not translating: a rotation in place (or no motion)."""
_STILL_ANGULAR_RAD_S = 1e-3


class CollisionMonitorParams(Params):
    """Zones and limits of the collision monitor; units in the names."""

    stop_margin_m: NonNegative = 0.03
    """Stop zone: the footprint grown by this, ahead in the direction of travel."""
    slow_margin_m: NonNegative = 0.3
    """Slow-down zone: the footprint grown by this, ahead in the direction of travel."""
    slow_ratio: Annotated[float, Field(gt=0.0, le=1.0)] = 0.4
    """Speeds are scaled by this while a point is in the slow-down zone."""
    slow_min_linear_m_s: NonNegative = 0.1
    """...but a command is not slowed below this creep by it: the controller already slows near
    obstacles (to its own 0.1 m/s floor), and slowed again, to 5 cm/s, a drive along a table's
    side took 40 s a metre; the approach check and the stop zone still hold near contact
    (braking from 0.1 m/s takes 6 mm, and 1 cm of reaction, inside the 3 cm stop margin)."""
    rotation_margin_m: NonNegative = 0.03
    """A rotation in place is checked turn by turn when a point is within the circumscribed radius
    plus this, and stops if the footprint grown by this would meet it."""
    rotation_lookahead_rad: Positive = 0.1
    """The least turn simulated for that check (a slow turn's second is a small angle; braking
    from 1 rad/s at 2 rad/s2 takes 0.25 rad, within the second's 1 rad)."""
    time_before_collision_s: Positive = 1.0
    """Approach check: the command is simulated this far ahead; speed is cut so contact stays at
    least this far off (Nav2 approach), and to zero when the base could not brake in time."""
    reaction_time_s: NonNegative = 0.1
    """Scan to motors obeying (one scan period, one control period, the drive): distance covered
    at full speed before braking starts, added to the braking distance."""
    max_linear_decel_m_s2: Positive = ROBOT.base.max_linear_accel_m_s2
    scan_timeout_s: Positive = 0.3
    """A scan older than this stops the base. 12 periods of the 40 Hz lidar, so a few lost scans
    pass, but no more blind travel (0.18 m at 0.6 m/s) than the slow-down margin."""
    max_reverse_linear_m_s: Positive = 0.2
    """Reversing is capped: the lidar's 90-degree blind cone points backwards, the rear is unseen."""

    @model_validator(mode="after")
    def _zones(self) -> CollisionMonitorParams:
        if self.stop_margin_m > self.slow_margin_m:
            raise ValueError(f"need stop_margin_m ({self.stop_margin_m}) <= slow_margin_m ({self.slow_margin_m})")
        return self


@dataclass(frozen=True)
class Gate:
    """The command the monitor lets through (m/s, rad/s), what it did, and why."""

    linear_m_s: float
    angular_rad_s: float
    action: GateAction
    reason: str


class CollisionMonitor:
    """Feed it every scan (``update_scan``) and ask it about every command (``gate``). It remembers
    the linear speed it last let through, as the speed the base is braking from."""

    def __init__(self, params: CollisionMonitorParams = CollisionMonitorParams()) -> None:
        self.params = params
        self._points: np.ndarray | None = None
        self._stamp_ns: int | None = None
        self._last_linear_m_s = 0.0

    def update_scan(self, points_xy_base: np.ndarray, stamp_ns: int) -> None:
        """The latest scan: returns as (N, 2) points in ``base_link``, m; non-finite rows dropped."""
        pts = np.asarray(points_xy_base, dtype=float).reshape(-1, 2)
        self._points = pts[np.isfinite(pts).all(axis=1)]
        self._stamp_ns = int(stamp_ns)

    def gate(self, linear_m_s: float, angular_rad_s: float, now_ns: int, current_linear_m_s: float | None = None) -> Gate:
        """What of the proposed command (m/s, rad/s) may go to the motors at ``now_ns``.
        ``current_linear_m_s`` (odometry) is the speed the base would brake from; without it, the
        last speed this monitor let through."""
        out = self._decide(float(linear_m_s), float(angular_rad_s), int(now_ns),
                           self._last_linear_m_s if current_linear_m_s is None else float(current_linear_m_s))
        self._last_linear_m_s = out.linear_m_s
        return out

    def _decide(self, v: float, w: float, now_ns: int, current_linear: float) -> Gate:
        p = self.params
        if self._points is None or self._stamp_ns is None:
            return Gate(0.0, 0.0, "stop", "no scan")
        age_s = (now_ns - self._stamp_ns) * 1e-9
        if abs(age_s) > p.scan_timeout_s:
            return Gate(0.0, 0.0, "stop", f"stale scan: {age_s:.3f} s old, limit {p.scan_timeout_s} s")
        if not (math.isfinite(v) and math.isfinite(w)):
            return Gate(0.0, 0.0, "stop", f"command ({v}, {w}) is not finite")
        if abs(v) < _STILL_LINEAR_M_S and abs(w) < _STILL_ANGULAR_RAD_S:
            return Gate(v, w, "pass", "no motion")
        pts = self._points
        contact = points_in_footprint(pts)
        if contact.any():
            x, y = pts[np.flatnonzero(contact)[0]]
            return Gate(0.0, 0.0, "stop", f"contact: a return inside the footprint at ({x:.3f}, {y:.3f}) m")
        if abs(v) < _STILL_LINEAR_M_S:
            return self._rotation_in_place(pts, v, w)
        return self._translation(pts, v, w, abs(current_linear))

    def _rotation_in_place(self, pts: np.ndarray, v: float, w: float) -> Gate:
        p = self.params
        if len(pts) == 0:
            return Gate(v, w, "pass", "clear")
        nearest_m = float(np.hypot(pts[:, 0], pts[:, 1]).min())
        swept_m = circumscribed_radius_m()
        if nearest_m <= swept_m + p.rotation_margin_m:  # inside the swept circle: does this turn meet it?
            horizon_s = max(p.time_before_collision_s, p.rotation_lookahead_rad / abs(w))
            t_contact_s = simulate_collision((0.0, 0.0, 0.0), 0.0, w, horizon_s, pts, padding_m=p.rotation_margin_m)
            if t_contact_s < math.inf:
                return Gate(0.0, 0.0, "stop", f"rotation: a return {nearest_m:.3f} m from the centre, inside the swept circle "
                                              f"{swept_m:.3f} m + {p.rotation_margin_m} m, met {abs(w) * t_contact_s:.2f} rad into this turn")
            return Gate(v, w * p.slow_ratio, "slow", f"rotation: a return {nearest_m:.3f} m from the centre, inside the swept circle, "
                                                     f"clear of this turn's next {abs(w) * horizon_s:.2f} rad")
        if nearest_m <= swept_m + p.slow_margin_m:
            return Gate(v, w * p.slow_ratio, "slow", f"rotation: a return {nearest_m:.3f} m from the centre")
        return Gate(v, w, "pass", "clear")

    def _translation(self, pts: np.ndarray, v: float, w: float, current_linear: float) -> Gate:
        p = self.params
        ahead = pts[:, 0] * math.copysign(1.0, v) > 0.0
        in_stop = points_in_footprint(pts, p.stop_margin_m) & ahead
        if in_stop.any():
            x, y = pts[np.flatnonzero(in_stop)[0]]
            return Gate(0.0, 0.0, "stop", f"stop zone: a return at ({x:.3f}, {y:.3f}) m")
        scale, reason = 1.0, "clear"
        if v < -p.max_reverse_linear_m_s:
            scale, reason = p.max_reverse_linear_m_s / abs(v), "reversing into the lidar's blind cone"
        slow = max(p.slow_ratio, min(1.0, p.slow_min_linear_m_s / abs(v)))
        if (points_in_footprint(pts, p.slow_margin_m) & ahead).any() and slow < scale:
            scale, reason = slow, "slow-down zone"
        t_contact_s = simulate_collision((0.0, 0.0, 0.0), v, w, p.time_before_collision_s, pts)
        if t_contact_s < math.inf:
            room_m = abs(v) * t_contact_s - p.stop_margin_m
            braking_m = current_linear ** 2 / (2.0 * p.max_linear_decel_m_s2) + current_linear * p.reaction_time_s
            if room_m <= 0.0 or room_m < braking_m:
                return Gate(0.0, 0.0, "stop", f"approach: contact in {abs(v) * t_contact_s:.3f} m, "
                                              f"braking from {current_linear:.2f} m/s needs {braking_m:.3f} m")
            approach_scale = room_m / abs(v) / p.time_before_collision_s
            if approach_scale < scale:
                scale, reason = approach_scale, f"approach: contact in {t_contact_s:.2f} s at this speed"
        if scale >= 1.0:
            return Gate(v, w, "pass", reason)
        return Gate(v * scale, w * scale, "slow", reason)
