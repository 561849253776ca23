"""Introspection tools: ``mobigrasp status``, ``echo``, ``hz`` and ``keys``.

They join the bus like any service (client of the router), decode with the schema that each
sample's zenoh encoding names, and print for humans (YAML, tables) or machines (``--json``).
"""

from __future__ import annotations

import asyncio
import json
import math
import sys
import time
from collections.abc import Coroutine
from typing import Any, TypeVar

import numpy as np
import yaml

from common.bus import Bus, BusConfig, keys
from common.errors import DecodeError
from common.schemas import Heartbeat, Message, Struct
from common.schemas.codec import decode, schema_of_encoding

T = TypeVar("T")


def full_key(bus_robot: str, key: str) -> str:
    """``arm/joint_state`` -> ``mg/<robot>/arm/joint_state``; full keys pass through."""
    return key if key.startswith(f"{keys.ROOT}/") else f"{keys.ROOT}/{bus_robot}/{key.lstrip('/')}"


def to_plain(value: Any) -> Any:
    """A message as plain data for printing; arrays are summarized, not dumped."""
    if isinstance(value, Struct):
        return {name: to_plain(getattr(value, name)) for name in type(value).model_fields}
    if isinstance(value, np.ndarray):
        summary: dict[str, Any] = {"array": str(value.dtype), "shape": list(value.shape)}
        if value.size and value.dtype.kind in "biuf":
            finite = value[np.isfinite(value)] if value.dtype.kind == "f" else value
            if finite.size:
                summary.update(min=finite.min().item(), max=finite.max().item())
        return summary
    if isinstance(value, tuple):
        return [to_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: to_plain(v) for k, v in value.items()}
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return value


def decode_any(payload: bytes, encoding: str, key: str) -> Message:
    """Decode with the schema the encoding (or, failing that, the payload) names."""
    from common.schemas import REGISTRY

    schema = schema_of_encoding(encoding)
    cls = REGISTRY.get(schema) if schema else None
    return decode(payload, cls, key=key)


async def echo(config: BusConfig, key: str, *, count: int | None, fmt: str, timeout_s: float | None) -> int:
    async with await Bus.open(config) as bus:
        keyexpr = full_key(bus.robot, key)
        shown = 0
        with bus.subscribe_raw(keyexpr) as sub:
            while count is None or shown < count:
                try:
                    raw = await sub.next_raw(timeout_s)
                except TimeoutError:
                    print(f"echo: nothing on {keyexpr} within {timeout_s} s", file=sys.stderr)
                    return 1
                if raw.deleted:
                    continue
                try:
                    message = decode_any(raw.payload, raw.encoding, raw.key)
                except DecodeError as exc:
                    print(f"echo: {exc}", file=sys.stderr)
                    continue
                doc = {"key": raw.key, "schema": message.schema_id(), "message": to_plain(message)}
                if fmt == "json":
                    print(json.dumps(doc), flush=True)
                else:
                    print("---\n" + yaml.safe_dump(doc, sort_keys=False), end="", flush=True)
                shown += 1
    return 0


async def hz(config: BusConfig, key: str, *, duration_s: float | None, as_json: bool) -> int:
    async with await Bus.open(config) as bus:
        keyexpr = full_key(bus.robot, key)
        stamps: dict[str, list[float]] = {}
        sizes: dict[str, int] = {}
        start = time.monotonic()
        next_report = start + 1.0
        with bus.subscribe_raw(keyexpr, depth=100_000) as sub:
            while duration_s is None or time.monotonic() - start < duration_s:
                try:
                    raw = await sub.next_raw(0.1)
                    stamps.setdefault(raw.key, []).append(time.monotonic())
                    sizes[raw.key] = sizes.get(raw.key, 0) + len(raw.zbytes)
                except TimeoutError:
                    pass
                if not as_json and time.monotonic() >= next_report:
                    next_report += 1.0
                    for k, row in _rates(stamps, sizes, time.monotonic() - start).items():
                        print(f"{k}: {row['rate_hz']:.2f} Hz  period {row['period_ms']:.2f} ms  jitter {row['jitter_ms']:.2f} ms  {row['bytes_per_s'] / 1024:.1f} KiB/s", flush=True)
        if as_json:
            print(json.dumps({"key": keyexpr, "duration_s": duration_s, "keys": _rates(stamps, sizes, time.monotonic() - start)}))
    return 0


def _rates(stamps: dict[str, list[float]], sizes: dict[str, int], elapsed_s: float) -> dict[str, dict[str, float]]:
    out = {}
    for k, ts in stamps.items():
        periods = np.diff(ts) if len(ts) > 1 else np.array([math.nan])
        span = ts[-1] - ts[0] if len(ts) > 1 else math.nan
        out[k] = {
            "count": len(ts),
            "rate_hz": (len(ts) - 1) / span if len(ts) > 1 and span > 0 else 0.0,
            "period_ms": float(np.mean(periods) * 1e3) if len(ts) > 1 else 0.0,
            "jitter_ms": float(np.std(periods) * 1e3) if len(ts) > 1 else 0.0,
            "bytes_per_s": sizes[k] / max(elapsed_s, 1e-6),
        }
    return out


