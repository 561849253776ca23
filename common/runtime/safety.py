"""What every actuator service (motion, base, gripper) obeys: the safety latch, fail-safe.

:class:`SafetyGate` says whether the service may move its actuator. It may not while the latch
(``safety/state``, owned by the safety service) is engaged, when no state has come for
``timeout_s`` on this process's clock (the safety service or the bus is down or frozen), or when
none has come yet since start. An ``EStop`` sample on ``safety/estop``, or one that fails to
decode, stops the service at once, without waiting for the safety service's round trip, and keeps
it stopped until the safety service's own state has said "engaged" since (it has latched it): a
release can only come from the latch.

The moment the gate closes it calls ``on_stop(reason)`` once: the service's halt, zero or hold,
sent to its driver right away. Reopening moves nothing: the service waits for a new goal or
command (ISO 3691-4: no automatic restart).
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections.abc import Callable

from common.bus import Bus, BusConfig, keys
from common.errors import DecodeError
from common.schemas import EStop, SafetyReleaseRequest, SafetyReleaseResponse, SafetyState
from common.schemas.codec import decode

log = logging.getLogger("mobigrasp.safety")

STATE_TIMEOUT_S = 0.3
"""No ``safety/state`` for this long (6 missed at 20 Hz) on the receiving service's clock: stopped."""
FIRST_SAFETY_STATE_S = 3.0
"""An actuator service waits this long at start for the latch before it declares itself alive."""


