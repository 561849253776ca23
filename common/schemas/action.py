"""The action protocol's own messages (goal answer, status, cancel), shared by every action."""

from __future__ import annotations

from typing import Literal

from common.schemas.message import Message
from common.schemas.types import Identifier, Stamp, Text

ActionState = Literal["accepted", "executing", "canceling", "succeeded", "aborted", "canceled"]
TERMINAL_STATES: frozenset[str] = frozenset({"succeeded", "aborted", "canceled"})


class GoalResponse(Message):
    """The server's answer to a goal: accepted (it will run) or rejected, with the reason."""

    SCHEMA = "GoalResponse"
    VERSION = 1

    stamp_ns: Stamp
    goal_id: Identifier
    accepted: bool
    reason: Text = ""


class ActionStatus(Message):
    """A goal's state change, published on the goal's status key."""

    SCHEMA = "ActionStatus"
    VERSION = 1

    stamp_ns: Stamp
    goal_id: Identifier
    state: ActionState
    detail: Text = ""
    has_result: bool = False
    """In a terminal state: whether a result message was published for the goal."""


class CancelRequest(Message):
    """Ask an action server to cancel a goal; it stops in a controlled way."""

    SCHEMA = "CancelRequest"
    VERSION = 1

    stamp_ns: Stamp
    goal_id: Identifier
    reason: Text = ""


class CancelResponse(Message):
    """The answer to a cancel request: whether the goal was running and is now being canceled."""

    SCHEMA = "CancelResponse"
    VERSION = 1

    stamp_ns: Stamp
    goal_id: Identifier
    accepted: bool
    reason: Text = ""
