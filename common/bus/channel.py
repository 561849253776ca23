"""The hand-off from zenoh's threads to the asyncio loop, with explicit buffering.

Zenoh calls our callbacks on its own threads. ``Channel.push`` is the only thing they do: copy the
payload and schedule one ``call_soon_threadsafe``. On the loop side a channel is either
``latest`` (one slot, newer replaces older: streams and setpoints) or ``fifo`` (bounded queue that
drops the oldest when full and counts it: commands and events), zenoh-python's RingChannel vs
FifoChannel, but awaitable.
"""

from __future__ import annotations

import asyncio
from collections import deque
from dataclasses import dataclass
from typing import Generic, Literal, TypeVar

T = TypeVar("T")


@dataclass(frozen=True, slots=True)
class RawSample:
    """What a subscriber received, before decoding: the key, the bytes and the zenoh encoding.
    ``deleted`` is True for a DELETE sample (a liveliness token going away, for instance)."""

    key: str
    payload: bytes
    encoding: str
    deleted: bool = False


class ChannelClosed(Exception):
    """The channel was closed while waiting (the subscription was undeclared)."""


class Channel(Generic[T]):
    """An awaitable buffer filled from foreign threads."""

    def __init__(self, loop: asyncio.AbstractEventLoop, policy: Literal["latest", "fifo"], depth: int = 16) -> None:
        if depth < 1:
            raise ValueError("depth must be >= 1")
        self._loop = loop
        self._items: deque[T] = deque(maxlen=1 if policy == "latest" else depth)
        self._waiter: asyncio.Future[None] | None = None
        self._closed = False
        self.policy = policy
        self.received = 0
        self.dropped = 0
        """Samples overwritten before the consumer took them (expected for ``latest``)."""

    # -- zenoh thread side
    def push_threadsafe(self, item: T) -> None:
        try:
            self._loop.call_soon_threadsafe(self._push, item)
        except RuntimeError:  # loop closed during shutdown: nothing left to deliver to
            pass

    # -- loop side
    def _push(self, item: T) -> None:
        if self._closed:
            return
        self.received += 1
        if len(self._items) == self._items.maxlen:
            self.dropped += 1
        self._items.append(item)
        waiter = self._waiter
        if waiter is not None and not waiter.done():
            waiter.set_result(None)

    async def get(self) -> T:
        while not self._items:
            if self._closed:
                raise ChannelClosed
            self._waiter = self._loop.create_future()
            try:
                await self._waiter
            finally:
                self._waiter = None
        return self._items.popleft()

    def get_nowait(self) -> T | None:
        return self._items.popleft() if self._items else None

    def close(self) -> None:
        self._closed = True
        waiter = self._waiter
        if waiter is not None and not waiter.done():
            waiter.set_result(None)

    @property
    def closed(self) -> bool:
        return self._closed
