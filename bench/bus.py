"""Bus round trips: our layer (``common.bus``) against raw zenoh-python, in the same run.

Topology as deployed: a zenoh router hosted from Python in its own process on a free loopback
port, a ``pong`` process, and this process as ``ping``; ping and pong are clients of the router
(``--mode peer``: peers that connect directly once the router's gossip introduced them). Multicast
scouting is off; nothing is sent anywhere but 127.0.0.1.

One message in flight; ping publishes, pong echoes on another key, ping receives:

  small        our layer, typed: a ``Probe`` of 64 bytes encoded, ``Bus.publish`` ->
               ``Subscription.recv``; pong decodes it and encodes it again (4 codec passes).
  raw_small    raw zenoh, the same 64 bytes: callbacks; pong's callback puts straight back,
               ping waits on a ``threading.Event``.
  frame        our layer, a 640x480 RGB-D frame encoded once (JPEG q90 + lossless depth),
               carried as bytes: ``Publisher.put_bytes`` -> ``next_raw``; pong relays the
               received buffer (``put_bytes(raw.zbytes)``, no copy).          -> frame_rtt_ms
  raw_frame    raw zenoh, the same frame bytes.
  frame_typed  our layer, typed frames end to end (ping encodes, pong decodes and encodes, ping
               decodes).                                                      -> frame_rtt_typed_ms

Variants run in interleaved blocks (order rotated each round) after a warm-up. The frame codec's
own cost (encode + decode) is measured in this process with no traffic. Usage:
``.venv/bin/python bench/bus.py [--n 2000] [--frames 200] [--mode client|peer]``; the last line is
one JSON object.

``--tls``: the same measurement on a router that speaks TLS only, with client certificates
(mutual TLS, certificates from ``mobigrasp security init`` in a temporary folder), against plain
TCP in the same run (TCP, TLS, TCP, TLS: the ratios average the two of each).
``tls_small_rtt_ratio`` and ``tls_frame_ratio`` compare our layer's round trips; the router's ACL
is left off there, so the ratios are TLS's own cost.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import socket
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from common.bus import Bus, BusConfig, keys  # noqa: E402
from common.bus.session import qos  # noqa: E402
from common.schemas import Probe, RGBDFrame  # noqa: E402
from common.schemas.codec import decode, encode  # noqa: E402
from common.testing import sample_rgbd_frame  # noqa: E402
from tests.support.stack import free_port  # noqa: E402

ROBOT = "bench"
TIMEOUT_S = 2.0
# Our keys and the raw ones: the declared topics, with instance parts of their own.
OURS = {"small": (keys.PROBE_PING, keys.PROBE_PONG, {"service": "bench"}),
        "frame": (keys.CAMERA_RGBD, keys.CAMERA_RGBD, None)}
CAMERA = {"ours": ("bench-ping", "bench-pong"), "typed": ("bench-tping", "bench-tpong"), "raw": ("bench-rping", "bench-rpong")}


def small_probe(seq: int, pad: int | None = None) -> Probe:
    """A probe that encodes to exactly 64 bytes (sequence kept in 0x100..0xffff: 3 bytes)."""
    if pad is None:
        pad = 64 - len(encode(small_probe(seq, 0)))
    return Probe(stamp_ns=1 << 62, sequence=0x100 + seq % 0xFE00, origin="", payload=b"\0" * pad)


def bus_config(port: int, mode: str, tls_dir: str | None = None) -> BusConfig:
    if tls_dir is None:
        return BusConfig(robot=ROBOT, mode=mode, connect=(f"tcp/127.0.0.1:{port}",))
    from common import security

    return BusConfig(robot=ROBOT, mode=mode, connect=(f"tls/127.0.0.1:{port}",),
                     zenoh_overrides={"transport/link/tls": security.client_tls(Path(tls_dir), "tools")})


def event_loop_factory():
    try:
        import uvloop
    except ImportError:
        return None
    return uvloop.new_event_loop


# ------------------------------------------------------------------------------- child processes


def run_router(port: int, stop, tls_dir: str | None = None) -> None:
    from common import security
    from common.bus.router import open_router

    if tls_dir is None:
        config = BusConfig(robot=ROBOT, mode="router", listen=(f"tcp/127.0.0.1:{port}",))
    else:
        config = BusConfig(robot=ROBOT, mode="router", listen=(f"tls/127.0.0.1:{port}",),
                           zenoh_overrides={"transport/link/tls": security.router_tls(Path(tls_dir))})
    session = open_router(config)
    stop.wait(300)
    session.close()


def run_pong(port: int, mode: str, ready, stop, tls_dir: str | None = None) -> None:
    import zenoh

    config = bus_config(port, mode, tls_dir)
    raw = zenoh.open(config.to_zenoh())
    raw_subs = []
    for ping_key, pong_key, topic in (
        (keys.PROBE_PING.key(ROBOT, service="bench-raw"), keys.PROBE_PONG.key(ROBOT, service="bench-raw"), keys.PROBE_PING),
        (keys.CAMERA_RGBD.key(ROBOT, camera=CAMERA["raw"][0]), keys.CAMERA_RGBD.key(ROBOT, camera=CAMERA["raw"][1]), keys.CAMERA_RGBD),
    ):
        pub = raw.declare_publisher(pong_key, **qos(topic))
        raw_subs.append(raw.declare_subscriber(ping_key, zenoh.handlers.Callback(lambda s, put=pub.put: put(s.payload), indirect=False)))

    async def main() -> None:
        async with await Bus.open(config) as bus:
            async def typed(sub, pub) -> None:
                async for message in sub:  # decode on the loop ...
                    pub.put(message)  # ... and encode again

            async def relay(sub, pub) -> None:
                async for sample in sub:
                    pub.put_bytes(sample.zbytes)

            tasks = [
                asyncio.ensure_future(typed(bus.subscribe(keys.PROBE_PING, policy="fifo", service="bench"),
                                            bus.publisher(keys.PROBE_PONG, service="bench"))),
                asyncio.ensure_future(relay(bus.subscribe_raw(keys.CAMERA_RGBD.key(ROBOT, camera=CAMERA["ours"][0])),
                                            bus.publisher(keys.CAMERA_RGBD, camera=CAMERA["ours"][1]))),
                asyncio.ensure_future(typed(bus.subscribe(keys.CAMERA_RGBD, policy="fifo", camera=CAMERA["typed"][0]),
                                            bus.publisher(keys.CAMERA_RGBD, camera=CAMERA["typed"][1]))),
            ]
            ready.set()
            while not stop.is_set():
                await asyncio.sleep(0.2)
            for t in tasks:
                t.cancel()

    with asyncio.Runner(loop_factory=event_loop_factory()) as runner:
        runner.run(main())
    for sub in raw_subs:
        sub.undeclare()
    raw.close()


# ------------------------------------------------------------------------------------ ping side


class RawPinger:
    """Raw zenoh ping: publish, wait for the echo on a threading.Event."""

    def __init__(self, session, ping_key: str, pong_key: str, topic) -> None:
        import zenoh

        self._event = threading.Event()
        self._pub = session.declare_publisher(ping_key, **qos(topic))
        self._sub = session.declare_subscriber(pong_key, zenoh.handlers.Callback(lambda s: self._event.set(), indirect=False))

    def round_trip(self, payload: bytes) -> int:
        self._event.clear()
        t0 = time.perf_counter_ns()
        self._pub.put(payload)
        if not self._event.wait(TIMEOUT_S):
            raise TimeoutError("raw echo lost")
        return time.perf_counter_ns() - t0


def percentiles(samples_ns: list[int]) -> tuple[float, float]:
    arr = np.asarray(samples_ns, dtype=np.float64)
    return float(np.percentile(arr, 50)), float(np.percentile(arr, 99))


async def measure(port: int, mode: str, n_small: int, n_frames: int, rounds: int, frame_bytes: bytes, frame: RGBDFrame,
                  tls_dir: str | None = None) -> dict:
    import zenoh

    config = bus_config(port, mode, tls_dir)
    async with await Bus.open(config) as bus:
        raw = zenoh.open(config.to_zenoh())
        raw_small = RawPinger(raw, keys.PROBE_PING.key(ROBOT, service="bench-raw"), keys.PROBE_PONG.key(ROBOT, service="bench-raw"), keys.PROBE_PING)
        raw_frame = RawPinger(raw, keys.CAMERA_RGBD.key(ROBOT, camera=CAMERA["raw"][0]), keys.CAMERA_RGBD.key(ROBOT, camera=CAMERA["raw"][1]), keys.CAMERA_RGBD)
        small_pub = bus.publisher(keys.PROBE_PING, service="bench")
        small_sub = bus.subscribe(keys.PROBE_PONG, policy="fifo", service="bench")
        frame_pub = bus.publisher(keys.CAMERA_RGBD, camera=CAMERA["ours"][0])
        frame_sub = bus.subscribe_raw(keys.CAMERA_RGBD.key(ROBOT, camera=CAMERA["ours"][1]))
        typed_pub = bus.publisher(keys.CAMERA_RGBD, camera=CAMERA["typed"][0])
        typed_sub = bus.subscribe(keys.CAMERA_RGBD, policy="fifo", camera=CAMERA["typed"][1])
        small_raw_bytes = encode(small_probe(0))
        assert len(small_raw_bytes) == 64, len(small_raw_bytes)

        async def ours_small(i: int) -> int:
            probe = small_probe(i)
            t0 = time.perf_counter_ns()
            small_pub.put(probe)
            echo = await small_sub.recv(TIMEOUT_S)
            dt = time.perf_counter_ns() - t0
            if echo.sequence != probe.sequence:
                raise RuntimeError("small echo out of order")
            return dt

        async def ours_frame(i: int) -> int:
            t0 = time.perf_counter_ns()
            frame_pub.put_bytes(frame_bytes)
            await frame_sub.next_raw(TIMEOUT_S)
            return time.perf_counter_ns() - t0

        async def ours_typed(i: int) -> int:
            t0 = time.perf_counter_ns()
            typed_pub.put(frame)
            await typed_sub.recv(TIMEOUT_S)
            return time.perf_counter_ns() - t0

        async def raw_small_rt(i: int) -> int:
            return raw_small.round_trip(small_raw_bytes)

        async def raw_frame_rt(i: int) -> int:
            return raw_frame.round_trip(frame_bytes)

        variants = {"small": (ours_small, n_small), "raw_small": (raw_small_rt, n_small),
                    "frame": (ours_frame, n_frames), "raw_frame": (raw_frame_rt, n_frames),
                    "frame_typed": (ours_typed, max(n_frames // 4, 10))}
        for fn, count in variants.values():  # warm-up, also waits for declarations to propagate
            for i in range(max(count // 10, 20)):
                for _ in range(50):
                    try:
                        await fn(i)
                        break
                    except TimeoutError:
                        continue
        samples: dict[str, list[int]] = {name: [] for name in variants}
        names = list(variants)
        for r in range(rounds):
            order = names[r % len(names):] + names[: r % len(names)]
            for name in order:
                fn, count = variants[name]
                for i in range(count // rounds):
                    samples[name].append(await fn(i))
        raw.close()
    return {name: percentiles(values) for name, values in samples.items()} | {"counts": {k: len(v) for k, v in samples.items()}}


def codec_cost(frame: RGBDFrame, repeats: int = 30) -> tuple[float, float, int]:
    data = encode(frame)
    decode(data, RGBDFrame)
    t_enc = t_dec = 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        data = encode(frame)
        t1 = time.perf_counter()
        decode(data, RGBDFrame)
        t_enc += t1 - t0
        t_dec += time.perf_counter() - t1
    return t_enc / repeats * 1e3, t_dec / repeats * 1e3, len(data)


def one_run(args, frame: RGBDFrame, frame_bytes: bytes, tls_dir: str | None) -> dict:
    """A router, a pong process and the measurement, on a free port (TLS with ``tls_dir``)."""
    ctx = mp.get_context("spawn")
    port = free_port()
    stop, ready = ctx.Event(), ctx.Event()
    router = ctx.Process(target=run_router, args=(port, stop, tls_dir), daemon=True)
    router.start()
    deadline = time.monotonic() + 20
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            break
        except OSError:
            if time.monotonic() > deadline:
                raise TimeoutError("router did not start") from None
            time.sleep(0.05)
    pong = ctx.Process(target=run_pong, args=(port, args.mode, ready, stop, tls_dir), daemon=True)
    pong.start()
    try:
        if not ready.wait(30):
            raise TimeoutError("pong did not start")
        with asyncio.Runner(loop_factory=event_loop_factory()) as runner:
            return runner.run(measure(port, args.mode, args.n, args.frames, args.rounds, frame_bytes, frame, tls_dir))
    finally:
        stop.set()
        for proc in (pong, router):
            proc.join(5)
            if proc.is_alive():
                proc.kill()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, default=2000, help="small round trips per variant")
    parser.add_argument("--frames", type=int, default=200, help="frame round trips per variant")
    parser.add_argument("--rounds", type=int, default=10, help="interleaved blocks per variant")
    parser.add_argument("--mode", choices=("client", "peer"), default="client")
    parser.add_argument("--tls", action="store_true", help="also over mutual TLS, against TCP in the same run")
    args = parser.parse_args()

    frame = sample_rgbd_frame(640, 480, seed=7)
    encode_ms, decode_ms, frame_len = codec_cost(frame)
    frame_bytes = encode(frame)

    parser_tls = args.tls
    if parser_tls and args.mode != "client":
        parser.error("--tls measures client mode (as deployed)")
    runs: list[tuple[str | None, dict]] = []
    tls_dir = None
    if parser_tls:
        import tempfile

        from common import security

        tls_dir = tempfile.mkdtemp(prefix="mg-bench-tls-")
        security.init(Path(tls_dir) / "s", ROBOT)
        tls_dir = str(Path(tls_dir) / "s")
    for which in ([None, tls_dir, None, tls_dir] if parser_tls else [None]):
        print(f"bench/bus: {'TLS' if which else 'TCP'} run", file=sys.stderr)
        runs.append((which, one_run(args, frame, frame_bytes, which)))
    res = runs[0][1]

    (small50, small99), (raw50, raw99) = res["small"], res["raw_small"]
    (frame50, frame99), (rawf50, rawf99) = res["frame"], res["raw_frame"]
    report = {
        "small_rtt_us": round(small50 / 1e3, 1), "raw_small_rtt_us": round(raw50 / 1e3, 1),
        "small_overhead_us": round((small50 - raw50) / 1e3, 1),
        "frame_rtt_ms": round(frame50 / 1e6, 3), "raw_frame_rtt_ms": round(rawf50 / 1e6, 3),
        "frame_ratio": round(frame50 / rawf50, 3),
        "frame_codec_ms": round(encode_ms + decode_ms, 2), "frame_encode_ms": round(encode_ms, 2),
        "frame_decode_ms": round(decode_ms, 2), "frame_bytes": frame_len,
        "frame_rtt_typed_ms": round(res["frame_typed"][0] / 1e6, 2),
        "small_rtt_p99_us": round(small99 / 1e3, 1), "raw_small_rtt_p99_us": round(raw99 / 1e3, 1),
        "frame_rtt_p99_ms": round(frame99 / 1e6, 3), "raw_frame_rtt_p99_ms": round(rawf99 / 1e6, 3),
        "mode": args.mode, "loop": "uvloop" if event_loop_factory() else "asyncio", "counts": res["counts"],
        "targets_met": {"small_overhead_us<=100": small50 - raw50 <= 100e3, "frame_ratio<=1.10": frame50 / rawf50 <= 1.10,
                        "frame_codec_ms<=10": encode_ms + decode_ms <= 10},
    }
    if args.tls:
        def mean_p50(variant: str, tls: bool) -> float:
            values = [r[variant][0] for which, r in runs if (which is not None) == tls]
            return sum(values) / len(values)

        report.update({
            "tls_small_rtt_us": round(mean_p50("small", True) / 1e3, 1), "tcp_small_rtt_us": round(mean_p50("small", False) / 1e3, 1),
            "tls_frame_rtt_ms": round(mean_p50("frame", True) / 1e6, 3), "tcp_frame_rtt_ms": round(mean_p50("frame", False) / 1e6, 3),
            "tls_small_rtt_ratio": round(mean_p50("small", True) / mean_p50("small", False), 3),
            "tls_frame_ratio": round(mean_p50("frame", True) / mean_p50("frame", False), 3),
            "tls_raw_small_ratio": round(mean_p50("raw_small", True) / mean_p50("raw_small", False), 3),
            "tls_raw_frame_ratio": round(mean_p50("raw_frame", True) / mean_p50("raw_frame", False), 3),
        })
        report["targets_met"]["tls_frame_ratio<=1.15"] = report["tls_frame_ratio"] <= 1.15
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
