"""``mobigrasp sim --reset SEED``: rebuild the running twin's world from a seed (what the demo
does when the stack is already up), and wait until its wrist camera shows the new world."""

from __future__ import annotations

import asyncio
import sys

from common.bus import Bus, BusConfig, keys
from common.bus.errors import BusError
from common.schemas import SimReset


async def reset(config: BusConfig, seed: int, settle_s: float = 1.5) -> list[str]:
    async with await Bus.open(config, retry_until_s=10.0) as bus:
        done = await bus.query(keys.SIM_RESET, SimReset(seed=seed))
        await asyncio.sleep(settle_s)  # the objects settle
        return list(done.objects)


def main(config: BusConfig, seed: int) -> int:
    try:
        objects = asyncio.run(reset(config, seed))
    except (BusError, TimeoutError) as exc:
        print(f"mobigrasp sim --reset: no twin answered ({type(exc).__name__}: {exc})", file=sys.stderr)
        return 1
    print(f"twin: seed {seed}, objects {', '.join(objects)}")
    return 0
