"""Bus latency benchmark: our layer (``common.bus.Bus``) against raw zenoh-python, in one run.

Topology (the deployed one by default): a zenoh router hosted from Python in its own process on a
free loopback port, and two more processes, ``ping`` and ``pong``, both clients of that router
(``--mode peer`` makes them peers that connect directly once the router's gossip introduced them).
Multicast scouting is off everywhere (``BusConfig.to_zenoh``); nothing is sent anywhere but
127.0.0.1.

Measured round trips (ping publishes, pong echoes on another key, ping receives), one in flight:

  small        our layer, typed: ``EStop`` (64 bytes encoded) published with ``Bus.publish``,
               received with ``Subscription.recv(timeout_s)``; pong decodes and re-encodes it.
  small_bytes  our layer, the same 64 bytes pre-encoded: ``Publisher.put_bytes`` /
               ``subscribe_raw`` (transport + hand-off, no codec).
  small_iter   as ``small`` but ping takes replies with ``async for`` (no ``wait_for`` per recv).
  small_tmo    as ``small_iter``, each reply bounded by ``asyncio.timeout`` (no extra task).
  raw_small    raw zenoh-python, the same 64 bytes: callbacks; pong's callback puts straight back;
               ping waits on a ``threading.Event``.
  frame_bytes  our layer, one 640x480 RGBDFrame encoded once (JPEG q90 + zstd depth), carried as
               bytes with ``put_bytes`` / ``subscribe_raw``.        -> ``frame_rtt_ms``
  frame_typed  our layer, typed ``RGBDFrame`` end to end: ping encodes, pong decodes + re-encodes,
               ping decodes (4 codec passes per round trip).      -> ``frame_rtt_typed_ms``
  raw_frame    raw zenoh-python, the same frame bytes.

``--diag`` adds raw-ping variants whose pong echoes with raw zenoh but copies the payload
(``copy``), hands it to the event loop first (``hop``), or both (``hopcopy``): they attribute our
layer's overhead to the copy, the thread hop and the rest.

Variants are run in interleaved blocks (order rotated every round) after a warm-up, timed with
``time.perf_counter_ns``. The frame codec's own cost (encode + decode) is measured in the parent
process, with no bus traffic running.

Usage: ``.venv/bin/python bench/bus.py [--n 2000] [--frames 200] [--mode client|peer]
[--loop auto|uvloop|asyncio] [--diag]``. The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import os
import socket
import sys
import threading
import time
import traceback
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from common.bus.config import BusConfig  # noqa: E402
from common.bus.keys import Topic  # noqa: E402
from common.schemas import CameraIntrinsics, EStop, JointState, RGBDFrame  # noqa: E402
from common.schemas.codec import decode, encode  # noqa: E402

ROBOT = "bench"
SMALL_BASE = 1 << 60  # stamp_ns = SMALL_BASE + seq: always an 8-byte uint, so the payload is 64 bytes
OVERALL_TIMEOUT_S = 150.0
REPLY_TIMEOUT_S = 2.0

# Our-layer keys. QoS mirrors the deployed declarations: small like ESTOP (realtime, express,
# block), frames like CAMERA_RGBD (interactive, drop); fifo so nothing is overwritten.
SMALL_PING = Topic("mg/{robot}/bench/ping/small", "bench: small ping", EStop, policy="fifo", depth=64, reliable_block=True, express=True, priority="realtime")
SMALL_PONG = Topic("mg/{robot}/bench/pong/small", "bench: small pong", EStop, policy="fifo", depth=64, reliable_block=True, express=True, priority="realtime")
SMALLB_PING = Topic("mg/{robot}/bench/ping/smallbytes", "bench: small ping, bytes", EStop, policy="fifo", depth=64, reliable_block=True, express=True, priority="realtime")
SMALLB_PONG = Topic("mg/{robot}/bench/pong/smallbytes", "bench: small pong, bytes", EStop, policy="fifo", depth=64, reliable_block=True, express=True, priority="realtime")
FRAME_PING = Topic("mg/{robot}/bench/ping/frame", "bench: frame ping", RGBDFrame, policy="fifo", depth=16, priority="interactive")
FRAME_PONG = Topic("mg/{robot}/bench/pong/frame", "bench: frame pong", RGBDFrame, policy="fifo", depth=16, priority="interactive")
FRAMEB_PING = Topic("mg/{robot}/bench/ping/framebytes", "bench: frame ping, bytes", RGBDFrame, policy="fifo", depth=16, priority="interactive")
FRAMEB_PONG = Topic("mg/{robot}/bench/pong/framebytes", "bench: frame pong, bytes", RGBDFrame, policy="fifo", depth=16, priority="interactive")
# Raw zenoh keys, declared with the same QoS as the matching topic above.
RAW_KEYS = {"small": SMALL_PING, "frame": FRAME_PING}
# --diag: raw ping, and a pong that echoes with raw zenoh but does part of what our layer does:
# "copy" = payload.to_bytes() in the callback, "hop" = hand the sample to the event loop with
# call_soon_threadsafe and put from there, "hopcopy" = both (our layer's pong, minus RawSample/channel).
# And our layer's ping (put_bytes / subscribe_raw) against a raw pong that puts straight back
# ("direct"): the ping side's share of the overhead.
DIAG_ECHOES = ("copy", "hop", "hopcopy")
DIAG_KINDS = tuple(f"{size}_{how}" for size in ("small", "frame") for how in DIAG_ECHOES)
DIRECT_KINDS = ("small_direct", "frame_direct")


def _qos_topic(kind: str) -> Topic:
    return RAW_KEYS[kind.split("_", 1)[0]]


def raw_ping_key(kind: str) -> str:
    return f"mg/{ROBOT}/bench/rawping/{kind}"


def raw_pong_key(kind: str) -> str:
    return f"mg/{ROBOT}/bench/rawpong/{kind}"


# ------------------------------------------------------------------------------------------ data


def small_message(seq: int) -> EStop:
    return EStop(stamp_ns=SMALL_BASE + seq, engaged=True, source="bench-p")


def _own_frame(width: int, height: int, seed: int) -> RGBDFrame:
    """A realistic RGB-D frame: gradients, boxes, sensor noise, ~3% zero-depth holes."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    color = np.empty((height, width, 3), np.float32)
    color[..., 0] = 40 + 150 * xx / width
    color[..., 1] = 60 + 120 * yy / height
    color[..., 2] = 90 + 60 * np.sin(xx / 37.0) * np.cos(yy / 53.0)
    depth = 900.0 + 600.0 * yy / height + 80.0 * np.sin(xx / 90.0)  # a tilted, wavy floor/wall, mm
    for _ in range(7):  # objects on it
        w, h = int(rng.integers(40, 160)), int(rng.integers(40, 140))
        x0, y0 = int(rng.integers(0, width - w)), int(rng.integers(0, height - h))
        color[y0 : y0 + h, x0 : x0 + w] = rng.uniform(20, 235, 3)
        color[y0 : y0 + h, x0 : x0 + w] += 25 * (xx[y0 : y0 + h, x0 : x0 + w] - x0) / w
        depth[y0 : y0 + h, x0 : x0 + w] = rng.uniform(450, 850) + 0.2 * (yy[y0 : y0 + h, x0 : x0 + w] - y0)
    color += rng.normal(0, 4.0, color.shape)
    depth += rng.normal(0, 2.0, depth.shape)
    holes = rng.random((height, width)) < 0.03
    depth[holes] = 0
    intr = CameraIntrinsics(width_px=width, height_px=height, fx_px=615.0 * width / 640, fy_px=615.0 * width / 640,
                            cx_px=width / 2 - 0.5, cy_px=height / 2 - 0.5, model="brown_conrady", distortion=(0.0,) * 5)
    joints = JointState(stamp_ns=SMALL_BASE, names=tuple(f"joint{i}" for i in range(1, 7)),
                        position=(0.0, -0.4, 1.1, 0.0, 0.7, 0.0), velocity=(0.0,) * 6, effort=(0.0,) * 6)
    return RGBDFrame(stamp_ns=SMALL_BASE, sequence=0, camera_id="wrist",
                     color=np.clip(color, 0, 255).astype(np.uint8), depth=np.clip(depth, 0, 65535).astype(np.uint16),
                     depth_scale_m=0.001, intrinsics=intr, joint_state=joints)


