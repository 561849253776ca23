"""Global planning for the base: a costmap inflated around obstacles for the base's footprint, an
8-connected A* over it, and the smoothed, resampled path the controller follows.

Costs are floats in [0, 1]: 0 free, ``LETHAL`` (1.0) where the base's centre must not be. Outside
the grid nothing is known and nothing is planned: it reads as lethal. Lengths in metres.
"""

from __future__ import annotations

import heapq
import math
from typing import Annotated

import cv2
import numpy as np
from pydantic import Field

from common.errors import ConfigError, MobigraspError
from common.runtime.settings import NonNegative, Params
from services.base.footprint import HALF_LENGTH_M, HALF_WIDTH_M, circumscribed_radius_m, inscribed_radius_m
from services.base.grid import GridGeometry, OccupancyMap
from services.base.path import Path, PathError  # noqa: F401  (re-exported: the planner's output)

LETHAL = 1.0
INSCRIBED_COST = 0.99
"""Cost just outside the lethal radius; inflation decays from here (Nav2's 253 of 254)."""
_SQRT2 = math.sqrt(2.0)


class PlanningError(MobigraspError, RuntimeError):
    """No usable path could be planned; the message says where (world metres)."""


class NoPathError(PlanningError):
    """Start and goal are both free, but no free corridor joins them."""


class StartBlockedError(PlanningError):
    """The start is off the map, or lethal with no free cell near enough to escape to."""


class GoalBlockedError(PlanningError):
    """The goal is off the map, or lethal with no free cell within the goal tolerance."""


class CostmapError(MobigraspError, ValueError):
    """The arrays a costmap is built from do not fit its grid."""


class CostmapParams(Params):
    """How obstacles are inflated (Nav2 ``inflation_layer`` terms, metres and 1/m)."""

    safety_margin_m: NonNegative = 0.03
    """Added to the footprint's inscribed radius: the centre's lethal distance to an obstacle."""
    inflation_radius_m: NonNegative = 0.8
    """Beyond this distance from obstacles the cost is 0."""
    cost_decay_per_m: NonNegative = 5.0
    """Exponential decay of the cost with distance past the lethal radius (cost_scaling_factor)."""
    unknown_cost: Annotated[float, Field(ge=0.0, le=LETHAL)] = 0.25
    """Cost of unknown cells: below 1 they are traversable (Nav2 allow_unknown) but known free
    space is preferred; 1.0 makes them obstacles (inflated like the occupied cells)."""



