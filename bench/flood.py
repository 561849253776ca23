"""Motion's control period under a flood of large samples, measured from outside.

The stack as deployed in the twin (router, sim, motion, and the safety service that
``bench/stack.py`` starts and releases for an actuator service), the arm kept moving: joint targets A and B
alternately every ``--switch-s`` at a low speed scale, so it reverses before it arrives. A
subscriber process of its own timestamps each ``arm/applied`` setpoint (one per control cycle while
moving) in zenoh's callback; the control period is the inter-arrival time of consecutive
``sequence`` numbers. Intervals that follow a setpoint at rest (a move that ended, a controlled
stop, restarted by the next command) are not periods and are counted as ``restarts``; sequence
numbers never received are ``applied_missed``.

Two phases in the same run: ``--seconds`` with no flood (the baseline), then ``--seconds`` of
``--size-mb`` MB of random bytes at ``--hz`` on each of ``--keys`` (names in
``tests/support/flood.py``: ``command``, ``estop``, ``arm_state``, ``ping``, ``nobody``; ``estop``
is left out by default because a malformed e-stop halts the arm by design).
``control_period_p99_ms`` for both and their ratio (target: flooded p99 < 20 ms);
``motion_rss_growth_mb`` (target < 100): motion's peak VmRSS during the flood minus its VmRSS just
before. Usage: ``.venv/bin/python bench/flood.py [--seconds 10] [--hz 100] [--size-mb 1]
[--keys command,arm_state,ping,nobody]``; progress on stderr, the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from bench import stack  # noqa: E402
from common.bus import Bus, BusConfig, keys, now_ns  # noqa: E402
from common.schemas import ArmCommand  # noqa: E402
from tests.support.flood import MOTION_KEYS, flood, rss_mb  # noqa: E402
from tests.support.stack import wait_alive  # noqa: E402

ROBOT = "bench"
TARGETS = ((0.3, 0.5, 0.9, 1.3, -0.4), (-0.6, 0.2, 1.2, 1.4, 0.8))  # both pass motion's pre-execution check
AT_REST_RAD_S = 1e-6


def progress(*args: object) -> None:
    print(*args, file=sys.stderr, flush=True)


def bus_config(port: int) -> BusConfig:
    return BusConfig(robot=ROBOT, connect=(f"tcp/127.0.0.1:{port}",))


# ---------------------------------------------------------------- the subscriber process


def record_applied(port: int, ready, stop, conn) -> None:
    """Timestamp every ``arm/applied`` sample in zenoh's callback (decoded only at the end), until
    ``stop``; send back [(arrival monotonic ns, sequence, peak |velocity|)]."""
    import zenoh

    from common.schemas import JointSetpoint
    from common.schemas.codec import decode

    arrivals: list[tuple[int, bytes]] = []
    session = zenoh.open(bus_config(port).to_zenoh())
    sub = session.declare_subscriber(keys.ARM_APPLIED.key(ROBOT), zenoh.handlers.Callback(
        lambda s: arrivals.append((time.monotonic_ns(), s.payload.to_bytes())), indirect=False))
    ready.set()
    stop.wait(600)
    sub.undeclare()
    session.close()
    out = []
    for t_ns, raw in arrivals:
        sp = decode(raw, JointSetpoint)
        out.append((t_ns, sp.sequence, max((abs(v) for v in sp.velocity), default=0.0)))
    conn.send(out)


def periods(samples: list[tuple[int, int, float]], t0_ns: int, t1_ns: int) -> dict:
    """Control-period statistics of the samples that arrived in [t0, t1)."""
    window = [s for s in samples if t0_ns <= s[0] < t1_ns]
    dts, missed, restarts = [], 0, 0
    for (ta, qa, va), (tb, qb, _) in zip(window, window[1:]):
        if qb != qa + 1:
            missed += max(0, qb - qa - 1)
            continue
        if va < AT_REST_RAD_S:
            restarts += 1
            continue
        dts.append((tb - ta) / 1e6)
    arr = np.asarray(dts) if dts else np.asarray([np.nan])
    return {"cycles": len(dts), "p50_ms": round(float(np.percentile(arr, 50)), 2), "p99_ms": round(float(np.percentile(arr, 99)), 2),
            "max_ms": round(float(arr.max()), 2), "applied_missed": missed, "restarts": restarts}


# ---------------------------------------------------------------- this process


async def keep_moving(bus: Bus, switch_s: float, speed_scale: float) -> None:
    commands = bus.publisher(keys.ARM_COMMAND)
    i = 0
    while True:
        commands.put(ArmCommand(stamp_ns=now_ns(), command_id=f"flood-{i}", mode="joints", joint_target=TARGETS[i % 2],
                                speed_scale=speed_scale))
        i += 1
        await asyncio.sleep(switch_s)


async def measure(port: int, motion_pid: int, args: argparse.Namespace) -> dict:
    targets = [MOTION_KEYS[name] for name in args.keys.split(",")]
    async with await Bus.open(bus_config(port), retry_until_s=10) as bus:
        for name in ("sim", "motion"):
            await wait_alive(bus, name, timeout_s=60)
        await bus.subscribe(keys.JOINT_STATE, policy="latest").recv(timeout_s=20)
        progress("stack up")
        applied = bus.subscribe(keys.ARM_APPLIED, policy="latest")
        mover = asyncio.ensure_future(keep_moving(bus, args.switch_s, args.speed_scale))
        try:
            try:
                await applied.recv(timeout_s=10)
            except TimeoutError:
                if mover.done():
                    mover.result()  # the commands could not be sent: say why
                raise RuntimeError("the arm does not move: no arm/applied within 10 s (motion refuses the commands? "
                                   "MOBIGRASP_BENCH_LOGS=dir keeps its log)") from None
            applied.close()
            await asyncio.sleep(1.0)  # under way
            t0 = time.monotonic_ns()
            quiet = await flood(bus, [], hz=args.hz, seconds=args.seconds, watch_pids=(motion_pid,))  # RSS only
            t1 = time.monotonic_ns()
            progress(f"baseline done; flooding {args.keys} with {args.size_mb:g} MiB at {args.hz:g} Hz for {args.seconds:g} s")
            loud = await flood(bus, targets, payload_bytes=int(args.size_mb * (1 << 20)), hz=args.hz, seconds=args.seconds,
                               watch_pids=(motion_pid,))
            t2 = time.monotonic_ns()
            after_mb = rss_mb(motion_pid)
        finally:
            mover.cancel()
        await bus.publish(keys.ARM_COMMAND, ArmCommand(stamp_ns=now_ns(), command_id="flood-halt", mode="halt"))
    return {"windows_ns": (t0, t1, t2), "quiet": quiet, "loud": loud, "rss_after_mb": after_mb, "targets": len(targets)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=10.0, help="length of each phase, s")
    parser.add_argument("--hz", type=float, default=100.0, help="flood rate per key, Hz")
    parser.add_argument("--size-mb", type=float, default=1.0, help="flood sample size, MiB")
    parser.add_argument("--keys", default="command,arm_state,ping,nobody", help=f"flooded keys, of {','.join(MOTION_KEYS)}")
    parser.add_argument("--switch-s", type=float, default=0.5, help="the arm's target switches between A and B this often, s")
    parser.add_argument("--speed-scale", type=float, default=0.3, help="the commands' speed scale (slow enough never to arrive)")
    args = parser.parse_args()
    if unknown := set(args.keys.split(",")) - set(MOTION_KEYS):
        parser.error(f"unknown keys {sorted(unknown)}")

    services = [["services.sim", "--set", "seed=0", "--set", "camera_hz=0", "--set", "lidar_hz=0"], ["services.motion"]]
    ctx = mp.get_context("spawn")
    with stack.router_and(*services, robot=ROBOT) as (port, procs):  # and the safety service, released
        motion = next(p for p, argv in zip(procs, services) if argv[0] == "services.motion")
        ready, stop = ctx.Event(), ctx.Event()
        receiver, sender = ctx.Pipe(duplex=False)
        recorder = ctx.Process(target=record_applied, args=(port, ready, stop, sender), daemon=True)
        recorder.start()
        try:
            if not ready.wait(30):
                raise TimeoutError("the arm/applied recorder did not start")
            res = asyncio.run(measure(port, motion.pid, args))
        finally:
            stop.set()
        samples = receiver.recv() if receiver.poll(30) else []
        recorder.join(5)
        alive = motion.poll() is None
    t0, t1, t2 = res["windows_ns"]
    base, loud = periods(samples, t0, t1), periods(samples, t1, t2)
    quiet, flooded, pid = res["quiet"], res["loud"], motion.pid
    growth = flooded.growth_mb(pid)
    report = {
        "control_period_p99_ms": {"baseline": base["p99_ms"], "flooded": loud["p99_ms"]},
        "control_period_p99_ratio": round(loud["p99_ms"] / base["p99_ms"], 3),
        "control_period_p50_ms": {"baseline": base["p50_ms"], "flooded": loud["p50_ms"]},
        "control_period_max_ms": {"baseline": base["max_ms"], "flooded": loud["max_ms"]},
        "motion_rss_growth_mb": round(growth, 1), "motion_rss_growth_baseline_mb": round(quiet.growth_mb(pid), 1),
        "motion_rss_mb": {"before": round(flooded.start_rss_mb[pid], 1), "peak": round(flooded.peak_rss_mb[pid], 1),
                          "after": round(res["rss_after_mb"], 1)},
        "cycles": {"baseline": base["cycles"], "flooded": loud["cycles"]},
        "applied_missed": {"baseline": base["applied_missed"], "flooded": loud["applied_missed"]},
        "restarts": {"baseline": base["restarts"], "flooded": loud["restarts"]},
        "flood": {"keys": args.keys, "size_mb": args.size_mb, "hz": args.hz, "sent": flooded.sent,
                  "achieved_hz_per_key": round(flooded.sent / res["targets"] / flooded.seconds, 1)},
        "motion_alive": alive, "seconds": args.seconds,
        "targets_met": {"flooded_p99_ms<20": loud["p99_ms"] < 20, "motion_rss_growth_mb<100": growth < 100},
    }
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
