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
from typing import Any, Generic, Literal, TypeVar

T = TypeVar("T")


class RawSample:
    """What a subscriber received, before decoding: the key, the bytes and the zenoh encoding.
    ``deleted`` is True for a DELETE sample (a liveliness token going away, for instance).

    It wraps the zenoh sample and reads it lazily on the event loop, so the zenoh thread only hands
    it over; ``zbytes`` is zenoh's own buffer, which a relay can publish again without a copy."""

    __slots__ = ("_sample", "_payload", "deleted")

    def __init__(self, sample: Any, deleted: bool = False) -> None:
        self._sample = sample
        self._payload: bytes | None = None
        self.deleted = deleted

    @property
    def key(self) -> str:
        return str(self._sample.key_expr)

    @property
    def encoding(self) -> str:
        return str(self._sample.encoding)

    @property
    def zbytes(self) -> Any:
        return self._sample.payload

    @property
    def payload(self) -> bytes:
        if self._payload is None:
            self._payload = self._sample.payload.to_bytes()
        return self._payload


class ChannelClosed(Exception):
    """The channel was closed while waiting (the subscription was undeclared)."""


def _expire(waiter: asyncio.Future[None]) -> None:
    if not waiter.done():
        waiter.set_result(None)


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

    async def get(self, timeout_s: float | None = None) -> T:
        """The next item; ``TimeoutError`` after ``timeout_s``; ``ChannelClosed`` once closed and
        empty. (A timer on the waiter, not ``asyncio.wait_for``: no task per call.)"""
        if self._items:
            return self._items.popleft()
        if self._closed:
            raise ChannelClosed
        waiter = self._loop.create_future()
        self._waiter = waiter
        timer = self._loop.call_later(timeout_s, _expire, waiter) if timeout_s is not None else None
        try:
            await waiter
        finally:
            self._waiter = None
            if timer is not None:
                timer.cancel()
        if self._items:
            return self._items.popleft()
        if self._closed:
            raise ChannelClosed
        raise TimeoutError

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
