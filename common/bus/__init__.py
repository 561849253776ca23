"""Zenoh plumbing: keys, configuration, the async Bus, actions and the router."""

from common.bus.channel import RawSample
from common.bus.config import BusConfig
from common.bus.errors import BusConnectError, BusError, GoalRejected, QueryTimeout, RemoteError
from common.bus.session import Bus, Publisher, Subscription, now_ns

__all__ = [
    "Bus", "BusConfig", "BusConnectError", "BusError", "GoalRejected", "Publisher", "QueryTimeout",
    "RawSample", "RemoteError", "Subscription", "now_ns",
]
