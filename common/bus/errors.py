"""Errors of the bus layer."""

from __future__ import annotations

from common.errors import MobigraspError


class BusError(MobigraspError):
    """Base class of bus errors."""


class BusConnectError(BusError, ConnectionError):
    """The zenoh session could not be opened (no router reachable at the configured endpoints)."""


class QueryTimeout(BusError, TimeoutError):
    """No reply arrived within the timeout; ``key`` is what was queried."""

    def __init__(self, key: str, timeout_s: float) -> None:
        self.key = key
        self.timeout_s = timeout_s
        super().__init__(f"no reply on {key} within {timeout_s:.3g} s")


class RemoteError(BusError):
    """The queryable answered with an error (it names the cause); ``key`` is what was queried."""

    def __init__(self, key: str, message: str) -> None:
        self.key = key
        self.remote_message = message
        super().__init__(f"{key}: {message}")


class GoalRejected(BusError):
    """An action server refused a goal; ``reason`` says why."""

    def __init__(self, key: str, reason: str) -> None:
        self.key = key
        self.reason = reason
        super().__init__(f"goal on {key} rejected: {reason}")
