"""Frozen sensors: a device that keeps delivering the same sample (the same image, the same scan,
or a device stamp that stands still) is a stale source, however regularly its samples arrive.

``FreezeDetector`` is the pure logic; ``fresh_only`` wraps a driver's read so that a service's
relay sees only fresh samples and its health names the frozen device.
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Awaitable, Callable
from typing import Any, Protocol

log = logging.getLogger("mobigrasp.frozen")

MIN_STAMP_ADVANCE_NS = 1_000_000
"""A device stamp that moved less than this (1 ms) since the last sample did not advance: no
camera or lidar here samples at 1 kHz, and the Hokuyo driver steps a stuck sensor clock by 1 ns
to keep its stamps increasing."""

Signature = tuple[int, bytes]
"""A sample's device stamp (ns) and a digest of its content."""


def digest(*buffers: Any) -> bytes:
    """A 128-bit BLAKE2b digest of ``buffers`` (bytes or C-contiguous arrays), in order."""
    h = hashlib.blake2b(digest_size=16)
    for buffer in buffers:
        h.update(memoryview(buffer).cast("B"))
    return h.digest()


class FreezeDetector:
    """Judges each sample of one stream: fresh, or a repeat of the one before it (the same
    digest, or a stamp within ``min_advance_ns`` of its stamp). Repeats going on for
    ``window_s`` since the last fresh sample make the stream ``frozen``; a fresh one ends it.

    A stamp that jumps back (the twin reset, a sensor restarted) is a new time base, not a repeat.
    """

    def __init__(self, window_s: float, min_advance_ns: int = MIN_STAMP_ADVANCE_NS) -> None:
        self.window_ns = int(window_s * 1e9)
        self.min_advance_ns = min_advance_ns
        self.frozen = False
        self.reason = ""
        """Why the stream is frozen: the same content, or the device stamp standing still."""
        self._last: Signature | None = None
        self._fresh_at_ns: int | None = None

    def observe(self, stamp_ns: int, content: bytes, now_ns: int) -> bool:
        """Whether this sample (``now_ns``: when it arrived, on the service's clock) is fresh."""
        last, self._last = self._last, (stamp_ns, content)
        same = last is not None and content == last[1]
        stuck = last is not None and abs(stamp_ns - last[0]) < self.min_advance_ns
        if not (same or stuck):
            self._fresh_at_ns, self.frozen, self.reason = now_ns, False, ""
            return True
        if self._fresh_at_ns is None:  # repeats right after a quiet spell: counted from the first
            self._fresh_at_ns = now_ns
        if not self.frozen and now_ns - self._fresh_at_ns >= self.window_ns:
            self.frozen = True
            self.reason = "the same data" if same else "the device stamp does not advance"
        return False

    def quiet(self) -> None:
        """The stream went quiet (its relay reports that): the repeats, if any, are over; the
        last sample is kept, so the same one again after the pause is still a repeat."""
        self._fresh_at_ns, self.frozen, self.reason = None, False, ""


class _Service(Protocol):
    clock: Any

    def device_health(self, name: str, ok: bool, detail: str = "") -> None: ...


def fresh_only(service: _Service, device: str, label: str, read: Callable[[float], Awaitable[Any]],
               signature: Callable[[Any], Signature | None], window_s: float,
               on_change: Callable[[bool, str], None] | None = None) -> Callable[[float], Awaitable[Any]]:
    """``read`` (``async (timeout_s) -> sample``, a driver's) returning fresh samples only: a
    repeat is dropped, never relayed or used. When repeats have lasted ``window_s`` the
    service's ``device`` health is degraded ("<label> is frozen: ..."), and ok again with the
    next fresh sample; ``on_change(frozen, detail)`` is told both (and that a frozen stream went
    quiet). A read that times out raises as before (the relay reports the quiet device). ``signature`` may return None for a sample
    it cannot judge: it passes."""
    detector = FreezeDetector(window_s)

    async def read_fresh(timeout_s: float) -> Any:
        while True:
            try:
                sample = await read(timeout_s)
            except TimeoutError:
                if detector.frozen and on_change is not None:
                    on_change(False, "")  # not frozen now but quiet, which the relay reports
                detector.quiet()
                raise
            sig = signature(sample)
            if sig is None:
                return sample
            was = detector.frozen
            fresh = detector.observe(*sig, service.clock.now_ns())
            if detector.frozen != was:
                detail = f"{label} is frozen: {detector.reason} for {window_s:g} s" if detector.frozen else ""
                if detector.frozen:
                    log.warning("frozen device", extra={"device": device, "detail": detail})
                service.device_health(device, not detector.frozen, detail)
                if on_change is not None:
                    on_change(detector.frozen, detail)
            if fresh:
                return sample

    return read_fresh