def sample_frame(width: int = 640, height: int = 480, seed: int = 7) -> tuple[RGBDFrame, str]:
    try:
        from common.testing import sample_rgbd_frame  # type: ignore[import-not-found]
    except ImportError:
        return _own_frame(width, height, seed), "bench"
    return sample_rgbd_frame(width, height, seed), "common.testing"


# ------------------------------------------------------------------------------------------ helpers


def _watchdog(parent_pid: int, deadline: float) -> None:
    """Children exit on their own if the parent dies or the overall timeout passes."""

    def watch() -> None:
        while True:
            if os.getppid() != parent_pid or time.monotonic() > deadline:
                os._exit(3)
            time.sleep(0.5)

    threading.Thread(target=watch, daemon=True, name="bench-watchdog").start()


def _run_async(coro_fn: Any, loop_kind: str) -> Any:
    if loop_kind == "uvloop":
        import uvloop

        with asyncio.Runner(loop_factory=uvloop.new_event_loop) as runner:
            return runner.run(coro_fn())
    return asyncio.run(coro_fn())


def _bus_config(port: int, mode: str) -> BusConfig:
    return BusConfig(robot=ROBOT, mode=mode, connect=(f"tcp/127.0.0.1:{port}",))  # type: ignore[arg-type]


def _raw_publisher(session: Any, key: str, topic: Topic) -> Any:
    import zenoh

    from common.bus.session import _PRIORITY_NAMES

    return session.declare_publisher(
        key,
        congestion_control=zenoh.CongestionControl.BLOCK if topic.reliable_block else zenoh.CongestionControl.DROP,
        priority=getattr(zenoh.Priority, _PRIORITY_NAMES[topic.priority]),
        express=topic.express,
    )


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ------------------------------------------------------------------------------------------ router


