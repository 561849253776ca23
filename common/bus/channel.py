"""The hand-off from zenoh's threads to the asyncio loop, with explicit buffering.

Zenoh calls our callbacks on its own threads. ``Channel.push_threadsafe`` is the only thing they do:
put the sample into the channel's bounded buffer and, only when the consumer waits and no wake-up
is pending yet, schedule one ``call_soon_threadsafe``. A channel is either ``latest`` (one slot,
newer replaces older: streams and setpoints) or ``fifo`` (bounded queue that drops the oldest when
full and counts it: commands and events), zenoh-python's RingChannel vs FifoChannel, but awaitable.
"""

from __future__ import annotations

import asyncio
import threading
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


_TIMED_OUT = object()


def _expire(waiter: asyncio.Future[object]) -> None:
    if not waiter.done():
        waiter.set_result(_TIMED_OUT)


class Channel(Generic[T]):
    """An awaitable buffer filled from foreign threads, bounded on the pushing side.

    ``push_threadsafe`` appends under a lock into the bounded deque itself (``latest``: the one
    slot is replaced; ``fifo``: the oldest goes when full, counted in ``dropped``), and asks the loop
    for a wake-up only when a consumer is waiting in ``get`` and no wake-up is already on its way.
    So whatever the rate, a channel holds at most ``depth`` items and has at most one callback
    pending on the loop: a flood costs its own buffer, not the loop's ready queue and the latency
    of everything else on it. One consumer per channel."""

    def __init__(self, loop: asyncio.AbstractEventLoop, policy: Literal["latest", "fifo"], depth: int = 16) -> None:
        if depth < 1:
            raise ValueError("depth must be >= 1")
        self._loop = loop
        self._lock = threading.Lock()  # guards everything below that both sides touch
        self._items: deque[T] = deque()
        self._depth = 1 if policy == "latest" else depth
        self._waiter: asyncio.Future[object] | None = None
        self._wake_pending = False
        self._closed = False
        self.policy = policy
        self.received = 0
        """Items pushed while open (taken, still buffered or dropped)."""
        self.dropped = 0
        """Items overwritten before the consumer took them (expected for ``latest``)."""

    # -- zenoh thread side
    def push_threadsafe(self, item: T) -> None:
        """Buffer ``item`` (any thread, the loop's included); never blocks on the loop."""
        evicted = None
        with self._lock:
            if self._closed:
                return
            self.received += 1
            if len(self._items) >= self._depth:
                evicted = self._items.popleft()
                self.dropped += 1
            self._items.append(item)
            wake = self._waiter is not None and not self._wake_pending
            if wake:
                self._wake_pending = True
        del evicted  # a 1 MB payload is freed here, outside the lock
        if wake:
            try:
                self._loop.call_soon_threadsafe(self._wake)
            except RuntimeError:  # loop closed during shutdown: nothing left to deliver to
                pass

    # -- loop side
    def _wake(self) -> None:
        with self._lock:
            self._wake_pending = False
            waiter = self._waiter
        if waiter is not None and not waiter.done():
            waiter.set_result(None)

    def _take(self) -> T | None:
        """The oldest item, or None; otherwise ``ChannelClosed`` once closed."""
        with self._lock:
            if self._items:
                return self._items.popleft()
            if self._closed:
                raise ChannelClosed
            return None

    async def get(self, timeout_s: float | None = None) -> T:
        """The next item; ``TimeoutError`` after ``timeout_s``; ``ChannelClosed`` once closed and
        empty. (A timer on the waiter, not ``asyncio.wait_for``: no task per call.)"""
        loop = self._loop
        deadline = None if timeout_s is None else loop.time() + timeout_s
        while True:
            waiter = loop.create_future()
            with self._lock:  # check and register in one step: a push in between would be missed
                if self._items:
                    return self._items.popleft()
                if self._closed:
                    raise ChannelClosed
                self._waiter = waiter
            timer = loop.call_at(deadline, _expire, waiter) if deadline is not None else None
            try:
                woke = await waiter
            finally:
                with self._lock:
                    self._waiter = None
                if timer is not None:
                    timer.cancel()
            if woke is _TIMED_OUT:
                item = self._take()
                if item is None:
                    raise TimeoutError
                return item
            # Otherwise woken by a push or by close; the item may be gone already (get_nowait on
            # the loop in between), then wait again.

    def get_nowait(self) -> T | None:
        with self._lock:
            return self._items.popleft() if self._items else None

    def close(self) -> None:
        """Stop buffering; a waiting ``get`` returns what is left, then raises ``ChannelClosed``."""
        with self._lock:
            self._closed = True
            waiter = self._waiter
        if waiter is not None and not waiter.done():
            waiter.set_result(None)

    @property
    def closed(self) -> bool:
        return self._closed

    def __len__(self) -> int:
        """Items buffered now."""
        return len(self._items)
