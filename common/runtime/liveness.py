"""Liveness faster than zenoh's lease: the heartbeats of the services one depends on, with a
deadline. A process that is frozen (SIGSTOP, a hung event loop) keeps its zenoh session and its
liveliness token until the 10 s lease runs out, but its heartbeat (sent from its event loop at
10 Hz) stops at once; a dead one stops too. ``HeartbeatWatch`` notices either within
``timeout_s``. This process's own stalls are not taken for the other's silence: the deadline
counts from when this process's checks came back."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable

from common.bus import Bus, keys


class HeartbeatWatch:
    """The last heartbeat of every instance of ``services``. Run :meth:`run` as a task."""

    def __init__(self, bus: Bus, services: Iterable[str], timeout_s: float, monotonic: Callable[[], float] = time.monotonic) -> None:
        self._bus = bus
        self.services = tuple(services)
        self.timeout_s = timeout_s
        self._monotonic = monotonic
        self._seen: dict[tuple[str, str], float] = {}
        self._checked_at = self._resumed_at = monotonic()

    async def run(self) -> None:
        sub = self._bus.subscribe(keys.HEARTBEAT, policy="fifo", depth=256)
        async for beat in sub:
            if beat.service in self.services:
                if beat.state == "stopping":  # said goodbye: gone, not frozen
                    self._seen.pop((beat.service, beat.instance), None)
                else:
                    self._seen[(beat.service, beat.instance)] = self._monotonic()

    def _quiet_s(self, at: float) -> float:
        now = self._monotonic()
        if now - self._checked_at > self.timeout_s:  # this process stalled: the heartbeats queued meanwhile are unread
            self._resumed_at = now
        self._checked_at = now
        return now - max(at, self._resumed_at)

    def fresh(self, service: str) -> set[str]:
        """The instances of ``service`` heard within the deadline."""
        return {inst for (svc, inst), at in list(self._seen.items()) if svc == service and self._quiet_s(at) <= self.timeout_s}

    def silent(self, service: str, instances: Iterable[str] | None = None, timeout_s: float | None = None) -> list[str]:
        """Instances of ``service`` (those given, or every one heard of) silent past the deadline
        (``timeout_s``, else the watch's), each as ``instance (for X s)``; an instance never heard
        counts as silent once the deadline has passed since this watch started."""
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        names = set(instances) if instances is not None else {i for s, i in self._seen if s == service}
        out = []
        for inst in sorted(names):
            at = self._seen.get((service, inst))
            quiet = self._quiet_s(at if at is not None else self._resumed_at)
            if quiet > timeout_s:
                out.append(f"{inst} (silent {quiet:.2f} s)")
        return out


def instance_of(alive_key: str) -> str:
    """The instance part of an ``alive/<service>/<instance>`` key."""
    return alive_key.rsplit("/", 1)[-1]
