"""A flood of 1 MB samples at 100 Hz on every key the motion service decodes (and one nobody
decodes) leaves motion's memory bounded and motion alive and answering: the zenoh-thread hand-off
is bounded per subscription (``common/bus/channel.py``). Memory and liveness, not timing (that is
``bench/flood.py``)."""

from __future__ import annotations

import pytest

from common.bus import keys, now_ns
from common.schemas import Probe
from tests.support.flood import MOTION_KEYS, flood
from tests.support.stack import wait_alive

pytestmark = pytest.mark.slow

RSS_GROWTH_LIMIT_MB = 100  # the safety issue's bound for a 10 s flood; this one lasts 5 s


async def test_a_flood_of_large_samples_leaves_motion_bounded_and_answering(bus, procs):
    states = bus.subscribe(keys.JOINT_STATE, policy="latest")
    procs.start("-m", "services.sim", "--set", "seed=3", "--set", "camera_hz=0", "--set", "lidar_hz=0", name="sim")
    motion = procs.start("-m", "services.motion", name="motion")
    await wait_alive(bus, "sim", timeout_s=30)
    await wait_alive(bus, "motion", timeout_s=30)
    await states.recv(timeout_s=10)  # motion relays the twin's arm state: it runs
    report = await flood(bus, list(MOTION_KEYS.values()), payload_bytes=1 << 20, hz=100, seconds=5, watch_pids=(motion.pid,))

    assert motion.poll() is None, f"motion died under the flood: see {motion.log_path}"  # type: ignore[attr-defined]
    growth_mb = report.growth_mb(motion.pid)
    assert report.sent >= 5 * 100  # it flooded (the rate is the benchmark's to measure)
    assert growth_mb < RSS_GROWTH_LIMIT_MB, f"motion grew {growth_mb:.0f} MB under {report.sent} samples of 1 MB"
    echo = await bus.query(keys.PROBE_QUERY, Probe(stamp_ns=now_ns(), sequence=7), service="motion", timeout_s=10)
    assert echo.sequence == 7
    states._channel.get_nowait()  # empty the latest slot: the next state is one sent after the flood
    assert await states.recv(timeout_s=10)  # still relaying the twin's arm state
