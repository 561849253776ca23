"""A device played from a test: a service's sim driver fed at the device's rate from the test's
own bus session, with no twin (the frozen-sensor tests of vision and base)."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
from collections.abc import AsyncIterator, Callable


@contextlib.asynccontextmanager
async def playing(step: Callable[[int], None], rate_hz: float) -> AsyncIterator[None]:
    """Call ``step(i)`` (i = 1, 2, ...: it publishes sample i) at ``rate_hz`` while the block runs."""

    async def play() -> None:
        for i in itertools.count(1):
            step(i)
            await asyncio.sleep(1.0 / rate_hz)

    task = asyncio.create_task(play(), name="device-feed")
    try:
        yield
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
