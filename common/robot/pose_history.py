"""A short history of planar poses by stamp (the base's odometry), to ask where the base was at
the moment a sensor sample was taken: a camera frame or a scan is placed with the pose of its own
time, not with the newest (a crawler turning at 1 rad/s turns 3 degrees in 50 ms of delay)."""

from __future__ import annotations

import bisect
import math
from collections import deque

import numpy as np


class PoseHistory:
    """The newest ``keep`` poses (x, y, yaw) with their stamps (ns, one clock), in stamp order."""

    def __init__(self, keep: int = 256) -> None:
        self._stamps: deque[int] = deque(maxlen=keep)
        self._poses: deque[np.ndarray] = deque(maxlen=keep)

    def __len__(self) -> int:
        return len(self._stamps)

    def append(self, stamp_ns: int, pose) -> None:
        """A pose at ``stamp_ns``; one older than the newest is dropped (the history stays ordered)."""
        if self._stamps and stamp_ns < self._stamps[-1]:
            return
        self._stamps.append(int(stamp_ns))
        self._poses.append(np.asarray(pose, dtype=float).copy())

    def latest(self) -> np.ndarray | None:
        return self._poses[-1].copy() if self._poses else None

    def at(self, stamp_ns: int) -> np.ndarray | None:
        """The pose at ``stamp_ns``: interpolated between the samples around it (the yaw the short
        way round), the nearest one outside them; None while empty."""
        if not self._stamps:
            return None
        i = bisect.bisect_left(self._stamps, stamp_ns)
        if i == 0 or i == len(self._stamps):
            return self._poses[0 if i == 0 else -1].copy()
        t0, t1 = self._stamps[i - 1], self._stamps[i]
        a, b = self._poses[i - 1], self._poses[i]
        f = (stamp_ns - t0) / max(t1 - t0, 1)
        turn = math.remainder(float(b[2] - a[2]), 2 * math.pi)
        return np.array([a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), a[2] + f * turn])
