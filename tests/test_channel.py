"""The zenoh-thread-to-loop hand-off (``common.bus.channel.Channel``) in one process: bounded on the
pushing side whatever the rate, at most one wake-up pending on the loop, counters that add up, the
order and the newest kept by each policy. No timing is asserted: what is counted is buffered
items and callbacks scheduled on the loop."""

from __future__ import annotations

import asyncio
import threading

import pytest

from common.bus.channel import Channel, ChannelClosed

FLOOD = 10_000


class CountingLoop:
    """Counts the callbacks a channel schedules from other threads on the running loop."""

    def __init__(self, loop: asyncio.AbstractEventLoop, monkeypatch: pytest.MonkeyPatch) -> None:
        self.scheduled = 0
        real = loop.call_soon_threadsafe

        def counting(callback, *args, **kwargs):
            self.scheduled += 1
            return real(callback, *args, **kwargs)

        monkeypatch.setattr(loop, "call_soon_threadsafe", counting)


def push_from_thread(channel: Channel[int], items: range) -> None:
    """Push ``items`` from another thread and wait for it: the loop is blocked all along."""
    thread = threading.Thread(target=lambda: [channel.push_threadsafe(i) for i in items])
    thread.start()
    thread.join()


def drain(channel: Channel[int]) -> list[int]:
    out = []
    while (item := channel.get_nowait()) is not None:
        out.append(item)
    return out


@pytest.mark.parametrize("policy, kept", [("fifo", 16), ("latest", 1)])
async def test_a_flood_while_the_loop_is_blocked_stays_in_the_channel_with_one_wake_up(policy, kept, monkeypatch):
    loop = asyncio.get_running_loop()
    counter = CountingLoop(loop, monkeypatch)
    channel: Channel[int] = Channel(loop, policy, depth=16)
    consumer = asyncio.ensure_future(channel.get())
    await asyncio.sleep(0)  # the consumer now waits in get()
    ready_before = len(loop._ready)  # type: ignore[attr-defined]

    push_from_thread(channel, range(FLOOD))

    assert len(channel) == kept  # bounded on the pushing side, the loop never ran
    assert counter.scheduled == 1  # one wake-up for the waiting consumer, not one per item
    assert len(loop._ready) - ready_before == 1  # type: ignore[attr-defined]
    first = await consumer
    rest = drain(channel)
    assert [first, *rest] == list(range(FLOOD - kept, FLOOD))  # the newest, in order
    assert channel.received == FLOOD == 1 + len(rest) + channel.dropped


async def test_a_flood_with_nobody_waiting_schedules_nothing(monkeypatch):
    loop = asyncio.get_running_loop()
    counter = CountingLoop(loop, monkeypatch)
    latest: Channel[int] = Channel(loop, "latest")
    fifo: Channel[int] = Channel(loop, "fifo", depth=3)
    push_from_thread(latest, range(FLOOD))
    push_from_thread(fifo, range(FLOOD))
    assert counter.scheduled == 0
    assert await latest.get() == FLOOD - 1 and latest.dropped == FLOOD - 1 and latest.received == FLOOD
    assert [await fifo.get() for _ in range(3)] == [FLOOD - 3, FLOOD - 2, FLOOD - 1] and fifo.dropped == FLOOD - 3
    assert latest.get_nowait() is None and fifo.get_nowait() is None


async def test_a_waiting_consumer_wakes_on_a_push_from_a_thread():
    loop = asyncio.get_running_loop()
    channel: Channel[str] = Channel(loop, "fifo")
    consumer = asyncio.ensure_future(channel.get(timeout_s=30))
    await asyncio.sleep(0)
    threading.Thread(target=channel.push_threadsafe, args=("hello",)).start()
    assert await consumer == "hello"
    assert channel.received == 1 and channel.dropped == 0


async def test_close_wakes_a_waiter_and_what_was_buffered_is_still_taken():
    loop = asyncio.get_running_loop()
    channel: Channel[int] = Channel(loop, "fifo")
    waiter = asyncio.ensure_future(channel.get())
    await asyncio.sleep(0)
    channel.close()
    with pytest.raises(ChannelClosed):
        await waiter
    other: Channel[int] = Channel(loop, "fifo")
    other.push_threadsafe(1)
    other.close()
    other.push_threadsafe(2)  # after close: ignored, not counted
    assert await other.get() == 1 and other.received == 1
    with pytest.raises(ChannelClosed):
        await other.get()
    assert other.closed and other.policy == "fifo"


async def test_get_times_out_when_nothing_comes():
    channel: Channel[int] = Channel(asyncio.get_running_loop(), "latest")
    with pytest.raises(TimeoutError):
        await channel.get(timeout_s=0.01)
    channel.push_threadsafe(5)  # a wake-up left behind by the waiter that timed out is harmless
    assert await channel.get(timeout_s=0.01) == 5


async def test_fifo_loses_nothing_when_the_consumer_keeps_up():
    loop = asyncio.get_running_loop()
    depth, count = 4, 2_000
    channel: Channel[int] = Channel(loop, "fifo", depth=depth)
    room = threading.Semaphore(depth)  # the producer never gets more than depth items ahead

    def producer() -> None:
        for i in range(count):
            room.acquire()
            channel.push_threadsafe(i)

    thread = threading.Thread(target=producer)
    thread.start()
    got = []
    for _ in range(count):
        got.append(await channel.get(timeout_s=30))
        room.release()
    thread.join()
    assert got == list(range(count)) and channel.dropped == 0 and channel.received == count


async def test_a_spurious_wake_up_waits_again():
    # The item that woke the consumer was taken by get_nowait before the consumer ran: get goes
    # back to waiting instead of returning nothing or raising.
    loop = asyncio.get_running_loop()
    channel: Channel[int] = Channel(loop, "fifo")
    consumer = asyncio.ensure_future(channel.get(timeout_s=30))
    await asyncio.sleep(0)
    push_from_thread(channel, range(1))
    assert channel.get_nowait() == 0  # before the wake-up runs
    await asyncio.sleep(0)
    await asyncio.sleep(0)
    assert not consumer.done()
    channel.push_threadsafe(1)
    assert await consumer == 1
