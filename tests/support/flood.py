"""A flood of large samples onto the bus, and a process's resident memory: the rig of the
bounded hand-off's end-to-end test and benchmark (``tests/test_bus_flood.py``, ``bench/flood.py``)."""

from __future__ import annotations

import asyncio
import os
import time
from dataclasses import dataclass, field
from typing import Any

from common.bus import Bus, keys


def rss_mb(pid: int) -> float:
    """Resident memory of process ``pid`` now, in MiB (``VmRSS`` of ``/proc/<pid>/status``)."""
    with open(f"/proc/{pid}/status") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise ProcessLookupError(pid)


MOTION_KEYS: dict[str, tuple[Any, dict[str, str]]] = {
    "command": (keys.ARM_COMMAND, {}),
    "estop": (keys.ESTOP, {}),
    "arm_state": (keys.SIM_ARM_STATE, {}),
    "ping": (keys.PROBE_PING, {"service": "motion"}),
    "nobody": (keys.CAMERA_RGBD, {"camera": "nobody"}),
}
"""Keys the motion service decodes (its commands, the e-stop, the twin's arm state, its probe
pings) and one nobody subscribes to, by name: (topic, key parts)."""


@dataclass
class FloodReport:
    sent: int = 0
    seconds: float = 0.0
    start_rss_mb: dict[int, float] = field(default_factory=dict)
    peak_rss_mb: dict[int, float] = field(default_factory=dict)

    def growth_mb(self, pid: int) -> float:
        """How far ``pid``'s resident memory rose above where it was when the flood began, MiB."""
        return self.peak_rss_mb[pid] - self.start_rss_mb[pid]


async def flood(bus: Bus, targets: list[tuple[Any, dict[str, str]]], *, payload_bytes: int = 1 << 20, hz: float = 100.0,
                seconds: float = 5.0, watch_pids: tuple[int, ...] = ()) -> FloodReport:
    """Publish ``payload_bytes`` of random bytes on every target ``hz`` times a second for
    ``seconds`` (no targets: just watch), with each topic's own QoS (a command key blocks when congested, as a real
    publisher would); the peak RSS of ``watch_pids`` is read every tick. The bytes are garbage
    under the topic's encoding: a receiver that decodes them drops them as malformed."""
    payload = os.urandom(payload_bytes)
    publishers = [bus.publisher(topic, **parts) for topic, parts in targets]
    start = {pid: rss_mb(pid) for pid in watch_pids}
    report = FloodReport(start_rss_mb=start, peak_rss_mb=dict(start))
    period = 1.0 / hz
    t0 = next_t = time.monotonic()
    while next_t - t0 < seconds:
        for pub in publishers:
            pub.put_bytes(payload)
            report.sent += 1
        for pid in watch_pids:
            report.peak_rss_mb[pid] = max(report.peak_rss_mb[pid], rss_mb(pid))
        next_t += period
        await asyncio.sleep(max(0.0, next_t - time.monotonic()))
    report.seconds = time.monotonic() - t0
    return report
