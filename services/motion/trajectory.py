"""Jerk-limited joint streaming with ruckig: one control cycle at a time, a target that can move
mid-motion without stopping, and a halt through ruckig's velocity interface.

``JointStreamer.step()`` returns the next setpoint (position, velocity, acceleration) ``dt`` later
on the time-optimal trajectory from the present state to the present target, so a new target
(``set_target``, from a tracking update) is followed from wherever the arm is, at whatever speed
it has: no stop, no jump. Limits come from the robot description (velocity, acceleration and
jerk per joint, positions clamped to the joint range), scaled by ``speed_scale`` for
velocity (collaborative mode). ``halt()`` switches to the velocity interface with a zero target
velocity: the arm decelerates as fast as its limits allow and stays where it stopped.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from common.errors import MobigraspError
from common.robot import ROBOT

log = logging.getLogger("mobigrasp.motion.trajectory")


class TrajectoryError(MobigraspError, ValueError):
    """A target or state ruckig cannot work with; the message says which."""


@dataclass(frozen=True)
class Setpoint:
    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    finished: bool


class JointStreamer:
    def __init__(self, dt_s: float = 0.01, speed_scale: float = 1.0) -> None:
        import ruckig

        self._ruckig = ruckig
        n = len(ROBOT.joints)
        if not 0.0 < speed_scale <= 1.0:
            raise TrajectoryError(f"speed_scale {speed_scale} outside (0, 1]")
        self.dt_s = dt_s
        self.otg = ruckig.Ruckig(n, dt_s)
        self.inp = ruckig.InputParameter(n)
        self.out = ruckig.OutputParameter(n)
        self.lower = np.array([j.lower_rad for j in ROBOT.joints])
        self.upper = np.array([j.upper_rad for j in ROBOT.joints])
        self.speed_scale = speed_scale
        self.max_velocity = np.array([j.velocity_rad_s for j in ROBOT.joints]) * speed_scale
        self.inp.max_velocity = self.max_velocity.tolist()
        self.inp.max_acceleration = [j.acceleration_rad_s2 for j in ROBOT.joints]
        self.inp.max_jerk = [j.jerk_rad_s3 for j in ROBOT.joints]
        self.inp.min_position, self.inp.max_position = self.lower.tolist(), self.upper.tolist()
        self.halted = True
        self._braked = False  # the last step braked instead (``step``)

    def set_speed_scale(self, speed_scale: float) -> None:
        """Scale the velocity limits (collaborative mode, a goal's speed); takes effect at once."""
        if not 0.0 < speed_scale <= 1.0:
            raise TrajectoryError(f"speed_scale {speed_scale} outside (0, 1]")
        self.speed_scale = speed_scale
        self.max_velocity = np.array([j.velocity_rad_s for j in ROBOT.joints]) * speed_scale
        self.inp.max_velocity = self.max_velocity.tolist()

    def reset(self, position, velocity=None) -> None:
        """Start from the measured state (at rest unless ``velocity``)."""
        p = np.asarray(position, dtype=float)
        self.inp.current_position = p.tolist()
        self.inp.current_velocity = (np.zeros_like(p) if velocity is None else np.asarray(velocity, float)).tolist()
        self.inp.current_acceleration = np.zeros_like(p).tolist()
        self.inp.target_position = p.tolist()
        self.inp.target_velocity = np.zeros_like(p).tolist()
        self.inp.control_interface = self._ruckig.ControlInterface.Position
        self.halted = True

    def set_target(self, position) -> None:
        """Go to ``position`` (clamped to the joint range) from wherever the arm is now."""
        p = np.asarray(position, dtype=float)
        if p.shape != self.lower.shape or not np.all(np.isfinite(p)):
            raise TrajectoryError(f"joint target must be {len(self.lower)} finite positions, got {position!r}")
        self.inp.control_interface = self._ruckig.ControlInterface.Position
        self.inp.target_position = np.clip(p, self.lower, self.upper).tolist()
        self.inp.target_velocity = [0.0] * len(p)
        self.halted = False

    def halt(self) -> None:
        """Decelerate to rest as fast as the limits allow (ruckig's velocity interface)."""
        self.inp.control_interface = self._ruckig.ControlInterface.Velocity
        self.inp.target_velocity = [0.0] * len(self.lower)
        self.inp.target_acceleration = [0.0] * len(self.lower)
        self.halted = True

    def step(self) -> Setpoint:
        """The next setpoint. Where ruckig finds no profile to the target from the present state
        (``RuckigError``: "error in step 1", seen in a far pick with the arm gazing at the target
        while the base drove; the same input, as printed, solves), this one
        step brakes on the velocity interface and the next goes on to the target from the state
        that leaves; failing again, or failing to brake, is a ``TrajectoryError``."""
        ruckig = self._ruckig
        try:
            result = self.otg.update(self.inp, self.out)
        except ruckig.RuckigError as exc:
            if self.inp.control_interface != ruckig.ControlInterface.Position or self._braked:
                log.warning("ruckig found no trajectory (its input in full): %s", exc)
                raise TrajectoryError(f"ruckig found no trajectory: {_first_line(exc)}") from None
            result = self._brake_once(exc)
        else:
            self._braked = False
        if result not in (ruckig.Result.Working, ruckig.Result.Finished):
            raise TrajectoryError(f"ruckig: {result}")
        self.out.pass_to_input(self.inp)
        return Setpoint(np.array(self.out.new_position), np.array(self.out.new_velocity), np.array(self.out.new_acceleration),
                        result == ruckig.Result.Finished and not self._braked)

    def _brake_once(self, exc: Exception):
        ruckig = self._ruckig
        target = list(self.inp.target_position)
        log.warning("ruckig found no trajectory to the target from the present state: braking one step, then on to it (its input: %s)",
                    exc)
        self.inp.control_interface = ruckig.ControlInterface.Velocity
        self.inp.target_velocity = [0.0] * len(target)
        self.inp.target_acceleration = [0.0] * len(target)
        try:
            result = self.otg.update(self.inp, self.out)
        except ruckig.RuckigError as again:
            raise TrajectoryError(f"ruckig found no trajectory, nor one braking: {_first_line(again)}") from None
        finally:  # the target stands: the next step goes on to it
            self.inp.control_interface = ruckig.ControlInterface.Position
            self.inp.target_position = target
            self.inp.target_velocity = [0.0] * len(target)
        self._braked = True
        return ruckig.Result.Working if result == ruckig.Result.Finished else result


def _first_line(exc: Exception) -> str:
    return next((line.strip() for line in str(exc).splitlines() if line.strip()), type(exc).__name__)
