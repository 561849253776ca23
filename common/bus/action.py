"""The action pattern for long work (grasp, navigate): goal accepted or rejected, a feedback
stream, a status stream, one result, and cancel.

Keys under an :class:`~common.bus.keys.Action` ``A``: ``A/goal/<id>`` (query, goal ->
GoalResponse), ``A/cancel/<id>`` (query, CancelRequest -> CancelResponse), ``A/feedback/<id>``,
``A/status/<id>`` and ``A/result/<id>`` (published). The client subscribes to the last three before
sending the goal, so nothing is missed. A server publishes the result before the terminal status,
and the status says whether there is a result (``has_result``).
"""

from __future__ import annotations

import asyncio
import logging
import uuid
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass, field
from typing import Generic, TypeVar

from common.bus.errors import BusError, GoalRejected
from common.bus.keys import Action
from common.bus.session import Bus, Subscription, now_ns
from common.errors import DecodeError
from common.schemas import ActionStatus, CancelRequest, CancelResponse, GoalResponse, Message
from common.schemas.action import TERMINAL_STATES, ActionState
from common.schemas.codec import decode
from common.schemas.types import clip

log = logging.getLogger("mobigrasp.action")

MAX_GOAL_HORIZON_NS = 60_000_000_000
"""A goal deadline further ahead than this is refused: the sender's clock is not the robot's."""

G = TypeVar("G", bound=Message)
F = TypeVar("F", bound=Message)
R = TypeVar("R", bound=Message)


class GoalFailed(BusError):
    """A goal ended without a result (aborted by an error, or canceled by force)."""

    def __init__(self, goal_id: str, state: str, detail: str) -> None:
        self.goal_id = goal_id
        self.state = state
        self.detail = detail
        super().__init__(f"goal {goal_id} {state}: {detail}")


@dataclass
class GoalContext(Generic[G, F]):
    """What an action's ``execute`` gets: the goal, a way to send feedback, and the cancel flag.
    ``execute`` should watch ``cancel_requested`` and return a result for a controlled stop."""

    goal_id: str
    goal: G
    _server: "ActionServer" = field(repr=False)
    cancel_requested: asyncio.Event = field(default_factory=asyncio.Event)

    async def feedback(self, message: F) -> None:
        await self._server._bus.publish(self._server.action.feedback_topic, message, goal_id=self.goal_id)


