"""The gripper's control loop, between a ``MotorController`` and whoever sends commands (the
service, or a test rig): carries out commands on fresh feedback, re-arms the axis only on a new
command, refuses what cannot be done now (naming why), and steps the grip at the control rate."""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable

from common.runtime.driver import DriverError
from common.runtime.freshness import DuplicateCommand, RecentIds, stamp_problem
from common.schemas import GripperCommand, GripperState
from services.gripper.config import GripperSettings
from services.gripper.control import CommandRefused, GripController, Output
from services.gripper.drivers import ControllerFeedback, MotorController

log = logging.getLogger("mobigrasp.gripper")
ENABLE_TIMEOUT_S = 1.0  # a command waits this long for the axis to report closed loop
SAFE_MODES = ("hold", "stop")  # what the gripper still takes while stopped: neither moves the fingers


class GripperLoop:
    def __init__(self, controller: MotorController, settings: GripperSettings, now_ns: Callable[[], int] = time.monotonic_ns) -> None:
        self.controller, self.settings, self.now_ns = controller, settings, now_ns
        self.grip = GripController(settings)
        self.refused = 0
        self.last_refusal = ""
        self.feedback = ControllerFeedback()
        self._deferred: tuple[GripperCommand, float] | None = None  # waiting for the axis to enter closed loop
        self._armed = False
        self._command_ids = RecentIds()
        self.stop_reason: Callable[[], str | None] = lambda: None
        """Why the fingers must not move now (the service's safety latch), or None."""

    def _refuse(self, command: GripperCommand, why: str) -> None:
        self.refused += 1
        self.last_refusal = why
        log.warning(why, extra={"command_id": command.command_id, "mode": command.mode})

    def command(self, command: GripperCommand) -> None:
        """Carry out ``command`` (now, or once the axis is re-armed); a refusal is logged and counted."""
        stale = stamp_problem(command.stamp_ns, self.now_ns(), self.settings.command_max_age_s, what="gripper command")
        if stale:
            return self._refuse(command, f"{stale}: refused")
        try:
            self._command_ids.check(command.source, command.command_id)
        except DuplicateCommand as exc:
            return self._refuse(command, f"{exc}: refused")
        self._carry_out(command)

    def _carry_out(self, command: GripperCommand) -> None:
        """A fresh, new command: now, or once the axis is re-armed (a deferred one comes back here)."""
        stopped = self.stop_reason()
        if stopped is not None and command.mode not in SAFE_MODES:
            return self._refuse(command, f"stopped ({stopped}): {command.mode} refused until the e-stop is released")
        fb = self.controller.feedback()
        link = [f for f in fb.faults if not f.startswith("axis_")]
        if link:
            return self._refuse(command, f"gripper link fault ({', '.join(link)}): {command.mode} refused")
        try:
            if not fb.enabled or fb.faults:  # a new command is what re-arms the axis after a fault
                self.controller.enable()
                self._deferred = (command, time.monotonic() + ENABLE_TIMEOUT_S)
                return
            self.grip.command(command, fb, time.monotonic())
            log.info("gripper command", extra={"command_id": command.command_id, "mode": command.mode})
        except (CommandRefused, DriverError) as exc:
            self._refuse(command, str(exc))

    def safety_stop(self, reason: str) -> None:
        """The safety latch closed: keep the grip, stop moving fingers, forget a deferred command,
        and send the hold at once."""
        self._deferred = None
        fb = self.controller.feedback()
        self.grip.safe_hold(fb)
        if fb.enabled and not fb.faults:
            self._send(self.grip.step(fb, time.monotonic(), 0.0))

    def tick(self, dt: float) -> GripperState:
        """One control period: read feedback, step the grip, send its output; the state."""
        now = time.monotonic()
        fb = self.feedback = self.controller.feedback()
        if not self._armed and not fb.faults and fb.heartbeat_age_s < self.settings.heartbeat_timeout_s:
            self._armed = True  # once, at start: closed loop holds the fingers where they are
            self._guarded(self.controller.enable)
        if self._deferred is not None:
            command, deadline = self._deferred
            if fb.enabled and not fb.faults:
                self._deferred = None
                self._carry_out(command)
            elif now > deadline:
                self._deferred = None
                self._refuse(command, f"the axis did not enter closed loop within {ENABLE_TIMEOUT_S} s: {command.mode} refused")
        if fb.feedback_age_s > self.settings.feedback_timeout_s and not fb.faults:
            return self.grip.state(fb, self.now_ns())  # stale, in the link's grace after a stall: no new output on it
        out = self.grip.step(fb, now, dt)
        if fb.enabled:
            self._send(out)
        return self.grip.state(fb, self.now_ns())

    async def run(self, on_state: Callable[[GripperState], None], state_every: int = 1) -> None:
        """``tick`` at the control rate forever; ``on_state`` every ``state_every`` ticks."""
        period = 1.0 / self.settings.control_hz
        tick, next_t = 0, time.monotonic()
        while True:
            state = self.tick(period)
            if tick % state_every == 0:
                on_state(state)
            tick += 1
            next_t += period
            await asyncio.sleep(max(0.0, next_t - time.monotonic()))

    @staticmethod
    def _guarded(action, *args) -> None:
        try:
            action(*args)
        except DriverError as exc:
            log.warning(str(exc))

    def _send(self, out: Output) -> None:
        if out.mode == "velocity":
            self._guarded(self.controller.velocity, out.value, out.limit_a)
        elif out.mode == "current":
            self._guarded(self.controller.current, out.value, out.limit_a)
        elif math.isfinite(out.value):
            self._guarded(self.controller.position, out.value, out.limit_a)
