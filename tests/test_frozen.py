"""Frozen sensors, the pure parts: the detector (the same content or a stamp standing still,
for the window, and the recovery), the read wrapper a service relays through, and what makes two
frames or two scans the same."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from common.frozen import FreezeDetector, fresh_only
from common.schemas import LidarScan
from common.schemas.codec import encode
from common.testing import sample_rgbd_frame
from services.base.drivers import scan_signature
from services.vision.frame_signature import encoded_frame_signature, frame_signature

MS = 1_000_000


def test_the_same_content_for_the_window_is_frozen_and_a_change_ends_it():
    d = FreezeDetector(0.5)
    assert d.observe(0, b"a", now_ns=0)
    for i in range(1, 15):  # repeats, stamps advancing: dropped, not yet frozen
        assert not d.observe(i * 33 * MS, b"a", now_ns=i * 33 * MS)
        assert not d.frozen
    assert not d.observe(15 * 33 * MS, b"a", now_ns=15 * 33 * MS)  # 495 ms
    assert not d.frozen
    assert not d.observe(16 * 33 * MS, b"a", now_ns=16 * 33 * MS)  # 528 ms after the last fresh one
    assert d.frozen and "same data" in d.reason
    assert d.observe(17 * 33 * MS, b"b", now_ns=17 * 33 * MS)
    assert not d.frozen and d.reason == ""


def test_a_stamp_that_does_not_advance_is_a_repeat_whatever_the_content():
    d = FreezeDetector(0.5)
    assert d.observe(1000 * MS, b"0", now_ns=0)
    for i in range(1, 20):  # content changes, the device stamp stays (or creeps by a nanosecond)
        d.observe(1000 * MS + i, bytes([i]), now_ns=i * 33 * MS)
    assert d.frozen and "stamp" in d.reason
    assert d.observe(1100 * MS, b"x", now_ns=20 * 33 * MS)


def test_a_stamp_that_jumps_back_is_a_new_time_base_not_a_repeat():
    d = FreezeDetector(0.5)
    assert d.observe(5_000 * MS, b"a", now_ns=0)
    assert d.observe(10 * MS, b"b", now_ns=33 * MS)  # the twin was reset
    assert d.observe(43 * MS, b"c", now_ns=66 * MS)


def test_after_a_quiet_spell_the_same_sample_is_still_a_repeat_counted_anew():
    d = FreezeDetector(0.5)
    assert d.observe(0, b"a", now_ns=0)
    for i in range(1, 20):
        d.observe(i * 33 * MS, b"a", now_ns=i * 33 * MS)
    assert d.frozen
    d.quiet()
    assert not d.frozen
    assert not d.observe(5_000 * MS, b"a", now_ns=5_000 * MS)  # the same image after the pause
    assert not d.frozen
    assert not d.observe(5_600 * MS, b"a", now_ns=5_600 * MS)
    assert d.frozen


class _Clock:
    def __init__(self) -> None:
        self.t = 0

    def now_ns(self) -> int:
        return self.t


class _Service:
    def __init__(self) -> None:
        self.clock = _Clock()
        self.reports: list[tuple[str, bool, str]] = []

    def device_health(self, name: str, ok: bool, detail: str = "") -> None:
        self.reports.append((name, ok, detail))


async def test_the_wrapped_read_passes_fresh_samples_only_and_reports_the_frozen_device():
    service = _Service()
    samples = [(i * 33 * MS, b"same") for i in range(40)] + [(40 * 33 * MS, b"new")]
    queue = list(samples)
    changes: list[bool] = []

    async def read(timeout_s: float):
        if not queue:
            raise TimeoutError("quiet")
        stamp, content = queue.pop(0)
        service.clock.t = stamp
        return stamp, content

    fresh = fresh_only(service, "camera", "the wrist camera", read, lambda s: s, 0.5, lambda frozen, _: changes.append(frozen))
    assert await fresh(1.0) == samples[0]
    assert await fresh(1.0) == samples[-1]  # 39 repeats in between: none came out
    name, ok, detail = service.reports[0]
    assert (name, ok) == ("camera", False) and "the wrist camera is frozen" in detail and "0.5 s" in detail
    assert service.reports[1] == ("camera", True, "") and changes == [True, False]
    with pytest.raises(TimeoutError):
        await fresh(1.0)


async def test_a_sample_the_signature_cannot_judge_passes():
    service = _Service()

    async def read(timeout_s: float):
        await asyncio.sleep(0)
        return "unreadable"

    fresh = fresh_only(service, "camera", "the wrist camera", read, lambda s: None, 0.5)
    assert await fresh(1.0) == "unreadable" and await fresh(1.0) == "unreadable"


def test_frame_signatures_decoded_and_encoded():
    frame = sample_rgbd_frame(seed=0)
    later = frame.model_copy(update={"stamp_ns": frame.stamp_ns + 33 * MS, "sequence": frame.sequence + 1})
    other = sample_rgbd_frame(seed=1)  # the same scene, other sensor noise
    assert frame_signature(frame)[1] == frame_signature(later)[1]
    assert frame_signature(frame)[1] != frame_signature(other)[1]
    assert frame_signature(later)[0] == later.stamp_ns

    class Raw:
        def __init__(self, message) -> None:
            self.payload = encode(message)

    a, b, c = encoded_frame_signature(Raw(frame)), encoded_frame_signature(Raw(later)), encoded_frame_signature(Raw(other))
    assert a is not None and b is not None and c is not None
    assert a[1] == b[1] != c[1] and (a[0], b[0]) == (frame.stamp_ns, later.stamp_ns)
    bad = Raw(frame)
    bad.payload = b"\xc1 not msgpack"
    assert encoded_frame_signature(bad) is None


def test_scan_signatures():
    rng = np.random.default_rng(0)
    ranges = (4.0 + rng.normal(0.0, 0.01, 1081)).astype(np.float32)

    def scan(r, stamp_ns, intensities=None) -> LidarScan:
        return LidarScan(stamp_ns=stamp_ns, sequence=1, angle_min_rad=-2.35, angle_increment_rad=0.00436, range_min_m=0.1,
                         range_max_m=30.0, scan_time_s=0.025, ranges_m=r, intensities=intensities)

    same = scan(ranges.copy(), 2)
    noisy = scan((4.0 + rng.normal(0.0, 0.01, 1081)).astype(np.float32), 3)
    assert scan_signature(scan(ranges, 1))[1] == scan_signature(same)[1] != scan_signature(noisy)[1]
    glow = np.full(1081, 1500.0, np.float32)
    assert scan_signature(scan(ranges, 1, glow))[1] != scan_signature(scan(ranges, 1, glow + 1))[1]
