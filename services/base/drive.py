"""The last shaping of a velocity command before the tracks: speed limits, and acceleration
limits on what is asked, so that a teleop's step from 0 to full speed ramps. Braking is not
limited here (the controllers brake at their own limit): a stop is obeyed at once."""

from __future__ import annotations

import math

from pydantic import ConfigDict

from common.robot import ROBOT
from common.runtime.settings import Params, Positive


class VelocityLimiter(Params):
    """``limit(v, w, dt)``: (m/s, rad/s) within the speed limits, and a speed-up of at most
    ``*_accel`` x ``dt`` over the last command it let through; slowing down passes at once."""

    model_config = ConfigDict(frozen=False, extra="forbid", allow_inf_nan=False, use_attribute_docstrings=True)  # ``last`` changes with every command

    max_linear_m_s: Positive = ROBOT.base.max_linear_m_s
    max_angular_rad_s: Positive = ROBOT.base.max_angular_rad_s
    linear_accel_m_s2: Positive = ROBOT.base.max_linear_accel_m_s2
    angular_accel_rad_s2: Positive = ROBOT.base.max_angular_accel_rad_s2
    last: tuple[float, float] = (0.0, 0.0)

    def limit(self, linear_m_s: float, angular_rad_s: float, dt: float) -> tuple[float, float]:
        v = _ramp(_clamp(linear_m_s, self.max_linear_m_s), self.last[0], self.linear_accel_m_s2 * dt)
        w = _ramp(_clamp(angular_rad_s, self.max_angular_rad_s), self.last[1], self.angular_accel_rad_s2 * dt)
        self.last = (v, w)
        return v, w


def _clamp(value: float, limit: float) -> float:
    if not math.isfinite(value):
        return 0.0  # nothing moves on a command that is not a number
    return max(-limit, min(limit, value))


def _ramp(want: float, last: float, step: float) -> float:
    if abs(want) <= abs(last) and want * last >= 0:
        return want  # slowing down (or holding): at once
    if want * last < 0:  # reversing: down to zero at once, then up like any start
        last = 0.0
    return last + max(-step, min(step, want - last))