class Costmap:
    """Lethal cells, inflation costs and obstacle distances on one grid.

    ``occupied`` and ``unknown`` are boolean (height, width) arrays of ``geometry``;
    ``obstacle_points_xy_world`` (N, 2, m) are extra obstacles, e.g. the live scan in the world frame.
    """

    def __init__(self, geometry: GridGeometry, occupied: np.ndarray, unknown: np.ndarray | None = None,
                 obstacle_points_xy_world: np.ndarray | None = None, params: CostmapParams = CostmapParams()) -> None:
        occupied = np.asarray(occupied, dtype=bool)
        unknown = np.zeros(geometry.shape, bool) if unknown is None else np.asarray(unknown, dtype=bool)
        if occupied.shape != geometry.shape or unknown.shape != geometry.shape:
            raise CostmapError(f"occupied {occupied.shape} / unknown {unknown.shape} for a grid of {geometry.shape}")
        self.geometry, self.params = geometry, params
        res = geometry.resolution_m
        obstacles = occupied.copy()
        if obstacle_points_xy_world is not None and len(obstacle_points_xy_world):
            pts = np.asarray(obstacle_points_xy_world, dtype=float).reshape(-1, 2)
            pts = pts[np.isfinite(pts).all(axis=1)]
            rows, cols = geometry.world_to_cell(pts[:, 0], pts[:, 1])
            inside = geometry.contains(rows, cols)
            obstacles[rows[inside], cols[inside]] = True
        if params.unknown_cost >= LETHAL:
            obstacles |= unknown
        self.obstacles = obstacles
        """Cells holding an obstacle (map, points, unknown if lethal), (height, width) bool: what
        the true footprint must not overlap."""
        self.lethal_radius_m = inscribed_radius_m() + params.safety_margin_m
        """Closer than this to an obstacle, the centre of the base is lethal, m."""
        if obstacles.any():
            centre_cells = cv2.distanceTransform((~obstacles).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
            # to the obstacle cell's near edge rather than its centre: half a cell less
            distance = np.maximum(centre_cells * res - res / 2, 0.0).astype(np.float32)
            distance[obstacles] = 0.0
        else:
            distance = np.full(geometry.shape, np.inf, np.float32)
        self.distance_m = distance
        """From each cell's centre to the near edge of the nearest obstacle cell, m: the Euclidean
        distance transform between centres less half a cell (exact along the axes, up to 0.21 cell
        too long on diagonals: 1 cm at 5 cm cells); 0 on obstacles, inf on a grid without any."""
        cost = np.where(distance < params.inflation_radius_m,
                        INSCRIBED_COST * np.exp(-params.cost_decay_per_m * np.maximum(distance - self.lethal_radius_m, 0.0)),
                        0.0).astype(np.float32)
        cost[unknown] = np.maximum(cost[unknown], params.unknown_cost)
        cost[distance < self.lethal_radius_m] = LETHAL
        self.cost = cost
        """(height, width) float32 cost in [0, 1], ``LETHAL`` where the centre must not be."""
        self.lethal = cost >= LETHAL

    @classmethod
    def from_map(cls, occupancy: OccupancyMap, obstacle_points_xy_world: np.ndarray | None = None,
                 params: CostmapParams = CostmapParams(), occupied_threshold: float = 0.65) -> "Costmap":
        """A costmap of an occupancy map (cells above ``occupied_threshold`` probability occupied)."""
        return cls(occupancy.geometry, occupancy.occupied(occupied_threshold), occupancy.unknown(),
                   obstacle_points_xy_world, params)

    def _lookup(self, field: np.ndarray, x, y, outside: float):
        rows, cols = self.geometry.world_to_cell(x, y)
        inside = self.geometry.contains(rows, cols)
        values = np.full(rows.shape, outside, dtype=float)
        values[inside] = field[rows[inside], cols[inside]]
        return float(values) if values.ndim == 0 else values

    def cost_at(self, x, y):
        """Cost of the cells under world points (scalars or arrays, m); ``LETHAL`` off the grid."""
        return self._lookup(self.cost, x, y, LETHAL)

    def lethal_at(self, x, y) -> np.ndarray:
        """Whether the base's centre may not be at (x, y) (arrays; outside the grid: lethal)."""
        g = self.geometry
        rows, cols = g.world_to_cell(x, y)
        inside = g.contains(rows, cols)
        out = np.ones(np.shape(rows), bool)
        out[inside] = self.lethal[rows[inside], cols[inside]]
        return out

    def is_free(self, x, y):
        """Whether the base's centre may be at world points (m): cost below ``LETHAL``."""
        free = np.asarray(self.cost_at(x, y)) < LETHAL
        return bool(free) if free.ndim == 0 else free

    def distance_to_obstacle_m(self, x, y):
        """Distance from world points (m) to the nearest obstacle, m (``distance_m`` of their cells);
        0 off the grid."""
        return self._lookup(self.distance_m, x, y, 0.0)

    def cells_near(self, mask: np.ndarray, x: float, y: float, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) of the cells set in ``mask`` (a grid-shaped bool array) within the square of
        half side ``radius_m`` about world (x, y), m."""
        r0, c0 = self.geometry.world_to_cell(x - radius_m, y - radius_m)
        r1, c1 = self.geometry.world_to_cell(x + radius_m, y + radius_m)
        top, left = max(int(r0), 0), max(int(c0), 0)
        rows, cols = np.nonzero(mask[top:max(int(r1) + 1, 0), left:max(int(c1) + 1, 0)])
        return rows + top, cols + left

    def pose_collides(self, x: float, y: float, yaw: float, padding_m: float = 0.0) -> bool:
        """Whether the true (padded) rectangle at pose (x m, y m, yaw rad) overlaps an obstacle cell
        or leaves the grid: exact rectangle-square separating-axis tests, for the poses where the
        circles are too coarse (the front a few centimetres from a table edge: inside the
        circumscribed circle, yet clear; or facing a wall within the lethal radius of the length)."""
        g, res = self.geometry, self.geometry.resolution_m
        reach = circumscribed_radius_m(padding_m) + res
        if not self._footprint_on_grid(x, y, yaw, padding_m):
            return True
        if self.distance_to_obstacle_m(x, y) > reach:
            return False
        rows, cols = self.cells_near(self.obstacles, x, y, reach)
        if rows.size == 0:
            return False
        cx, cy = g.cell_to_world(rows, cols)
        c, s = math.cos(yaw), math.sin(yaw)
        dx, dy = cx - x, cy - y
        hx, hy, half_cell = HALF_LENGTH_M + padding_m, HALF_WIDTH_M + padding_m, res / 2
        cell_in_base = half_cell * (abs(c) + abs(s))
        overlap = ((np.abs(c * dx + s * dy) < hx + cell_in_base) & (np.abs(-s * dx + c * dy) < hy + cell_in_base)
                   & (np.abs(dx) < half_cell + hx * abs(c) + hy * abs(s)) & (np.abs(dy) < half_cell + hx * abs(s) + hy * abs(c)))
        return bool(overlap.any())

    def _footprint_on_grid(self, x: float, y: float, yaw: float, padding_m: float) -> bool:
        c, s = abs(math.cos(yaw)), abs(math.sin(yaw))
        hx, hy = HALF_LENGTH_M + padding_m, HALF_WIDTH_M + padding_m
        ex, ey = hx * c + hy * s, hx * s + hy * c
        g = self.geometry
        return (x - ex >= g.origin_x_m and y - ey >= g.origin_y_m and x + ex <= g.origin_x_m + g.width * g.resolution_m
                and y + ey <= g.origin_y_m + g.height * g.resolution_m)


def _nearest_free_cell(costmap: Costmap, x: float, y: float, radius_m: float) -> tuple[int, int] | None:
    """The non-lethal cell whose centre is nearest (x, y) within ``radius_m``, or None."""
    rows, cols = costmap.cells_near(~costmap.lethal, x, y, radius_m)
    if rows.size == 0:
        return None
    cx, cy = costmap.geometry.cell_to_world(rows, cols)
    d = np.hypot(cx - x, cy - y)
    k = int(np.argmin(d))
    return (int(rows[k]), int(cols[k])) if d[k] <= radius_m else None


def _astar(step_cost: list[float], heuristic: list[float], width: int, start: int, goal: int) -> list[int] | None:
    """A* over a flat, padded grid (a lethal border, so no bounds checks): ``step_cost`` per cell
    (``inf`` lethal), in cell units. Returns the cells from start to goal, or None."""
    inf = math.inf
    g = [inf] * len(step_cost)
    parent = [-1] * len(step_cost)
    closed = bytearray(len(step_cost))
    straight = (1, -1, width, -width)
    diagonal = ((width + 1, 1, width), (width - 1, -1, width), (1 - width, 1, -width), (-1 - width, -1, -width))
    g[start] = 0.0
    heap = [(heuristic[start], start)]
    push, pop = heapq.heappush, heapq.heappop
    while heap:
        _, i = pop(heap)
        if closed[i]:
            continue
        if i == goal:
            cells = [i]
            while i != start:
                i = parent[i]
                cells.append(i)
            return cells[::-1]
        closed[i] = 1
        gi = g[i]
        for off in straight:
            j = i + off
            m = step_cost[j]
            if m == inf or closed[j]:
                continue
            ng = gi + m
            if ng < g[j]:
                g[j], parent[j] = ng, i
                push(heap, (ng + heuristic[j], j))
        for off, along_x, along_y in diagonal:
            j = i + off
            m = step_cost[j]
            # no cutting the corner between two lethal cells
            if m == inf or closed[j] or step_cost[i + along_x] == inf or step_cost[i + along_y] == inf:
                continue
            ng = gi + _SQRT2 * m
            if ng < g[j]:
                g[j], parent[j] = ng, i
                push(heap, (ng + heuristic[j], j))
    return None


def _segment_within_cost(costmap: Costmap, a: np.ndarray, b: np.ndarray, max_cost: float) -> bool:
    n = max(int(math.ceil(np.hypot(*(b - a)) / (costmap.geometry.resolution_m / 2))), 1)
    t = np.linspace(0.0, 1.0, n + 1)
    cost = costmap.cost_at(a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]))
    return bool(np.all(cost <= max_cost) and np.all(cost < LETHAL))


def shortcut_path(costmap: Costmap, points_xy_m: np.ndarray, cost_tolerance: float = 0.05) -> np.ndarray:
    """Line-of-sight shortcutting (string pulling): a stretch of ``points_xy_m`` (N, 2, m) is replaced
    by a straight segment when no cell along it costs more than the worst cell of the stretch plus
    ``cost_tolerance``, so the shortcut never hugs obstacles closer than the A* path did."""
    if len(points_xy_m) < 3:
        return np.asarray(points_xy_m, dtype=float)
    point_cost = np.asarray(costmap.cost_at(points_xy_m[:, 0], points_xy_m[:, 1]))
    kept = [points_xy_m[0]]
    anchor, j, worst = 0, 1, max(point_cost[0], point_cost[1])
    while j < len(points_xy_m) - 1:
        worst_with_next = max(worst, point_cost[j + 1])
        if _segment_within_cost(costmap, points_xy_m[anchor], points_xy_m[j + 1], worst_with_next + cost_tolerance):
            j, worst = j + 1, worst_with_next
        else:
            kept.append(points_xy_m[j])
            anchor, worst = j, max(point_cost[j], point_cost[j + 1])
            j += 1
    kept.append(points_xy_m[-1])
    return np.array(kept)


def resample_path(points_xy_m: np.ndarray, step_m: float) -> np.ndarray:
    """Points evenly spaced along a polyline (N, 2, m), about ``step_m`` apart, both ends kept."""
    seg = np.hypot(*np.diff(points_xy_m, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0.0:
        return points_xy_m[:1].copy()
    samples = np.linspace(0.0, s[-1], int(math.ceil(s[-1] / step_m)) + 1)
    return np.stack([np.interp(samples, s, points_xy_m[:, 0]), np.interp(samples, s, points_xy_m[:, 1])], axis=1)


def plan_path(costmap: Costmap, start_xy: tuple[float, float], goal_xy: tuple[float, float], *,
              cost_weight: float = 1.0, goal_tolerance_m: float = 0.0, start_escape_radius_m: float = 0.5,
              resample_step_m: float = 0.05, goal_yaw_rad: float | None = None, smooth: bool = True) -> Path:
    """A path (world metres) from ``start_xy`` to ``goal_xy`` over ``costmap``: A*, 8-connected,
    octile heuristic, a step costs its length times ``1 + cost_weight * cost``; then shortcut and
    resampled every ``resample_step_m``.

    A lethal start (the base too close to something) first leaves by a straight step to the nearest
    free cell within ``start_escape_radius_m``; a lethal goal is replaced by the nearest free cell
    within ``goal_tolerance_m`` (0: refused). Raises ``StartBlockedError``, ``GoalBlockedError``,
    ``NoPathError``.
    """
    if not (cost_weight >= 0.0 and goal_tolerance_m >= 0.0 and start_escape_radius_m >= 0.0 and resample_step_m > 0.0):
        raise ConfigError(f"plan_path: cost_weight={cost_weight}, goal_tolerance_m={goal_tolerance_m}, start_escape_radius_m="
                          f"{start_escape_radius_m} must be >= 0 and resample_step_m={resample_step_m} > 0")
    g = costmap.geometry
    (sx, sy), (gx, gy) = (float(v) for v in start_xy), (float(v) for v in goal_xy)
    start_cell, goal_cell = _cell_of(g, sx, sy), _cell_of(g, gx, gy)
    if start_cell is None:
        raise StartBlockedError(f"start ({sx:.3f}, {sy:.3f}) m is off the map")
    if goal_cell is None:
        raise GoalBlockedError(f"goal ({gx:.3f}, {gy:.3f}) m is off the map")
    start_blocked = bool(costmap.lethal[start_cell])
    if start_blocked:
        start_cell = _nearest_free_cell(costmap, sx, sy, start_escape_radius_m)
        if start_cell is None:
            raise StartBlockedError(f"start ({sx:.3f}, {sy:.3f}) m is lethal with no free cell within {start_escape_radius_m} m")
    goal_moved = bool(costmap.lethal[goal_cell])
    if goal_moved:
        goal_cell = _nearest_free_cell(costmap, gx, gy, goal_tolerance_m) if goal_tolerance_m > 0 else None
        if goal_cell is None:
            raise GoalBlockedError(f"goal ({gx:.3f}, {gy:.3f}) m is lethal (within {costmap.lethal_radius_m:.2f} m of an "
                                   f"obstacle) and no free cell lies within the goal tolerance {goal_tolerance_m} m")
    _, labels = cv2.connectedComponents((~costmap.lethal).astype(np.uint8), connectivity=8)
    if labels[start_cell] != labels[goal_cell]:
        raise NoPathError(f"no free corridor from ({sx:.3f}, {sy:.3f}) m to ({gx:.3f}, {gy:.3f}) m")
    cells = _search(costmap, start_cell, goal_cell, cost_weight)
    if cells is None:
        raise NoPathError(f"A* found no path from ({sx:.3f}, {sy:.3f}) m to ({gx:.3f}, {gy:.3f}) m")
    centres = np.stack(g.cell_to_world(cells[:, 0], cells[:, 1]), axis=1)
    # the exact start and goal replace their cells' centres (a lone cell gives both)
    points = np.vstack([centres[0] if start_blocked else (sx, sy), centres[1:-1], centres[-1] if goal_moved else (gx, gy)])
    if smooth:
        points = shortcut_path(costmap, points)
    if start_blocked:
        points = np.vstack([[sx, sy], points])
    return Path(resample_path(points, resample_step_m), goal_yaw_rad)


def _cell_of(g: GridGeometry, x: float, y: float) -> tuple[int, int] | None:
    row, col = g.world_to_cell(x, y)
    return (int(row), int(col)) if bool(g.contains(row, col)) else None


def _search(costmap: Costmap, start_cell: tuple[int, int], goal_cell: tuple[int, int], cost_weight: float) -> np.ndarray | None:
    """A* between two cells; (M, 2) (row, col) cells or None."""
    height, width = costmap.geometry.shape
    padded = np.full((height + 2, width + 2), np.inf)
    padded[1:-1, 1:-1] = np.where(costmap.lethal, np.inf, 1.0 + cost_weight * costmap.cost)
    rows, cols = np.indices(padded.shape)
    dr, dc = np.abs(rows - (goal_cell[0] + 1)), np.abs(cols - (goal_cell[1] + 1))
    # octile distance, times a hair over 1 to break ties towards the goal (paths within 0.1 %)
    heuristic = (np.maximum(dr, dc) + (_SQRT2 - 1.0) * np.minimum(dr, dc)) * 1.001
    flat = lambda cell: (cell[0] + 1) * (width + 2) + cell[1] + 1  # noqa: E731
    found = _astar(padded.ravel().tolist(), heuristic.ravel().tolist(), width + 2, flat(start_cell), flat(goal_cell))
    if found is None:
        return None
    rows_p, cols_p = np.divmod(np.asarray(found), width + 2)
    return np.stack([rows_p - 1, cols_p - 1], axis=1)
