"""The true obstacles of a twin room as an occupancy grid: what the lidar map is scored against
(tests of the base's SLAM and navigation, and ``bench/base.py``)."""

from __future__ import annotations

import math

import cv2
import numpy as np

from services.base.grid import GridGeometry
from services.sim.scene import make_scene


def room_obstacles(seed: int, resolution_m: float = 0.05, leave_out: str = ""):
    """The true obstacles of the room of ``seed`` as a grid (``services.base.grid.GridGeometry``,
    bool cells): walls, cabinets and whole tables (their tops' outline: the robot cannot pass
    under them); boxes whose name starts with ``leave_out`` (if given) are left out."""
    g = GridGeometry(resolution_m, -6.0, -6.0, int(12 / resolution_m), int(12 / resolution_m))
    occupied = np.zeros(g.shape, np.uint8)
    for box in make_scene(seed).boxes:
        if "leg" in box.name or "apron" in box.name or (leave_out and box.name.startswith(leave_out)):
            continue  # legs and aprons lie inside the table top's outline
        c, s = math.cos(box.yaw_rad), math.sin(box.yaw_rad)
        hx, hy = box.half_size_m[:2]
        corners = np.array([[box.center_m[0] + c * dx - s * dy, box.center_m[1] + s * dx + c * dy]
                            for dx, dy in ((hx, hy), (-hx, hy), (-hx, -hy), (hx, -hy))])
        r, col = g.fractional(corners[:, 0], corners[:, 1])
        cv2.fillPoly(occupied, [np.round(np.stack([col, r], axis=1) * 4).astype(np.int32)], 1, shift=2)
    return g, occupied.astype(bool)
