"""The safety service process: the one owner of the e-stop latch.

Anyone engages it with an ``EStop`` on ``safety/estop``; a sample there that fails to decode
engages it too (fail-safe), and so does an ``EStop`` with a suspect stamp (logged). An ``EStop``
with ``engaged`` False releases nothing: the only release is a ``safety/release`` request, refused
while the arm, the base or the gripper still reports motion or a teleop command is not zero, and
logged with who asked. ``safety/state`` goes out on every change and at ``publish_hz``; the
actuator services stop when it says engaged or stops coming (``common/runtime/safety.py``).

This is the software layer. The robot's hard-wired emergency stop circuit (the mushroom button
cutting the drives' power through a safety relay) is hardware and stays so: this service neither
replaces it nor is it a safety-rated function (no SIL/PL claim).
"""

from __future__ import annotations

import asyncio
import logging
import time
from typing import TypeVar

from common.bus import keys
from common.errors import DecodeError
from common.runtime.freshness import stamp_problem
from common.runtime.service import Service
from common.schemas import EStop, GripperState, JointState, Odometry, SafetyReleaseRequest, SafetyReleaseResponse, SafetyState, VelocityCommand
from common.schemas.codec import decode
from services.safety.config import SafetySettings
from services.safety.latch import Latch, LatchFile, Limits, start_latch, what_moves

T = TypeVar("T")

log = logging.getLogger("mobigrasp.safety")


class SafetyService(Service[SafetySettings]):
    """The e-stop latch: engaged by anyone, released only on request while nothing moves."""

    name = "safety"
    settings_type = SafetySettings

    async def run(self) -> None:
        s = self.settings
        self.file = LatchFile(s.state_dir / f"{self.bus.robot}.json")
        self.latch: Latch = start_latch(self.file.load(), self.clock.now_ns())
        self.file.save(self.latch)
        log.warning("started engaged", extra={"by": self.latch.by, "reason": self.latch.reason})
        self.limits = Limits(s.arm_moving_rad_s, s.base_moving_m_s, s.base_turning_rad_s, s.gripper_moving_m_s)
        self._sequence = 0
        self._state_pub = self.bus.publisher(keys.SAFETY_STATE)
        self.latest: dict[str, tuple[object, float]] = {}
        for name, topic in (("arm", keys.JOINT_STATE), ("base", keys.ODOMETRY), ("gripper", keys.GRIPPER_STATE), ("teleop", keys.CMD_VEL)):
            self.tasks.create_task(self._follow(name, self.bus.subscribe(topic, policy="latest")), name=f"watch-{name}")
        self.tasks.create_task(self._estops(), name="estops")
        self.bus.serve(keys.SAFETY_RELEASE, self._release)
        self.tasks.create_task(self._publish_loop(), name="state")

    # ------------------------------------------------------------------ the state
    def _snapshot(self) -> SafetyState:
        latch = self.latch
        return SafetyState(stamp_ns=self.clock.now_ns(), sequence=self._sequence, engaged=latch.engaged, since_ns=latch.since_ns,
                           by=latch.by, reason=latch.reason, latch_sequence=latch.latch_sequence, publish_hz=self.settings.publish_hz)

    def _publish(self) -> None:
        self._state_pub.put(self._snapshot())
        self._sequence += 1

    async def _publish_loop(self) -> None:
        period = 1.0 / self.settings.publish_hz
        next_t = time.monotonic()
        while True:
            self._publish()
            latch = self.latch
            self.set_health("ready", f"ENGAGED by {latch.by}: {latch.reason}" if latch.engaged else f"released by {latch.by}")
            next_t = max(next_t + period, time.monotonic() - period)  # after a stall: on with the rate, no burst
            await asyncio.sleep(max(0.0, next_t - time.monotonic()))

    def engage(self, by: str, reason: str) -> None:
        if self.latch.engage(by, reason, self.clock.now_ns()):
            self._publish()  # first: every actuator stops on it; then keep it
            log.error("E-STOP engaged", extra={"by": by, "reason": reason})
            self.file.save(self.latch)

    # ------------------------------------------------------------------ engaging
    async def _estops(self) -> None:
        s = self.settings
        with self.bus.subscribe_raw(keys.ESTOP.key(self.bus.robot), policy="fifo", depth=256) as raw:
            async for sample in raw:
                try:
                    estop = decode(sample.payload, EStop, key=sample.key)
                except DecodeError as exc:
                    log.error("an e-stop sample that does not decode: engaging (fail-safe)", extra={"error": str(exc)[:300]})
                    self.engage("safety", f"undecodable e-stop sample ({exc.field or 'payload'})")
                    continue
                if not estop.engaged:
                    log.warning("an e-stop with engaged=false releases nothing: the release is a safety/release request",
                                extra={"source": estop.source})
                    continue
                suspect = stamp_problem(estop.stamp_ns, self.clock.now_ns(), s.estop_max_age_s, what="e-stop")
                if suspect:
                    log.warning("%s: engaging anyway", suspect, extra={"source": estop.source})
                self.engage(estop.source, estop.reason or "e-stop")

    async def _follow(self, name: str, sub) -> None:
        async for message in sub:
            self.latest[name] = (message, time.monotonic())

    def _fresh(self, name: str, window_s: float, kind: type[T]) -> T | None:
        """The newest ``name`` message if it is younger than ``window_s``, else None."""
        entry = self.latest.get(name)
        if entry is None or time.monotonic() - entry[1] >= window_s:
            return None
        message = entry[0]
        if not isinstance(message, kind):  # run() subscribes each name to its own topic: a bug, never bad input
            raise TypeError(f"safety: the {name} state is a {type(message).__name__}, not a {kind.__name__}")
        return message

    # ------------------------------------------------------------------ releasing
    async def _release(self, request: SafetyReleaseRequest) -> SafetyReleaseResponse:
        s = self.settings
        refused = stamp_problem(request.stamp_ns, self.clock.now_ns(), s.release_max_age_s, what="release request")
        if refused is None and self.latch.engaged:
            arm = self._fresh("arm", s.state_fresh_s, JointState)
            base = self._fresh("base", s.state_fresh_s, Odometry)
            gripper = self._fresh("gripper", s.state_fresh_s, GripperState)
            teleop = self._fresh("teleop", s.teleop_window_s, VelocityCommand)
            moving = what_moves(self.limits, arm, base, gripper, teleop)
            if moving:
                refused = "still moving: " + "; ".join(moving)
        if refused is not None:
            log.warning("release refused", extra={"requester": request.requester, "why": refused})
            return self._response(False, refused)
        if not self.latch.engaged:
            return self._response(True, "it was not engaged")
        was = f"engaged by {self.latch.by}: {self.latch.reason}"
        self.latch.release(request.requester, request.reason or "released", self.clock.now_ns())
        self.file.save(self.latch)
        self._publish()
        log.warning("e-stop released", extra={"requester": request.requester, "reason": request.reason, "was": was})
        return self._response(True, f"released (was {was})")

    def _response(self, released: bool, reason: str) -> SafetyReleaseResponse:
        state = self._snapshot()
        return SafetyReleaseResponse(stamp_ns=state.stamp_ns, released=released, reason=reason[:1024], state=state)