class ActionServer(Generic[G, F, R]):
    """Serves one action. ``execute(ctx)`` runs each accepted goal and returns its result;
    ``check(goal)`` may return a reason to reject it. At most ``max_active`` goals run at once (a
    robot arm does one grasp at a time); more are rejected as busy. A canceled goal whose
    ``execute`` has not returned after ``cancel_grace_s`` is stopped by force."""

    def __init__(
        self,
        bus: Bus,
        action: Action[G, F, R],
        execute: Callable[[GoalContext[G, F]], Awaitable[R]],
        *,
        check: Callable[[G], str | None] | None = None,
        max_active: int = 1,
        cancel_grace_s: float = 2.0,
        clock_ns: Callable[[], int] = now_ns,
    ) -> None:
        self._bus = bus
        self.action = action
        self._execute = execute
        self._check = check
        self._max_active = max_active
        self._cancel_grace_s = cancel_grace_s
        self._clock_ns = clock_ns
        self._active: dict[str, tuple[GoalContext[G, F], asyncio.Task[None]]] = {}
        self._goals = bus.serve_wildcard(action.goal_query, self._on_goal)
        self._cancels = bus.serve_wildcard(action.cancel_query, self._on_cancel)

    @property
    def active_goals(self) -> list[str]:
        return list(self._active)

    async def _status(self, goal_id: str, state: ActionState, detail: str = "", has_result: bool = False) -> None:
        status = ActionStatus(stamp_ns=now_ns(), goal_id=goal_id, state=state, detail=clip(detail), has_result=has_result)
        await self._bus.publish(self.action.status_topic, status, goal_id=goal_id)

    async def _on_goal(self, goal: G, key: str) -> GoalResponse:
        goal_id = key.rsplit("/", 1)[-1]
        reason = None
        if goal_id in self._active:
            reason = f"goal id {goal_id} is already running"
        elif len(self._active) >= self._max_active:
            reason = f"busy: goal {next(iter(self._active))} is running"
        elif (late := self._late(goal)) is not None:
            reason = late
        elif self._check is not None:
            reason = self._check(goal)
        if reason:
            log.info("goal rejected", extra={"goal_id": goal_id, "reason": reason})
            return GoalResponse(stamp_ns=now_ns(), goal_id=goal_id, accepted=False, reason=clip(reason))
        ctx: GoalContext[G, F] = GoalContext(goal_id=goal_id, goal=goal, _server=self)
        task = self._bus.loop.create_task(self._run(ctx))
        self._active[goal_id] = (ctx, task)
        return GoalResponse(stamp_ns=now_ns(), goal_id=goal_id, accepted=True)

    def _late(self, goal: G) -> str | None:
        """A goal type with a ``deadline_ns`` must carry one, and arrive before it."""
        if "deadline_ns" not in type(goal).model_fields:
            return None
        deadline = getattr(goal, "deadline_ns")
        if deadline is None:
            return "the goal carries no deadline_ns (send it with ActionClient, on the robot's clock)"
        now = self._clock_ns()
        if now > deadline:
            return f"the goal arrived {(now - deadline) / 1e9:.3f} s after its deadline"
        if deadline - now > MAX_GOAL_HORIZON_NS:
            return f"the goal's deadline is {(deadline - now) / 1e9:.1f} s ahead (at most {MAX_GOAL_HORIZON_NS / 1e9:g} s: a wrong clock?)"
        return None

    async def _run(self, ctx: GoalContext[G, F]) -> None:
        goal_id = ctx.goal_id
        try:
            await self._status(goal_id, "accepted")
            await self._status(goal_id, "executing")
            try:
                result = await self._execute(ctx)
            except asyncio.CancelledError:
                await asyncio.shield(self._status(goal_id, "canceled", "stopped by force"))
                raise
            except Exception as exc:
                log.exception("action failed", extra={"goal_id": goal_id})
                await self._status(goal_id, "aborted", f"{type(exc).__name__}: {exc}")
                return
            try:
                await self._bus.publish(self.action.result_topic, result, goal_id=goal_id)
            except Exception as exc:  # a result that cannot be sent: the goal still ends, aborted
                log.exception("action result not sent", extra={"goal_id": goal_id})
                await self._status(goal_id, "aborted", f"result not sent: {type(exc).__name__}: {exc}")
                return
            final: ActionState = "canceled" if ctx.cancel_requested.is_set() else "succeeded"
            await self._status(goal_id, final, has_result=True)
        finally:
            self._active.pop(goal_id, None)

    async def _on_cancel(self, request: CancelRequest, key: str) -> CancelResponse:
        goal_id = key.rsplit("/", 1)[-1]
        entry = self._active.get(goal_id)
        if entry is None:
            return CancelResponse(stamp_ns=now_ns(), goal_id=goal_id, accepted=False, reason="no such running goal")
        ctx, task = entry
        if not ctx.cancel_requested.is_set():
            ctx.cancel_requested.set()
            await self._status(goal_id, "canceling", request.reason)
            self._bus.loop.call_later(self._cancel_grace_s, lambda: task.done() or task.cancel())
        return CancelResponse(stamp_ns=now_ns(), goal_id=goal_id, accepted=True)

    async def close(self) -> None:
        """Cancel every running goal (by force) and stop serving."""
        self._goals.close()
        self._cancels.close()
        tasks = [task for _, task in self._active.values()]
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)


class GoalHandle(Generic[F, R]):
    """A goal sent by :class:`ActionClient`: its feedback, status, result, and cancel."""

    def __init__(self, client: "ActionClient", goal_id: str, feedback: Subscription[F], status: Subscription[ActionStatus], result: Subscription[R]) -> None:
        self.goal_id = goal_id
        self._client = client
        self._feedback = feedback
        self._status = status
        self._result = result
        self.state = "accepted"
        self.statuses: list[ActionStatus] = []
        self._terminal: asyncio.Task[ActionStatus] = client._bus.loop.create_task(self._watch_status())

    async def _watch_status(self) -> ActionStatus:
        async for status in self._status:
            self.statuses.append(status)
            self.state = status.state
            if status.state in TERMINAL_STATES:
                return status
        raise GoalFailed(self.goal_id, self.state, "status stream closed")

    async def feedback(self) -> AsyncIterator[F]:
        """Feedback messages as they come, until the goal ends."""
        while not self._terminal.done():
            nxt = asyncio.ensure_future(self._feedback.recv())
            await asyncio.wait({nxt, self._terminal}, return_when=asyncio.FIRST_COMPLETED)
            if nxt.done():
                yield nxt.result()
            else:
                nxt.cancel()
        while (raw := self._feedback._channel.get_nowait()) is not None:
            try:
                yield decode(raw.payload, self._feedback.topic.message, key=raw.key)
            except DecodeError:
                continue

    async def result(self, timeout_s: float | None = None) -> R:
        """Wait for the result. Raises :class:`GoalFailed` if the goal ended without one, and
        ``TimeoutError`` after ``timeout_s``."""
        status = await asyncio.wait_for(asyncio.shield(self._terminal), timeout_s)
        try:
            if not status.has_result:
                raise GoalFailed(self.goal_id, status.state, status.detail)
            return await self._result.recv(timeout_s=5.0)
        finally:
            self.close()

    async def cancel(self, reason: str = "", timeout_s: float = 2.0) -> CancelResponse:
        """Ask the server to stop this goal (a controlled stop)."""
        request = CancelRequest(stamp_ns=now_ns(), goal_id=self.goal_id, reason=clip(reason))
        return await self._client._bus.query(self._client.action.cancel_query, request, timeout_s=timeout_s, goal_id=self.goal_id)

    def close(self) -> None:
        for sub in (self._feedback, self._status, self._result):
            sub.close()
        if not self._terminal.done():
            self._terminal.cancel()