def router_main(port: int, stop: Any, ready: Any, parent_pid: int, deadline: float) -> None:
    _watchdog(parent_pid, deadline)
    from common.bus.router import open_router

    session = open_router(BusConfig(robot=ROBOT, mode="router", listen=(f"tcp/127.0.0.1:{port}",)))
    ready.put(("router", os.getpid()))
    try:
        stop.wait(max(0.0, deadline - time.monotonic()))
    finally:
        session.close()


# ------------------------------------------------------------------------------------------ pong


def pong_main(port: int, mode: str, loop_kind: str, diag: bool, stop: Any, ready: Any, parent_pid: int, deadline: float) -> None:
    _watchdog(parent_pid, deadline)
    import zenoh

    from common.bus.session import Bus

    config = _bus_config(port, mode)

    # Raw zenoh echo: its own session, callbacks put straight back (no copy of the payload).
    raw = zenoh.open(config.to_zenoh())
    raw_subs = []
    for kind, topic in RAW_KEYS.items():
        pub = _raw_publisher(raw, raw_pong_key(kind), topic)
        echo = zenoh.handlers.Callback(lambda s, put=pub.put: put(s.payload), indirect=False)
        raw_subs.append(raw.declare_subscriber(raw_ping_key(kind), echo))

    async def main() -> None:
        bus = await Bus.open(config)
        loop = asyncio.get_running_loop()
        if diag:
            for kind in DIAG_KINDS + DIRECT_KINDS:
                put = _raw_publisher(raw, raw_pong_key(kind), _qos_topic(kind)).put
                how = kind.split("_", 1)[1]
                if how == "direct":
                    fn = lambda s, put=put: put(s.payload)  # noqa: E731
                elif how == "copy":
                    fn = lambda s, put=put: put(s.payload.to_bytes())  # noqa: E731
                elif how == "hop":
                    fn = lambda s, put=put: loop.call_soon_threadsafe(put, s.payload)  # noqa: E731
                else:
                    fn = lambda s, put=put: loop.call_soon_threadsafe(put, s.payload.to_bytes())  # noqa: E731
                raw_subs.append(raw.declare_subscriber(raw_ping_key(kind), zenoh.handlers.Callback(fn, indirect=False)))
        try:
            async def echo_typed(ping: Topic, pong: Topic) -> None:
                pub = bus.publisher(pong)
                async for message in bus.subscribe(ping):  # decode (on the loop) ...
                    pub.put(message)  # ... and encode again

            async def echo_bytes(ping: Topic, pong: Topic) -> None:
                pub = bus.publisher(pong)
                async for sample in bus.subscribe_raw(ping.key(ROBOT)):
                    pub.put_bytes(sample.payload)

            tasks = [
                asyncio.ensure_future(echo_typed(SMALL_PING, SMALL_PONG)),
                asyncio.ensure_future(echo_bytes(SMALLB_PING, SMALLB_PONG)),
                asyncio.ensure_future(echo_typed(FRAME_PING, FRAME_PONG)),
                asyncio.ensure_future(echo_bytes(FRAMEB_PING, FRAMEB_PONG)),
            ]
            ready.put(("pong", os.getpid()))
            while not stop.is_set() and time.monotonic() < deadline and not any(t.done() for t in tasks):
                await asyncio.sleep(0.1)
            for t in tasks:
                if t.done() and not t.cancelled() and t.exception() is not None:
                    raise t.exception()  # type: ignore[misc]
                t.cancel()
        finally:
            await bus.close()

    try:
        _run_async(main, loop_kind)
    finally:
        for s in raw_subs:
            s.undeclare()
        raw.close()


