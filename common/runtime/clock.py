"""Where a service takes its time from: the wall clock on a robot, the twin's clock in sim
deployments (as ROS's use_sim_time), so that timeouts and rates stay right when this machine is
too busy for the twin to keep real time."""

from __future__ import annotations

import asyncio
import time

from common.bus import Bus, keys
from common.schemas import SimClock


class WallClock:
    """Nanoseconds since the epoch, from the system clock."""

    source = "wall"

    def now_ns(self) -> int:
        return time.time_ns()

    async def wait_ready(self, timeout_s: float) -> None:
        return None


class SimTimeClock:
    """Follows ``mg/<robot>/sim/clock``: the last sim time received, advanced between ticks at
    the twin's measured real-time factor. Before the first tick ``now_ns`` is 0."""

    source = "sim"

    def __init__(self, bus: Bus) -> None:
        self._sub = bus.subscribe(keys.SIM_CLOCK, policy="latest")
        self._sim_ns = 0
        self._received = 0.0
        self._rate = 1.0
        self._ready = asyncio.Event()
        self.resets = 0
        """How often sim time jumped back (a twin reset); code that keeps sim timestamps checks it."""

    async def follow(self) -> None:
        async for tick in self._sub:
            self.update(tick)

    def update(self, tick: SimClock) -> None:
        if tick.sim_time_ns < self._sim_ns:  # the twin was reset: time starts again
            self.resets += 1
        self._sim_ns, self._received = tick.sim_time_ns, time.monotonic()
        self._rate = min(max(tick.realtime_factor, 0.0), 10.0) if not tick.paused else 0.0
        self._ready.set()

    def now_ns(self) -> int:
        if not self._ready.is_set():
            return 0
        return self._sim_ns + int((time.monotonic() - self._received) * self._rate * 1e9)

    async def wait_ready(self, timeout_s: float) -> None:
        """Until the first tick arrives (``TimeoutError`` if the twin is not running)."""
        await asyncio.wait_for(self._ready.wait(), timeout_s)


async def bus_clock(bus: Bus, wait_s: float = 0.5) -> WallClock | SimTimeClock:
    """The robot's clock as seen from a tool (the CLI): the twin's when a twin is ticking on this
    bus (sim deployments run every service on it), else the wall clock. Stamps and deadlines a tool
    sends must be on the clock the services check them against."""
    clock = SimTimeClock(bus)
    try:
        tick = await clock._sub.recv(timeout_s=wait_s)
    except TimeoutError:
        clock._sub.close()
        return WallClock()
    clock.update(tick)
    bus.loop.create_task(clock.follow())
    return clock
