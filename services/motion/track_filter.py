"""What a grasp believes about its target, from the tracker's updates: which updates count as
fresh views (a 3D point, not aged, confident enough, and not a jump), and the grasp estimated
from the best of them. Pure: no bus and no clock of its own (the caller passes the time), so the
tests drive it with synthetic updates.

* **Fresh**: an update with a 3D point and an extent, ``age_ms == 0`` (the tracker saw it in this
  frame; a miss repeats the last estimate, aged) and ``confidence >= min_confidence``.
* **The jump gate**: a fresh update more than ``max_jump_m`` from the last accepted one is set
  aside once or twice (a partial view, a wrong match); ``jumps_to_accept`` in a row mean the
  object moved, and the last of them is accepted.
* **Lost**: a ``lost`` update marks the target lost until the next fresh update.
* **Moving**: the slope of the newest fresh views' positions over their capture time
  (``speed_m_s``): with ``still_timeout_s`` set (off by default), a target pushed or carried on
  is waited for before the final estimate.
* **The estimate**: the median of the ``last`` most confident of the newest ``3 * last`` fresh
  views (confidence in steps of 0.1, the newer first among equals): close up, a dark object's
  depth thins out and its views lose confidence, and the better views before count. The height
  is the 80th percentile of every view's, and so is the width across the narrow side at least
  (close up, a view may show only part of it); the support is the 20th percentile of the
  surfaces seen (the surface does not rise: a close view's ring may lie on the object itself),
  and so is the finger room (the neighbours stand still; a view may miss one), of the views whose
  room did not end at the image's edge where there are any (``finger_room``); the surroundings
  are the highest any of the views used saw over each cell (``merged``).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from common.schemas import HeightMap, TrackUpdate
from common.schemas.types import HEIGHT_UNSEEN
from services.motion.grasp_plan import GraspGeometry, grasp_geometry


@dataclass
class TrackFilter:
    track_id: str
    min_confidence: float
    max_jump_m: float
    jumps_to_accept: int = 3
    keep: int = 300

    def __post_init__(self) -> None:
        self.updates: deque[TrackUpdate] = deque(maxlen=self.keep)
        self.accepted = 0
        """Fresh updates accepted so far (``updates`` keeps the newest ``keep``)."""
        self.fresh_at = -math.inf
        """When the last one was accepted (the caller's clock, s)."""
        self.lost = ""
        """Why the target is lost, until the next fresh update; empty while it is not."""
        self.latest: TrackUpdate | None = None
        """The newest update with a point, fresh or not (a miss carries the estimate along): where to look."""
        self._jumps = 0
        self.set_aside: dict[str, int] = {"lost": 0, "no point": 0, "aged": 0, "doubtful": 0, "jump": 0}
        """Updates of this track not taken since the last ``clear``, by why: what a timeout reports."""

    def offer(self, update: TrackUpdate, now_s: float) -> bool:
        """Take one update of any track; whether it was accepted as a fresh view of this one."""
        if update.track_id != self.track_id:
            return False
        if update.point_base_m is not None:
            self.latest = update
        if update.lost:
            self.lost = f"the tracker lost {self.track_id}"
            self.set_aside["lost"] += 1
            return False
        why = ("no point" if update.point_base_m is None or update.extent_m is None else "aged" if update.age_ms > 0.0
               else "doubtful" if update.confidence < self.min_confidence else "")
        if why:  # a miss (the last estimate, aged) or a doubtful view: not fresh
            self.set_aside[why] += 1
            return False
        last = self.updates[-1].point_base_m if self.updates else None
        assert update.point_base_m is not None
        if last is not None and float(np.linalg.norm(np.subtract(update.point_base_m, last))) > self.max_jump_m:
            self._jumps += 1
            if self._jumps < self.jumps_to_accept:
                self.set_aside["jump"] += 1
                return False
        self._jumps = 0
        self.lost = ""
        self.updates.append(update)
        self.accepted += 1
        self.fresh_at = now_s
        return True

    def describe(self) -> str:
        """How many updates were taken and which were set aside, since the last ``clear``."""
        aside = ", ".join(f"{n} {why}" for why, n in self.set_aside.items() if n)
        return f"{len(self.updates)} fresh" + (f"; set aside: {aside}" if aside else "")

    def clear(self) -> None:
        """Forget the views so far (the base moved: their points are in the frame it left)."""
        self.updates.clear()
        self._jumps = 0
        self.set_aside = dict.fromkeys(self.set_aside, 0)

    def speed_m_s(self, window_s: float) -> float | None:
        """How fast the target moves across the table, m/s: the least-squares slope of the fresh
        views' x and y over their stamps, those of the newest ``window_s`` (their capture clock);
        None from fewer than 3 views, or ones spanning under half of it."""
        newest = self.updates[-1].stamp_ns if self.updates else 0
        recent = [u for u in self.updates if newest - u.stamp_ns <= window_s * 1e9 and u.point_base_m is not None]
        if len(recent) < 3:
            return None
        t = np.array([(u.stamp_ns - recent[0].stamp_ns) / 1e9 for u in recent])
        if t[-1] < window_s / 2:
            return None
        xy = np.array([u.point_base_m[:2] for u in recent])  # type: ignore[index]
        slopes = np.polyfit(t, xy, 1)[0]
        return float(math.hypot(slopes[0], slopes[1]))

    def estimate(self, open_margin_m: float, last: int = 1, avoid: tuple[float, ...] = ()) -> GraspGeometry:
        """The grasp from the median of the ``last`` best of the newest views (see the module);
        ``avoid``: closing directions that met a contact (``grasp_plan.fit_fingers``)."""
        if not self.updates:
            raise ValueError(f"no fresh view of track {self.track_id} to estimate a grasp from")
        newest = list(self.updates)[-3 * last:]
        ranked = sorted(range(len(newest)), key=lambda i: (round(newest[i].confidence, 1), i), reverse=True)
        recent = [newest[i] for i in sorted(ranked[:last])]  # fresh views: each has a point and an extent (``offer``)
        height = float(np.percentile([u.extent_m[2] for u in self.updates if u.extent_m is not None], 80))
        best = recent[-1]
        if len(recent) > 1:
            tops = [u.top_z_m for u in recent if u.top_z_m is not None]
            points = [u.point_base_m for u in recent if u.point_base_m is not None]
            extents = [u.extent_m for u in recent if u.extent_m is not None]
            best = best.model_copy(update={"point_base_m": tuple(np.median(points, axis=0).tolist()),
                                           "extent_m": tuple(np.median(extents, axis=0).tolist()),
                                           "top_z_m": float(np.median(tops)) if tops else None})
        maps = [u.surroundings for u in recent if u.surroundings is not None]
        if len(maps) > 1:
            best = best.model_copy(update={"surroundings": merged(maps)})
        best = best.model_copy(update={"clear_m": finger_room(list(self.updates))})
        minors = [u.extent_m[1] for u in self.updates if u.extent_m is not None]
        if best.extent_m is not None and minors:  # close up, a view may show part of its width: not narrower than most views
            major, minor, vertical = best.extent_m
            best = best.model_copy(update={"extent_m": (major, max(minor, float(np.percentile(minors, 80))), vertical)})
        supports = [u.support_z_m for u in self.updates if u.support_z_m is not None]
        if supports:
            best = best.model_copy(update={"support_z_m": float(np.percentile(supports, 20))})
        return grasp_geometry(best, height, open_margin_m, avoid)


def finger_room(updates: list[TrackUpdate]) -> tuple[float, float] | None:
    """The room for the fingers along each axis from the views' ``clear_m``: the 20th percentile
    of the views whose room along it ended at something seen (or as far as was looked); only
    where every view's ended at the image's edge (``clear_by_view``), of those: a view that
    showed less of the table beside the object does not take from the room one that showed more
    found (close up, the view ends a few centimetres beside the object)."""
    rooms = [(u.clear_m, u.clear_by_view or (False, False)) for u in updates if u.clear_m is not None]
    if not rooms:
        return None
    out = []
    for axis in (0, 1):
        seen = [room[axis] for room, by_view in rooms if not by_view[axis]]
        out.append(float(np.percentile(seen or [room[axis] for room, _ in rooms], 20)))
    return out[0], out[1]


def merged(maps: list[HeightMap]) -> HeightMap:
    """The highest each of ``maps`` saw over each cell of the last one's grid (a view may miss a
    neighbour, or see it from a side the others did not); unseen where none saw the cell."""
    last = maps[-1]
    rows, cols = last.heights_mm.shape
    x = last.origin_m[0] + (np.arange(cols) + 0.5) * last.cell_m
    y = last.origin_m[1] + (np.arange(rows) + 0.5) * last.cell_m
    X, Y = np.meshgrid(x, y)
    highest = np.full(X.shape, np.nan)
    for m in maps:
        highest = np.fmax(highest, m.highest_m(X, Y))
    heights = np.where(np.isnan(highest), HEIGHT_UNSEEN, np.round(np.nan_to_num(highest) * 1000.0)).astype(np.int16)
    return HeightMap(origin_m=last.origin_m, cell_m=last.cell_m, heights_mm=heights)