# ------------------------------------------------------------------------------------------ ping


class RawPinger:
    """Raw zenoh ping for one key: put, then wait on a threading.Event set by the reply callback."""

    def __init__(self, session: Any, kind: str) -> None:
        self._pub = _raw_publisher(session, raw_ping_key(kind), _qos_topic(kind))
        self._event = threading.Event()
        self._lock = threading.Lock()
        self.replies = 0
        self.last_len = 0

        def on_reply(sample: Any) -> None:
            self.last_len = len(sample.payload)
            with self._lock:
                self.replies += 1
            self._event.set()

        import zenoh

        self._sub = session.declare_subscriber(raw_pong_key(kind), zenoh.handlers.Callback(on_reply, indirect=False))

    def round_trip(self, payload: bytes, timeout_s: float) -> int | None:
        """One round trip in ns, None on timeout."""
        self._event.clear()
        want = self.replies + 1
        t0 = time.perf_counter_ns()
        self._pub.put(payload)
        while self.replies < want:
            if not self._event.wait(timeout_s):
                return None
            self._event.clear()
        return time.perf_counter_ns() - t0

    def drain(self) -> None:
        time.sleep(0.2)
        self._event.clear()

    def close(self) -> None:
        self._sub.undeclare()
        self._pub.undeclare()


def ping_main(port: int, mode: str, loop_kind: str, n: int, frames: int, diag: bool, results: Any, parent_pid: int, deadline: float) -> None:
    _watchdog(parent_pid, deadline)
    try:
        results.put(("ping", _run_async(lambda: _ping(port, mode, n, frames, diag, deadline), loop_kind)))
    except BaseException:
        results.put(("error", traceback.format_exc()))