class ActionClient(Generic[G, F, R]):
    """Sends goals to an :class:`ActionServer`."""

    def __init__(self, bus: Bus, action: Action[G, F, R], clock_ns: Callable[[], int] = now_ns) -> None:
        self._bus = bus
        self.action = action
        self._clock_ns = clock_ns
        """The robot's clock as the server reads it (a service's ``self.clock.now_ns``; the twin's
        time in sim deployments, see ``common.runtime.clock.bus_clock``)."""

    async def send_goal(self, goal: G, *, goal_id: str | None = None, timeout_s: float = 2.0) -> GoalHandle[F, R]:
        """Send ``goal``; returns its handle once accepted. Raises :class:`GoalRejected` with the
        server's reason, or :class:`~common.bus.errors.QueryTimeout` if no server answers."""
        goal_id = goal_id or uuid.uuid4().hex[:16]
        if "deadline_ns" in type(goal).model_fields and getattr(goal, "deadline_ns") is None:
            goal = goal.model_copy(update={"deadline_ns": self._clock_ns() + int(timeout_s * 1e9)})
        feedback = self._bus.subscribe(self.action.feedback_topic, goal_id=goal_id)
        status = self._bus.subscribe(self.action.status_topic, goal_id=goal_id)
        result = self._bus.subscribe(self.action.result_topic, goal_id=goal_id)
        handle: GoalHandle[F, R] = GoalHandle(self, goal_id, feedback, status, result)
        try:
            response = await self._bus.query(self.action.goal_query, goal, timeout_s=timeout_s, goal_id=goal_id)
        except BaseException:
            handle.close()
            raise
        if not response.accepted:
            handle.close()
            raise GoalRejected(self.action.key(self._bus.robot), response.reason)
        return handle


class StartedGoals:
    """The goals one requester (the console, voice) started, from the moment each is reserved,
    before it is sent. A cancel reaches a goal still on its way (sent, its acceptance not back
    yet) the moment the server accepts it: an operator's "cancel" said right after "go" is never
    lost to the round trip."""

    def __init__(self) -> None:
        self.sending: dict[str, str | None] = {}
        """Goals reserved or sent and not yet accepted: the reason to cancel each one on
        acceptance, else None."""
        self.running: dict[str, GoalHandle] = {}
        """Goals accepted and not yet forgotten (see :meth:`forget`)."""

    def __bool__(self) -> bool:
        return bool(self.sending or self.running)

    def reserve(self, goal_id: str | None = None) -> str:
        """Count a goal as started now, before its task runs; returns its id."""
        goal_id = goal_id or uuid.uuid4().hex[:16]
        self.sending[goal_id] = None
        return goal_id

    async def send(self, client: "ActionClient[G, F, R]", goal: G, goal_id: str, timeout_s: float = 2.0) -> GoalHandle[F, R]:
        """Send a reserved goal (raises what :meth:`ActionClient.send_goal` raises). One that a
        :meth:`cancel_sending` reached on its way is cancelled as soon as it is accepted; a cancel that
        gets no answer is logged, and the handle still returned."""
        self.sending.setdefault(goal_id, None)
        try:
            handle = await client.send_goal(goal, goal_id=goal_id, timeout_s=timeout_s)
        finally:
            reason = self.sending.pop(goal_id, None)
        self.running[goal_id] = handle
        if reason is not None:
            try:
                await handle.cancel(reason)
            except (BusError, TimeoutError) as exc:
                log.warning("could not cancel a goal cancelled on its way", extra={"goal_id": goal_id, "reason": str(exc) or type(exc).__name__})
        return handle

    def cancel_sending(self, reason: str) -> None:
        """Mark every goal still on its way to be cancelled on acceptance, with ``reason``."""
        for goal_id in self.sending:
            self.sending[goal_id] = reason

    def forget(self, goal_id: str) -> None:
        self.sending.pop(goal_id, None)
        self.running.pop(goal_id, None)
