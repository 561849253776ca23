"""The twin's throughput: real-time factor and sensor rates as received by a subscriber in another
process, and the CPU the twin process uses (target: at most one core on this 2-core machine).

Runs a router and ``python -m services.sim`` (the real service, default settings: physics 500 Hz,
camera 640x480 RGB-D at 30 Hz, lidar 40 Hz, joint state 100 Hz), subscribes here, measures for
``--seconds``. The last line is one JSON object; ``*_ratio`` compares each rate with its target.
Usage: ``.venv/bin/python bench/sim.py [--seconds 10] [--seed 0]``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.stack import router_and  # noqa: E402
from common.bus import Bus, BusConfig, keys  # noqa: E402

TARGETS = {"camera_hz": 30.0, "lidar_hz": 40.0, "joint_state_hz": 100.0, "realtime_factor": 1.0}


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def measure(config: BusConfig, seconds: float, twin_pid: int) -> dict:
    async with await Bus.open(config, retry_until_s=10) as bus:
        subs = {
            "camera_hz": bus.subscribe(keys.SIM_CAMERA, policy="fifo", depth=256, camera="wrist"),
            "lidar_hz": bus.subscribe(keys.SIM_LIDAR, policy="fifo", depth=1024),
            "joint_state_hz": bus.subscribe(keys.SIM_ARM_STATE, policy="fifo", depth=4096),
        }
        clock = bus.subscribe(keys.SIM_CLOCK, policy="fifo", depth=4096)
        first = await subs["camera_hz"].recv(timeout_s=60)  # the twin is up and rendering
        await asyncio.sleep(2.0)  # warm-up
        for sub in (*subs.values(), clock):
            while sub._channel.get_nowait() is not None:
                pass
        start_counts = {k: s.received for k, s in subs.items()}
        cpu0, t0 = cpu_seconds(twin_pid), time.monotonic()
        ticks = []
        deadline = t0 + seconds
        while (left := deadline - time.monotonic()) > 0:
            try:
                ticks.append(await clock.recv(timeout_s=left))
            except TimeoutError:
                break
        elapsed = time.monotonic() - t0
        cpu = cpu_seconds(twin_pid) - cpu0
        frame = await subs["camera_hz"].recv(timeout_s=5)
    rates = {k: (s.received - start_counts[k]) / elapsed for k, s in subs.items()}
    sim_span = (ticks[-1].sim_time_ns - ticks[0].sim_time_ns) / 1e9 if len(ticks) > 1 else 0.0
    wall_span = (ticks[-1].stamp_ns - ticks[0].stamp_ns) / 1e9 if len(ticks) > 1 else 1.0
    return {**rates, "realtime_factor": sim_span / wall_span, "twin_cpu_cores": cpu / elapsed,
            "frame_shape": list(frame.color.shape), "depth_valid_fraction": float((frame.depth > 0).mean()),
            "first_frame_seq": first.sequence}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    with router_and(["services.sim", "--set", f"seed={args.seed}"]) as (port, (twin,)):
        config = BusConfig(robot="bench", connect=(f"tcp/127.0.0.1:{port}",))
        res = asyncio.run(measure(config, args.seconds, twin.pid))
    report = {k: round(v, 3) if isinstance(v, float) else v for k, v in res.items()}
    for key, target in TARGETS.items():
        report[f"{key}_ratio"] = round(res[key] / target, 3)
    report["targets_met"] = {
        "realtime_factor>=1.0": res["realtime_factor"] >= 0.99,
        "camera_hz>=30": res["camera_hz"] >= 29.5, "lidar_hz>=40": res["lidar_hz"] >= 39.5,
        "joint_state_hz>=100": res["joint_state_hz"] >= 99.0, "twin_cpu_cores<=1": res["twin_cpu_cores"] <= 1.0,
    }
    report.update(seconds=args.seconds, seed=args.seed, cpus=os.cpu_count())
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
