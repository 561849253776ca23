"""The grip: phases, contact and slip detection, and the PID on the motor current.

``GripController.step`` runs at the control rate on the controller's latest feedback and returns
what to command next (``Output``). Phases (``GripperState.phase``):

* ``idle``: position hold where the fingers are, the current clamped to ``hold_current_a`` (no
  squeeze);
* ``opening`` / ``releasing``: position control to fully open; ``position``: to a width (phase
  ``closing`` or ``opening`` by direction), the current clamped to ``move_current_a``, then idle
  there; blocked on the way (no motion for 0.1 s), idle where it stopped;
* ``closing`` (grip): velocity control at the approach speed with the current clamped to 1.2x the
  target (at least ``MIN_APPROACH_CURRENT_A``, to overcome the screw's friction), so that even a
  stall cannot crush; contact is the current rising ``contact_rise_a`` above what it took to
  close through the air (or above ``contact_current_ratio`` of the target, if lower) while the
  closing speed falls below ``contact_speed_ratio`` of the approach speed (3 ticks running); closing down to the minimum
  opening means there was nothing to grip (idle);
* ``contact``: the PID squeezes to the target current: ``u = target + kp e + ki integral(e) + kd de/dt``,
  clamped to [0, 1.5x target]; the integral stops while the output is saturated in the error's
  direction (anti-windup) and is clamped; the current (filtered, 20 ms) within 5 % of the target
  for 50 ms is ``holding``;
* ``holding``: the PID keeps the target; a slip is the fingers closing ``slip_width_m`` further or
  the current below ``slip_current_ratio`` of the target for 50 ms; it raises the target by
  ``regrip_factor`` (at most ``regrip_max_factor`` of the profile's) and squeezes again
  (``regrip``, then ``contact``); the fingers closing fully means the object is gone (``idle``,
  not holding);
* ``fault``: entered on any controller fault. Squeezing an object (``contact``, ``holding``,
  ``regrip``), the output stays the current it was squeezing with, at most the target, and no
  PID (the object stays held: a link fault while carrying must not drop it; the drive's own
  watchdog stays fed); otherwise a position hold where the fingers were, clamped to
  ``hold_current_a`` (no new squeeze). It is latched: once the faults are gone it
  stays until the next command, which is refused while a fault is still present. (At start, before
  any command, the link coming up just leaves ``fault`` for ``idle``.) ``GripperState.faults``
  names the faults present now.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

from common.robot import ROBOT
from common.schemas import GripperCommand, GripperState
from common.schemas.gripper import GripperPhase
from services.gripper.config import GripperSettings
from services.gripper.drivers import ControllerFeedback

log = logging.getLogger("mobigrasp.gripper")
MAX_CURRENT_A = ROBOT.gripper.max_force_n / ROBOT.gripper.force_per_amp_n_a
MIN_APPROACH_CURRENT_A = 0.15  # above the screw's friction (0.08 A), below what crushes an egg (6 N = 0.3 A)
CURRENT_FILTER_S = 0.02  # time constant of the current filter for the hold and slip checks


@dataclass(frozen=True)
class Output:
    """One controller command: ``velocity`` (opening m/s), ``current`` (A) or ``position`` (m),
    each with its current limit (A)."""

    mode: str
    value: float
    limit_a: float


class CommandRefused(ValueError):
    """A gripper command that is not carried out now; the message says why."""


class Pid:
    """PI(D) on the current with a feed-forward of the target, clamped output, conditional
    integration (no windup) and a clamped integral."""

    def __init__(self, kp: float, ki: float, kd: float) -> None:
        self.kp, self.ki, self.kd = kp, ki, kd
        self.integral = 0.0
        self._last_error: float | None = None

    def reset(self) -> None:
        self.integral, self._last_error = 0.0, None

    def __call__(self, target: float, measured: float, dt: float, lo: float, hi: float) -> float:
        error = target - measured
        derivative = 0.0 if self._last_error is None or dt <= 0 else (error - self._last_error) / dt
        self._last_error = error
        unclamped = target + self.kp * error + self.integral + self.kd * derivative
        out = min(max(unclamped, lo), hi)
        if not ((unclamped > hi and error > 0) or (unclamped < lo and error < 0)):  # anti-windup
            self.integral = min(max(self.integral + self.ki * error * dt, lo - target), hi - target)
        return out


class GripController:
    def __init__(self, settings: GripperSettings) -> None:
        self.s = settings
        self.pid = Pid(settings.kp, settings.ki_per_s, settings.kd_s)
        self.phase: GripperPhase = "idle"
        self._no_squeeze = False  # the safety latch closed: hold as it is, no regrip
        self.target_a = 0.0
        self.profile_a = 0.0
        self.setpoint_a = 0.0
        self.contact = self.holding = False
        self.regrips = 0
        self._hold_width: float | None = None
        self._hold_limit = settings.hold_current_a
        self._positioning = False
        self._goal_width = 0.0
        self._speed = settings.move_speed_m_s
        self._ticks = 0  # consecutive ticks a phase's condition has held
        self._t_phase = 0.0
        self._grip_width = math.nan
        self._filtered_a: float | None = None
        self._free_a: float | None = None  # the current while closing through the air
        self._faults: tuple[str, ...] = ()  # those that put the grip in fault, for the health report
        self._commanded = False
        self._last_current_a = 0.0  # the squeeze last sent
        self._fault_grip_a: float | None = None  # the squeeze a fault keeps (None: a position hold)

    # ------------------------------------------------------------------------------- commands
    def profile_current(self, command: GripperCommand) -> float:
        if command.current_target_a is not None:
            return min(command.current_target_a, MAX_CURRENT_A)
        return {"fragile": self.s.fragile_current_a, "normal": self.s.normal_current_a, "firm": self.s.firm_current_a}[command.profile]

    def command(self, command: GripperCommand, fb: ControllerFeedback, now_s: float) -> None:
        """Start carrying out ``command``; raises ``CommandRefused`` while a fault is present."""
        if fb.faults:
            raise CommandRefused(f"gripper fault ({', '.join(fb.faults)}): {command.mode} refused")
        g = ROBOT.gripper
        self._faults = ()
        self._fault_grip_a = None
        self._commanded = True
        self._no_squeeze = False
        self.contact = self.holding = False
        self.pid.reset()
        if command.mode in ("open", "release"):
            self._enter("releasing" if command.mode == "release" else "opening", now_s)
            self._goal_width, self._speed = g.max_width_m, min(command.speed_m_s, self.s.move_speed_m_s)
        elif command.mode == "position":
            assert command.width_m is not None  # the message validates it
            self._goal_width = max(g.min_width_m, min(command.width_m, g.max_width_m))
            self._speed = min(command.speed_m_s, self.s.move_speed_m_s)
            self._enter("closing" if self._goal_width < fb.width_m else "opening", now_s)
            self._positioning = True
            return
        elif command.mode == "grip":
            self.profile_a = self.target_a = self.profile_current(command)
            self._free_a = None
            self._speed = min(command.speed_m_s, self.s.approach_speed_m_s)
            self.regrips = 0
            self._enter("closing", now_s)
        elif command.mode == "hold":
            self._hold(fb, max(abs(fb.current_a), self.s.hold_current_a))
        elif command.mode == "stop":
            self._hold(fb, self.s.hold_current_a)
        self._positioning = False

    def safe_hold(self, fb: ControllerFeedback) -> None:
        """The safety latch closed: keep the present grip, squeezing no harder (no regrip, the
        target capped at the current now), or hold the fingers where they are if they were
        moving. Dropping a held object is not a safe stop. Lasts until the next command."""
        self._no_squeeze = True
        if self.phase in ("contact", "holding", "regrip"):
            now_a = max(self._last_current_a, fb.current_a if math.isfinite(fb.current_a) else 0.0, self.s.hold_current_a)
            self.target_a = min(self.target_a, now_a)
            if self.phase == "regrip":
                self.phase = "contact"
        elif self.phase in ("opening", "releasing", "closing"):
            self._hold(fb, self.s.hold_current_a)

    def _enter(self, phase: GripperPhase, now_s: float) -> None:
        self.phase, self._ticks, self._t_phase = phase, 0, now_s

    def _hold(self, fb: ControllerFeedback, limit_a: float) -> None:
        self.phase, self._hold_width, self._hold_limit = "idle", fb.width_m, limit_a
        self.contact = self.holding = False

    # ---------------------------------------------------------------------------------- step
    def step(self, fb: ControllerFeedback, now_s: float, dt: float) -> Output:
        out = self._step(fb, now_s, dt)
        self._last_current_a = out.value if out.mode == "current" else 0.0
        return out

    def _step(self, fb: ControllerFeedback, now_s: float, dt: float) -> Output:
        s = self.s
        if fb.faults:
            if self.phase != "fault":
                squeezing = self.phase in ("contact", "holding", "regrip")
                self._fault_grip_a = min(self._last_current_a or self.target_a, self.target_a) if squeezing else None
                log.error("gripper fault: %s (was %s); %s", ", ".join(fb.faults), self.phase,
                          f"keeping the grip at {self._fault_grip_a:.2f} A" if squeezing else "holding where it is")
                self.phase, self._hold_width = "fault", fb.width_m if math.isfinite(fb.width_m) else self._hold_width
                self.contact = self.holding = False
            self._faults = fb.faults
        elif self.phase == "fault" and not self._commanded:
            self.phase, self._hold_width = "idle", None  # the link came up at start: nothing to resume, nothing latched
        if self.phase == "fault" and self._fault_grip_a is not None:
            self.setpoint_a = self._fault_grip_a
            return Output("current", self._fault_grip_a, self._fault_grip_a)
        if self.phase == "fault" or not math.isfinite(fb.width_m):
            self.setpoint_a = 0.0
            return Output("position", self._hold_width if self._hold_width is not None else fb.width_m, s.hold_current_a)
        if self.phase == "idle":
            if self._hold_width is None:
                self._hold_width, self._hold_limit = fb.width_m, s.hold_current_a
            self.setpoint_a = 0.0
            return Output("position", self._hold_width, self._hold_limit)
        if self.phase in ("opening", "releasing") or (self.phase == "closing" and self._positioning):
            return self._move(fb, now_s)
        if self.phase == "closing":
            return self._approach(fb, now_s)
        return self._squeeze(fb, now_s, dt)

    def _move(self, fb: ControllerFeedback, now_s: float) -> Output:
        s = self.s
        self.setpoint_a = 0.0
        if abs(fb.width_m - self._goal_width) < 0.001:
            self._hold_width, self._hold_limit = self._goal_width, s.hold_current_a
            self.phase = "idle"
            return Output("position", self._goal_width, s.hold_current_a)
        stalled = abs(fb.velocity_m_s) < 0.1 * self._speed and now_s - self._t_phase > 0.3
        self._ticks = self._ticks + 1 if stalled else 0
        if self._ticks > 20:  # blocked (an obstacle, the end stop): stay where it is
            self._hold_width, self._hold_limit, self.phase = fb.width_m, s.hold_current_a, "idle"
            return Output("position", fb.width_m, s.hold_current_a)
        return Output("position", self._goal_width, s.move_current_a)

    def _approach(self, fb: ControllerFeedback, now_s: float) -> Output:
        s, g = self.s, ROBOT.gripper
        self.setpoint_a = 0.0
        limit = min(max(self.target_a * 1.2, MIN_APPROACH_CURRENT_A), MAX_CURRENT_A)  # the floor: friction must not stall it
        if fb.width_m <= g.min_width_m + 0.001:  # closed on nothing
            self._hold_width, self._hold_limit, self.phase = fb.width_m, s.hold_current_a, "idle"
            return Output("position", fb.width_m, s.hold_current_a)
        moving_freely = -fb.velocity_m_s > 0.7 * self._speed
        if moving_freely:  # the current it takes to move the fingers through the air (screw friction)
            self._free_a = fb.current_a if self._free_a is None else self._free_a + 0.05 * (fb.current_a - self._free_a)
        rise = (self._free_a if self._free_a is not None else 0.0) + s.contact_rise_a
        threshold = min(rise, s.contact_current_ratio * self.target_a) if self._free_a is not None else s.contact_current_ratio * self.target_a
        touching = fb.current_a > threshold and -fb.velocity_m_s < s.contact_speed_ratio * self._speed
        self._ticks = self._ticks + 1 if touching and now_s - self._t_phase > 0.05 else 0
        if self._ticks >= 3:
            self.contact = True
            self._grip_width = fb.width_m
            self._filtered_a = None
            self.pid.reset()
            self._enter("contact", now_s)
            return Output("current", self.target_a, limit)
        return Output("velocity", -self._speed, limit)

    def _squeeze(self, fb: ControllerFeedback, now_s: float, dt: float) -> Output:
        s, g = self.s, ROBOT.gripper
        if fb.width_m <= g.min_width_m + 0.001:  # the fingers met: the object is gone
            log.warning("gripper: the object slipped out (fingers closed)")
            self._hold_width, self._hold_limit, self.phase = fb.width_m, s.hold_current_a, "idle"
            self.contact = self.holding = False
            self.setpoint_a = 0.0
            return Output("position", fb.width_m, s.hold_current_a)
        hi = min(self.target_a * 1.5, MAX_CURRENT_A)
        self.setpoint_a = self.target_a
        u = self.pid(self.target_a, fb.current_a, dt, 0.0, hi)
        alpha = min(1.0, dt / CURRENT_FILTER_S)  # the hold and slip checks look at the filtered current
        self._filtered_a = fb.current_a if self._filtered_a is None else self._filtered_a + alpha * (fb.current_a - self._filtered_a)
        error = abs(self.target_a - self._filtered_a)
        if self.phase in ("contact", "regrip"):
            self.phase = "contact"
            self._ticks = self._ticks + 1 if error < 0.05 * self.target_a else 0
            if self._ticks * dt >= 0.05:
                self.holding = True
                self._grip_width = fb.width_m
                self._enter("holding", now_s)
        elif self.phase == "holding":
            closed_further = fb.width_m < self._grip_width - s.slip_width_m
            weak = self._filtered_a < s.slip_current_ratio * self.target_a
            self._ticks = self._ticks + 1 if weak else 0
            if (closed_further or self._ticks * dt >= 0.05) and self._no_squeeze:
                self._ticks = 0  # stopped by the safety latch: no harder squeeze; the operator sees the slip in the state
            elif closed_further or self._ticks * dt >= 0.05:
                log.warning("gripper: slip (%s); regrip", f"fingers {1000 * (self._grip_width - fb.width_m):.1f} mm further closed"
                            if closed_further else f"current {self._filtered_a:.3f} A of {self.target_a:.3f} A")
                self.regrips += 1
                self.target_a = min(self.target_a * s.regrip_factor, self.profile_a * s.regrip_max_factor, MAX_CURRENT_A)
                self.holding = False
                self._enter("regrip", now_s)
        return Output("current", u, hi)

    # --------------------------------------------------------------------------------- state
    @property
    def fault_causes(self) -> tuple[str, ...]:
        """The faults that put the grip in ``fault`` (it stays there until a command)."""
        return self._faults

    def state(self, fb: ControllerFeedback, stamp_ns: int) -> GripperState:
        def finite(x: float) -> float:
            return float(x) if math.isfinite(x) else 0.0
        return GripperState(stamp_ns=stamp_ns, width_m=finite(fb.width_m), velocity_m_s=finite(fb.velocity_m_s),
                            current_a=finite(fb.current_a), current_setpoint_a=self.setpoint_a, phase=self.phase,
                            contact=self.contact, holding=self.holding, faults=fb.faults)