class SafetyGate:
    """The latch as one actuator service sees it. Run :meth:`estops` and :meth:`states` as tasks
    and call :meth:`check` from the control loop each period (it notices a state gone stale)."""

    def __init__(self, bus: Bus, on_stop: Callable[[str], None], *, timeout_s: float = STATE_TIMEOUT_S,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        self._bus = bus
        self._on_stop = on_stop
        self.timeout_s = timeout_s
        self._monotonic = monotonic
        self.state: SafetyState | None = None
        self._state_at = 0.0
        self._checked_at = monotonic()
        self._resumed_at = self._checked_at
        self._direct: str | None = None  # an e-stop seen on safety/estop that the latch has not confirmed yet
        self._reason: str | None = "no safety state yet"
        self._first = asyncio.Event()
        self.stops = 0
        """How often the gate closed (each one called ``on_stop``)."""
        self.releases = 0
        """How often it opened again: a consumer that remembers this number knows whether a release
        came in between (a goal accepted before a stop must not carry on after the release)."""

    # ------------------------------------------------------------------ what the service asks
    @property
    def stopped(self) -> str | None:
        """Why the actuator must stay stopped now, or None when it may move."""
        return self._reason

    def check(self) -> str | None:
        """Re-judge the staleness of the state; call every control period. Returns :attr:`stopped`."""
        now = self._monotonic()
        if now - self._checked_at > self.timeout_s:  # this process stalled: what came meanwhile is not read yet
            self._resumed_at = now
        self._checked_at = now
        self._update(now)
        return self._reason

    async def first_state(self, timeout_s: float) -> None:
        """Wait until the latch has been heard once, at most ``timeout_s`` (a service declares
        itself alive after this, so "alive" means it knows whether it may move)."""
        try:
            await asyncio.wait_for(self._first.wait(), timeout_s)
        except TimeoutError:
            log.warning("no safety state within %g s: stopped until one comes", timeout_s)

    # ------------------------------------------------------------------ tasks
    async def states(self) -> None:
        async for state in self._bus.subscribe(keys.SAFETY_STATE, policy="latest"):
            self.state, self._state_at = state, self._monotonic()
            self._first.set()
            if state.engaged:
                self._direct = None  # the latch has it now
            self._update(self._state_at)

    async def estops(self) -> None:
        """Engage at once on any sample on ``safety/estop`` that engages, or fails to decode."""
        with self._bus.subscribe_raw(keys.ESTOP.key(self._bus.robot), policy="fifo", depth=64) as raw:
            async for sample in raw:
                try:
                    estop = decode(sample.payload, EStop, key=sample.key)
                except DecodeError as exc:
                    self._direct = f"an e-stop sample that does not decode ({exc.field or 'payload'}): engaged"
                    log.error("undecodable e-stop sample: stopping (fail-safe)", extra={"error": str(exc)[:300]})
                else:
                    if not estop.engaged:
                        continue  # only the safety service's latch releases
                    self._direct = f"e-stop engaged by {estop.source}" + (f": {estop.reason}" if estop.reason else "")
                self._update(self._monotonic())

    # ------------------------------------------------------------------ the judgement
    def _judge(self, now: float) -> str | None:
        if self._direct is not None:
            return self._direct
        state = self.state
        if state is None:
            return "no safety state yet"
        quiet = now - max(self._state_at, self._resumed_at)
        if quiet > self.timeout_s:
            return f"no safety state for {quiet:.2f} s (the safety service or the bus is down)"
        if state.engaged:
            return f"e-stop engaged by {state.by}" + (f": {state.reason}" if state.reason else "")
        return None

    def _update(self, now: float) -> None:
        reason = self._judge(now)
        was = self._reason
        self._reason = reason
        if reason is not None and was is None:
            self.stops += 1
            log.error("stopped: %s", reason)
            self._on_stop(reason)
        elif reason is None and was is not None:
            self.releases += 1
            log.warning("safety released (was: %s); nothing moves until a new goal or command", was)


def start_gate(service, on_stop: Callable[[str], None]) -> SafetyGate:
    """A :class:`SafetyGate` for ``service`` (a :class:`~common.runtime.service.Service`), its
    two tasks started in the service's task group."""
    gate = SafetyGate(service.bus, on_stop, timeout_s=service.settings.safety_timeout_s)
    service.tasks.create_task(gate.states(), name="safety-state")
    service.tasks.create_task(gate.estops(), name="safety-estop")
    return gate




async def request_release(bus: Bus, requester: str, reason: str, wait_s: float = 5.0) -> SafetyReleaseResponse:
    """Ask the safety service to release the latch (the deliberate step that starts work), waiting
    up to ``wait_s`` for it to be up. The request is stamped on the safety service's own clock (the
    twin's in sim deployments), read off its latest ``safety/state``. The answer says whether it
    released and, if not, why; ``TimeoutError`` when no safety service is there."""
    states = bus.subscribe(keys.SAFETY_STATE, policy="latest")
    try:
        state = await states.recv(timeout_s=wait_s)
    except TimeoutError:
        raise TimeoutError(f"no safety service on {bus.robot} within {wait_s:g} s (no safety/state)") from None
    finally:
        states.close()
    at = time.monotonic()
    request = SafetyReleaseRequest(stamp_ns=state.stamp_ns + int((time.monotonic() - at) * 1e9), requester=requester, reason=reason)
    return await bus.query(keys.SAFETY_RELEASE, request)


def release_blocking(config: BusConfig, requester: str, reason: str, wait_s: float = 30.0) -> SafetyReleaseResponse:
    """:func:`request_release` from synchronous code (test and benchmark launchers), on a bus
    session of its own in a thread of its own. Raises ``RuntimeError`` when refused."""
    out: list = []

    async def ask() -> None:
        async with await Bus.open(config, retry_until_s=wait_s) as bus:
            out.append(await request_release(bus, requester, reason, wait_s))

    def run() -> None:
        try:
            asyncio.run(ask())
        except BaseException as exc:  # handed to the caller's thread
            out.append(exc)

    thread = threading.Thread(target=run, name="safety-release")
    thread.start()
    thread.join()
    if isinstance(out[0], BaseException):
        raise out[0]
    if not out[0].released:
        raise RuntimeError(f"the safety service refused the release: {out[0].reason}")
    return out[0]