async def _ping(port: int, mode: str, n: int, frames: int, diag: bool, deadline: float) -> dict[str, Any]:
    import zenoh

    from common.bus.session import Bus

    config = _bus_config(port, mode)
    frame, _ = sample_frame()
    frame_bytes = encode(frame, key=FRAMEB_PING.key(ROBOT))
    small_bytes = encode(small_message(0))
    assert len(small_bytes) == 64, len(small_bytes)

    raw = zenoh.open(config.to_zenoh())
    bus = await Bus.open(config)
    raw_small = RawPinger(raw, "small")
    raw_frame = RawPinger(raw, "frame")
    diag_pingers = {kind: RawPinger(raw, kind) for kind in DIAG_KINDS} if diag else {}
    lost: dict[str, int] = {}
    try:
        pub_small, sub_small = bus.publisher(SMALL_PING), bus.subscribe(SMALL_PONG)
        pub_smallb, sub_smallb = bus.publisher(SMALLB_PING), bus.subscribe_raw(SMALLB_PONG.key(ROBOT))
        pub_frame, sub_frame = bus.publisher(FRAME_PING), bus.subscribe(FRAME_PONG)
        pub_frameb, sub_frameb = bus.publisher(FRAMEB_PING), bus.subscribe_raw(FRAMEB_PONG.key(ROBOT))
        seq = [1]

        async def drain(sub: Any) -> None:
            await asyncio.sleep(0.2)
            while True:
                try:
                    await sub.next_raw(0.02)
                except (TimeoutError, asyncio.TimeoutError):
                    return

        async def typed_rt(pub: Any, sub: Any, make: Any, match: Any, how: str, timeout_s: float) -> int | None:
            s = seq[0] = seq[0] + 1
            message = make(s)
            t0 = time.perf_counter_ns()
            pub.put(message)
            while True:
                try:
                    if how == "iter":  # async for style: no timeout per message (bounded by the watchdog)
                        reply = await sub.__anext__()
                    elif how == "timeout":  # bounded with asyncio.timeout (a timer, no extra task)
                        async with asyncio.timeout(timeout_s):
                            reply = await sub.__anext__()
                    else:  # the API: Subscription.recv(timeout_s) (asyncio.wait_for inside)
                        reply = await sub.recv(timeout_s=timeout_s)
                except (TimeoutError, asyncio.TimeoutError):
                    return None
                if match(reply) == s:
                    return time.perf_counter_ns() - t0
                # a late reply of an earlier, timed-out round: skip it

        async def bytes_rt(pub: Any, sub: Any, payload: bytes, timeout_s: float) -> int | None:
            t0 = time.perf_counter_ns()
            pub.put_bytes(payload)
            try:
                sample = await sub.next_raw(timeout_s)
            except (TimeoutError, asyncio.TimeoutError):
                return None
            dt = time.perf_counter_ns() - t0
            assert len(sample.payload) == len(payload)
            return dt

        async def raw_rt(pinger: RawPinger, payload: bytes, timeout_s: float) -> int | None:
            return pinger.round_trip(payload, timeout_s)  # blocks the loop: nothing else runs on it

        def make_frame(s: int) -> RGBDFrame:
            return frame.model_copy(update={"sequence": s})

        small_seq = lambda m: m.stamp_ns - SMALL_BASE  # noqa: E731
        # name: (size class, one round trip: timeout_s -> awaitable ns | None, what to drain after a loss)
        variants: dict[str, tuple[str, Any, Any]] = {
            "small": ("small", lambda t: typed_rt(pub_small, sub_small, small_message, small_seq, "recv", t), sub_small),
            "small_bytes": ("small", lambda t: bytes_rt(pub_smallb, sub_smallb, small_bytes, t), sub_smallb),
            "small_iter": ("small", lambda t: typed_rt(pub_small, sub_small, small_message, small_seq, "iter", t), sub_small),
            "small_tmo": ("small", lambda t: typed_rt(pub_small, sub_small, small_message, small_seq, "timeout", t), sub_small),
            "raw_small": ("small", lambda t: raw_rt(raw_small, small_bytes, t), raw_small),
            "frame_bytes": ("frame", lambda t: bytes_rt(pub_frameb, sub_frameb, frame_bytes, t), sub_frameb),
            "frame_typed": ("frame", lambda t: typed_rt(pub_frame, sub_frame, make_frame, lambda m: m.sequence, "recv", t), sub_frame),
            "raw_frame": ("frame", lambda t: raw_rt(raw_frame, frame_bytes, t), raw_frame),
        }
        if diag:
            for kind in DIRECT_KINDS:
                size = kind.split("_", 1)[0]
                payload = small_bytes if size == "small" else frame_bytes
                base = _qos_topic(kind)
                topic = Topic(raw_ping_key(kind).replace(f"/{ROBOT}/", "/{robot}/", 1), "bench: our ping, raw pong", base.message,
                              policy="fifo", depth=base.depth, reliable_block=base.reliable_block, express=base.express, priority=base.priority)
                pub, sub = bus.publisher(topic), bus.subscribe_raw(raw_pong_key(kind))
                variants[f"{size}_bytes_rawpong"] = (size, lambda t, pub=pub, sub=sub, b=payload: bytes_rt(pub, sub, b, t), sub)
            for kind, pinger in diag_pingers.items():
                size = kind.split("_", 1)[0]
                payload = small_bytes if size == "small" else frame_bytes
                variants[f"raw_{kind}"] = (size, lambda t, p=pinger, b=payload: raw_rt(p, b, t), pinger)

        async def one(name: str, timeout_s: float = REPLY_TIMEOUT_S) -> int | None:
            return await variants[name][1](timeout_s)

        async def recover(name: str) -> None:
            lost[name] = lost.get(name, 0) + 1
            target = variants[name][2]
            if isinstance(target, RawPinger):
                target.drain()
            else:
                await drain(target)

        # Readiness: the pong's subscriptions must have reached us (and, in peer mode, the peers
        # must be connected directly): probe each variant with short timeouts, then drain late replies.
        t_ready = time.monotonic()
        for name in variants:
            while await one(name, 0.25) is None:
                if time.monotonic() > deadline - 30:
                    raise RuntimeError(f"pong never answered on {name}")
            await recover(name)
        lost.clear()
        ready_s = time.monotonic() - t_ready

        # Warm-up: every variant, discarded.
        for name, (size, _, _) in variants.items():
            for _ in range(200 if size == "small" else 10):
                if await one(name) is None:
                    await recover(name)
        lost.clear()

        # Measurement: interleaved blocks, the order rotated every round.
        rounds = max(1, min(20, frames // 5, n // 50))
        samples: dict[str, list[int]] = {name: [] for name in variants}
        blocks: dict[str, list[float]] = {name: [] for name in variants}  # per-block p50, us
        names = list(variants)
        t_meas = time.monotonic()
        for r in range(rounds):
            order = names[r % len(names):] + names[: r % len(names)]
            if r % 2:
                order.reverse()
            for name in order:
                size = variants[name][0]
                count = (n if size == "small" else frames) // rounds
                gc.collect()
                start = len(samples[name])
                for _ in range(count):
                    if time.monotonic() > deadline - 10:
                        raise RuntimeError("overall timeout during measurement")
                    dt = await one(name)
                    if dt is None:
                        await recover(name)
                    else:
                        samples[name].append(dt)
                if len(samples[name]) > start:
                    blocks[name].append(round(float(np.median(samples[name][start:])) / 1e3, 1))
        return {
            "samples_ns": samples,
            "blocks_us": blocks,
            "lost": lost,
            "ready_s": round(ready_s, 3),
            "measure_s": round(time.monotonic() - t_meas, 3),
            "frame_bytes": len(frame_bytes),
            "small_bytes": len(small_bytes),
        }
    finally:
        raw_small.close()
        raw_frame.close()
        for pinger in diag_pingers.values():
            pinger.close()
        await bus.close()
        raw.close()


# ------------------------------------------------------------------------------------------ parent


def codec_cost(iterations: int = 40) -> dict[str, Any]:
    frame, source = sample_frame()
    for _ in range(5):
        decode(encode(frame), RGBDFrame)
    enc, dec = [], []
    for i in range(iterations):
        f = frame.model_copy(update={"sequence": i})
        t0 = time.perf_counter_ns()
        data = encode(f)
        t1 = time.perf_counter_ns()
        back = decode(data, RGBDFrame)
        t2 = time.perf_counter_ns()
        enc.append(t1 - t0)
        dec.append(t2 - t1)
    assert np.array_equal(back.depth, frame.depth)  # depth is lossless
    enc_a, dec_a = np.array(enc) / 1e6, np.array(dec) / 1e6
    both = enc_a + dec_a
    return {
        "frame_codec_ms": round(float(both.mean()), 3),
        "frame_codec_p50_ms": round(float(np.percentile(both, 50)), 3),
        "frame_encode_ms": round(float(enc_a.mean()), 3),
        "frame_decode_ms": round(float(dec_a.mean()), 3),
        "frame_bytes": len(data),
        "frame_source": source,
        "frame_color_psnr_db": round(_psnr(frame.color, back.color), 2),
    }


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)


def _pct(samples: list[int], q: float, scale: float) -> float:
    return float(np.percentile(np.array(samples, dtype=np.float64), q)) / scale


def summarize(ping: dict[str, Any], codec: dict[str, Any], args: argparse.Namespace, loop_kind: str, wall_s: float) -> dict[str, Any]:
    s = ping["samples_ns"]
    us, ms = 1e3, 1e6
    r = lambda v: round(v, 2 if v >= 10 else 3)  # noqa: E731
    out: dict[str, Any] = {
        "small_rtt_us": r(_pct(s["small"], 50, us)),
        "frame_rtt_ms": r(_pct(s["frame_bytes"], 50, ms)),
        "raw_small_rtt_us": r(_pct(s["raw_small"], 50, us)),
        "raw_frame_rtt_ms": r(_pct(s["raw_frame"], 50, ms)),
    }
    out["small_overhead_us"] = r(out["small_rtt_us"] - out["raw_small_rtt_us"])
    out["frame_ratio"] = round(_pct(s["frame_bytes"], 50, ms) / _pct(s["raw_frame"], 50, ms), 3)
    out["frame_codec_ms"] = codec["frame_codec_ms"]
    out["frame_bytes"] = ping["frame_bytes"]
    out.update({
        "small_rtt_p99_us": r(_pct(s["small"], 99, us)),
        "frame_rtt_p99_ms": r(_pct(s["frame_bytes"], 99, ms)),
        "raw_small_rtt_p99_us": r(_pct(s["raw_small"], 99, us)),
        "raw_frame_rtt_p99_ms": r(_pct(s["raw_frame"], 99, ms)),
        "small_overhead_p99_us": r(_pct(s["small"], 99, us) - _pct(s["raw_small"], 99, us)),
        "frame_ratio_p99": round(_pct(s["frame_bytes"], 99, ms) / _pct(s["raw_frame"], 99, ms), 3),
        # extras
        "small_bytes_rtt_us": r(_pct(s["small_bytes"], 50, us)),
        "small_bytes_rtt_p99_us": r(_pct(s["small_bytes"], 99, us)),
        "small_bytes_overhead_us": r(_pct(s["small_bytes"], 50, us) - out["raw_small_rtt_us"]),
        "small_iter_rtt_us": r(_pct(s["small_iter"], 50, us)),
        "small_iter_rtt_p99_us": r(_pct(s["small_iter"], 99, us)),
        "small_tmo_rtt_us": r(_pct(s["small_tmo"], 50, us)),
        "small_tmo_rtt_p99_us": r(_pct(s["small_tmo"], 99, us)),
        "frame_rtt_typed_ms": r(_pct(s["frame_typed"], 50, ms)),
        "frame_rtt_typed_p99_ms": r(_pct(s["frame_typed"], 99, ms)),
        "frame_typed_ratio": round(_pct(s["frame_typed"], 50, ms) / _pct(s["raw_frame"], 50, ms), 3),
        "frame_encode_ms": codec["frame_encode_ms"],
        "frame_decode_ms": codec["frame_decode_ms"],
        "frame_codec_p50_ms": codec["frame_codec_p50_ms"],
        "frame_color_psnr_db": codec["frame_color_psnr_db"],
        "frame_source": codec["frame_source"],
        "small_bytes": ping["small_bytes"],
        "counts": {k: len(v) for k, v in s.items()},
        "lost": ping["lost"],
        "targets_met": {},
        "mode": args.mode,
        "loop": loop_kind,
        "n": args.n,
        "frames": args.frames,
        "ready_s": ping["ready_s"],
        "measure_s": ping["measure_s"],
        "wall_s": round(wall_s, 2),
        "zenoh": _zenoh_version(),
        "cpus": os.cpu_count(),
    })
    for name in s:
        if name.startswith("raw_") and name.endswith(DIAG_ECHOES):
            scale, unit = (us, "us") if name.startswith("raw_small") else (ms, "ms")
            out[f"{name}_rtt_{unit}"] = r(_pct(s[name], 50, scale))
            out[f"{name}_rtt_p99_{unit}"] = r(_pct(s[name], 99, scale))
    # Paired per round (ours and raw ran back to back in the same round): robust to load that
    # drifts during the run. The median over rounds of the per-round difference / ratio.
    b = ping["blocks_us"]
    if len(b["small"]) == len(b["raw_small"]) and len(b["frame_bytes"]) == len(b["raw_frame"]):
        out["small_overhead_paired_us"] = r(float(np.median(np.subtract(b["small"], b["raw_small"]))))
        out["small_bytes_overhead_paired_us"] = r(float(np.median(np.subtract(b["small_bytes"], b["raw_small"]))))
        out["frame_ratio_paired"] = round(float(np.median(np.divide(b["frame_bytes"], b["raw_frame"]))), 3)
    out["rounds"] = len(b["small"])
    if args.diag:
        out["block_p50_us"] = b
    out["targets_met"] = {
        "small_overhead_us<=100": out["small_overhead_us"] <= 100,
        "frame_ratio<=1.10": out["frame_ratio"] <= 1.10,
        "frame_codec_ms<=10": out["frame_codec_ms"] <= 10,
    }
    return out


def _zenoh_version() -> str:
    try:
        from importlib.metadata import version

        return version("eclipse-zenoh")
    except Exception:
        return "?"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, default=2000, help="small round trips per variant")
    parser.add_argument("--frames", type=int, default=200, help="frame round trips per variant")
    parser.add_argument("--mode", choices=("client", "peer"), default="client", help="how ping and pong join (router always)")
    parser.add_argument("--diag", action="store_true", help="also run raw echoes that copy and/or hop to the loop (attribution)")
    parser.add_argument("--loop", choices=("auto", "uvloop", "asyncio"), default="auto", help="event loop of the our-layer processes")
    args = parser.parse_args(argv)
    loop_kind = args.loop
    if loop_kind == "auto":
        try:
            import uvloop  # noqa: F401

            loop_kind = "uvloop"
        except ImportError:
            loop_kind = "asyncio"

    import multiprocessing as mp

    t_start = time.monotonic()
    codec = codec_cost()
    print(f"codec: {json.dumps(codec)}", file=sys.stderr, flush=True)

    ctx = mp.get_context("spawn")
    port = free_port()
    deadline = time.monotonic() + OVERALL_TIMEOUT_S
    stop = ctx.Event()
    ready = ctx.Queue()
    results = ctx.Queue()
    me = os.getpid()
    procs: list[Any] = []
    try:
        router = ctx.Process(target=router_main, args=(port, stop, ready, me, deadline), name="bench-router", daemon=True)
        router.start()
        procs.append(router)
        _wait_ready(ready, "router", deadline, procs)
        pong = ctx.Process(target=pong_main, args=(port, args.mode, loop_kind, args.diag, stop, ready, me, deadline), name="bench-pong", daemon=True)
        pong.start()
        procs.append(pong)
        _wait_ready(ready, "pong", deadline, procs)
        ping = ctx.Process(target=ping_main, args=(port, args.mode, loop_kind, args.n, args.frames, args.diag, results, me, deadline), name="bench-ping", daemon=True)
        ping.start()
        procs.append(ping)
        kind, payload = _wait_ready(results, "ping", deadline, procs, allow_error=True)
        if kind == "error":
            print(payload, file=sys.stderr)
            return 1
    finally:
        stop.set()
        for p in reversed(procs):
            p.join(3.0)
        for p in procs:
            if p.is_alive():
                p.terminate()
                p.join(2.0)
            if p.is_alive():
                p.kill()
                p.join(1.0)
    print(f"router/pong/ping on tcp/127.0.0.1:{port}, mode={args.mode}, loop={loop_kind}", file=sys.stderr)
    print(json.dumps(summarize(payload, codec, args, loop_kind, time.monotonic() - t_start)))
    return 0


def _wait_ready(queue: Any, want: str, deadline: float, procs: list[Any], allow_error: bool = False) -> Any:
    import queue as queue_mod

    while True:
        try:
            item = queue.get(timeout=0.5)
        except queue_mod.Empty:
            dead = [p.name for p in procs if not p.is_alive()]
            if dead:
                try:  # it may have put its answer just before exiting
                    item = queue.get(timeout=1.0)
                    if item[0] == want or (allow_error and item[0] == "error"):
                        return item
                except queue_mod.Empty:
                    pass
                raise RuntimeError(f"{', '.join(dead)} exited before {want} was ready")
            if time.monotonic() > deadline:
                raise TimeoutError(f"{want} not ready before the overall timeout")
            continue
        if item[0] == want or (allow_error and item[0] == "error"):
            return item


if __name__ == "__main__":
    raise SystemExit(main())