async def collect_status(config: BusConfig, wait_s: float) -> list[dict[str, Any]]:
    """Live processes from their liveliness tokens, joined with their last heartbeat."""
    async with await Bus.open(config) as bus:
        beats: dict[tuple[str, str], tuple[Heartbeat, float]] = {}
        with bus.subscribe(keys.HEARTBEAT, policy="fifo", depth=1024) as sub:
            deadline = time.monotonic() + wait_s
            while (remaining := deadline - time.monotonic()) > 0:
                try:
                    beat = await sub.recv(timeout_s=remaining)
                except TimeoutError:
                    break
                beats[(beat.service, beat.instance)] = (beat, time.monotonic())
        alive = await bus.alive(keys.ALIVE.wildcard(bus.robot))
    rows: list[dict[str, Any]] = []
    seen = set()
    now = time.monotonic()
    for token in alive:
        service, instance = token.split("/")[-2:]
        seen.add((service, instance))
        beat_and_t = beats.get((service, instance))
        rows.append(_row(service, instance, True, beat_and_t, now))
    for (service, instance), beat_and_t in beats.items():
        if (service, instance) not in seen:  # heartbeat without token: it just died, or a stale sender
            rows.append(_row(service, instance, False, beat_and_t, now))
    return sorted(rows, key=lambda r: (r["service"], r["instance"]))


def _row(service: str, instance: str, alive: bool, beat_and_t: tuple[Heartbeat, float] | None, now: float) -> dict[str, Any]:
    if beat_and_t is None:
        return {"service": service, "instance": instance, "alive": alive, "state": "unknown" if service != "router" else "ready",
                "heartbeat_age_s": None, "uptime_s": None, "rates_hz": {}, "detail": "" if service == "router" else "no heartbeat seen"}
    beat, t = beat_and_t
    return {"service": service, "instance": instance, "alive": alive, "state": beat.state,
            "heartbeat_age_s": round(now - t, 2), "uptime_s": round(beat.uptime_s, 1),
            "rates_hz": beat.rates_hz, "detail": beat.detail, "host": beat.host, "pid": beat.pid}


def print_status(rows: list[dict[str, Any]]) -> None:
    if not rows:
        print("no mobigrasp process is alive on this bus")
        return
    print(f"{'SERVICE':<11}{'INSTANCE':<26}{'ALIVE':<7}{'STATE':<10}{'UPTIME':>8}  RATES / DETAIL")
    for r in rows:
        rates = ", ".join(f"{k.split('/', 2)[-1]}={v:g}Hz" for k, v in r["rates_hz"].items())
        uptime = f"{r['uptime_s']:.0f}s" if r["uptime_s"] is not None else "-"
        tail = "; ".join(x for x in (rates, r["detail"]) if x)
        print(f"{r['service']:<11}{r['instance']:<26}{'yes' if r['alive'] else 'NO':<7}{r['state']:<10}{uptime:>8}  {tail}")


async def ping(config: BusConfig, service: str, *, count: int, size_b: int, timeout_s: float) -> dict[str, Any]:
    """Round trips of a ``size_b``-byte probe to ``service`` by query: p50/p99/max in ms."""
    from common.bus import now_ns
    from common.schemas import Probe

    async with await Bus.open(config) as bus:
        rtts = []
        lost = 0
        for i in range(count):
            probe = Probe(stamp_ns=now_ns(), sequence=i, origin="mobigrasp-ping", payload=b"\0" * size_b)
            t0 = time.perf_counter()
            try:
                answer = await bus.query(keys.PROBE_QUERY, probe, timeout_s=timeout_s, service=service)
            except TimeoutError:
                lost += 1
                continue
            rtts.append((time.perf_counter() - t0) * 1e3)
            if answer != probe:
                raise DecodeError("probe came back different", key=keys.PROBE_QUERY.key(bus.robot, service=service))
    report: dict[str, Any] = {"service": service, "count": count, "lost": lost, "size_b": size_b,
                              "rtt_p50_ms": None, "rtt_p99_ms": None, "rtt_max_ms": None}
    if rtts:
        arr = np.array(rtts)
        report.update(rtt_p50_ms=round(float(np.percentile(arr, 50)), 3), rtt_p99_ms=round(float(np.percentile(arr, 99)), 3),
                      rtt_max_ms=round(float(arr.max()), 3))
    return report


def print_keys() -> None:
    for decl in keys.all_keys():
        kind = type(decl).__name__.lower()
        schema = ""
        if isinstance(decl, keys.Topic):
            schema = decl.message.schema_id()
        elif isinstance(decl, keys.Query):
            schema = f"{decl.request.schema_id()} -> {decl.response.schema_id()}"
        elif isinstance(decl, keys.Action):
            schema = f"{decl.goal.schema_id()} / {decl.feedback.schema_id()} / {decl.result.schema_id()}"
        print(f"{kind:<11}{decl.pattern:<46}{schema}")


def run(coro: Coroutine[Any, Any, T]) -> T:
    return asyncio.run(coro)
