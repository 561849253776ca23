"""``mobigrasp map build|save|show`` and ``mobigrasp navigate``: the base's map and goals from a
terminal, on the robot as in the twin.

* ``map build``: start a fresh map where the base stands (``--start``, its pose in the new map),
  drive through ``--waypoints`` (Navigate goals, in turn) while it maps, and save it (``--out``).
* ``map save FILE``: the base's map as FILE.yaml + FILE.pgm (ROS map_server's format, which
  map_server, nav2's map_server and RViz read) and the path driven as FILE.path.csv.
* ``map show FILE.yaml --out PNG``: the map as a picture with the path driven (from
  FILE.path.csv, if there) in red, start green, end blue; ``--live`` asks the base instead.
* ``navigate X,Y[,YAW]``: one Navigate goal; prints the feedback, exits 0 when it succeeded.
"""

from __future__ import annotations

import argparse
import asyncio
import csv
import json
import math
import sys
from pathlib import Path

import cv2
import numpy as np

from common.bus import Bus, BusConfig, keys
from common.bus.action import ActionClient, GoalFailed
from common.bus.errors import BusError, GoalRejected
from common.bus.options import bus_config, bus_options
from common.runtime.clock import bus_clock
from common.schemas import LocalizeRequest, MapRequest, NavigationGoal, OccupancyGridMap, Pose2D
from services.base.grid import GridGeometry, MapFileError, OccupancyMap


def parse_pose(text: str) -> Pose2D:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not X,Y[,YAW] in metres and radians") from None
    if len(values) not in (2, 3) or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"{text!r} is not X,Y[,YAW] in metres and radians")
    return Pose2D(x_m=values[0], y_m=values[1], yaw_rad=values[2] if len(values) == 3 else 0.0)


def parse_waypoints(text: str) -> list[Pose2D]:
    return [parse_pose(part) for part in text.split(";") if part.strip()]


def to_map(message: OccupancyGridMap) -> tuple[OccupancyMap, np.ndarray]:
    g = GridGeometry(message.resolution_m, message.origin_x_m, message.origin_y_m, message.cells.shape[1], message.cells.shape[0])
    path = np.zeros((0, 2)) if message.path_xy_m is None else np.asarray(message.path_xy_m, dtype=float).reshape(-1, 2)
    grid = OccupancyMap.from_ros(g, message.cells)
    if message.surface_xy_m is not None:  # where in its cell each wall was seen (see OccupancyGridMap)
        rows, cols = np.nonzero(message.cells > 65)
        grid.hit_sum[rows, cols] = np.asarray(message.surface_xy_m, dtype=np.float32).reshape(-1, 2)
        grid.hit_count[rows, cols] = 1.0
    return grid, path


def save(message: OccupancyGridMap, yaml_path: Path) -> Path:
    grid, path = to_map(message)
    out = grid.save(yaml_path)
    with open(out.with_suffix(".path.csv"), "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["x_m", "y_m"])
        writer.writerows(np.round(path, 4).tolist())
    return out


def render(grid: OccupancyMap, path: np.ndarray, scale: int = 4) -> np.ndarray:
    """BGR picture: free white, occupied black, unknown grey; the path red, start green, end blue."""
    p = grid.probability()
    image: np.ndarray = np.full(grid.geometry.shape, 128, np.uint8)
    image[p < 0.35] = 255
    image[p > 0.65] = 0
    image = cv2.cvtColor(image[::-1], cv2.COLOR_GRAY2BGR)
    image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    if len(path):
        r, c = grid.geometry.fractional(path[:, 0], path[:, 1])
        pts = np.stack([(c + 0.5) * scale, (grid.geometry.height - r - 0.5) * scale], axis=1).round().astype(np.int32)
        cv2.polylines(image, [pts], False, (0, 0, 255), 2)
        cv2.circle(image, tuple(int(v) for v in pts[0]), 6, (0, 160, 0), -1)
        cv2.circle(image, tuple(int(v) for v in pts[-1]), 6, (255, 0, 0), -1)
    return image


async def _navigate(bus: Bus, goal: NavigationGoal, timeout_s: float) -> bool:
    clock = await bus_clock(bus)
    handle = await ActionClient(bus, keys.NAVIGATE, clock_ns=clock.now_ns).send_goal(goal)
    result = asyncio.ensure_future(handle.result(timeout_s=timeout_s))

    async def follow() -> None:
        async for f in handle.feedback():
            print(f"  {f.phase}: ({f.pose.x_m:.2f}, {f.pose.y_m:.2f}), {f.distance_remaining_m:.2f} m to go", flush=True)
    follower = asyncio.create_task(follow())
    try:
        outcome = await result
    finally:
        follower.cancel()
        handle.close()
    print(json.dumps({"outcome": outcome.outcome, "reason": outcome.reason,
                      "pose": [round(outcome.pose.x_m, 3), round(outcome.pose.y_m, 3), round(outcome.pose.yaw_rad, 3)]}), flush=True)
    return outcome.outcome == "succeeded"


async def _build(config: BusConfig, start: Pose2D, waypoints: list[Pose2D], out: Path | None, timeout_s: float) -> int:
    async with await Bus.open(config, retry_until_s=10.0) as bus:
        answer = await bus.query(keys.BASE_LOCALIZE, LocalizeRequest(pose=start, reset_map=True))
        if not answer.accepted:
            print(f"mobigrasp map build: the base refused a fresh map: {answer.reason}", file=sys.stderr)
            return 1
        await asyncio.sleep(1.0)  # the first scans go in
        ok = True
        for i, waypoint in enumerate(waypoints):
            print(f"waypoint {i + 1}/{len(waypoints)}: ({waypoint.x_m:.2f}, {waypoint.y_m:.2f}, {waypoint.yaw_rad:.2f})", flush=True)
            ok = await _navigate(bus, NavigationGoal(mode="pose", pose=waypoint), timeout_s) and ok
        if out is not None:
            print(f"map: {save(await bus.query(keys.BASE_MAP, MapRequest()), out)}")
        return 0 if ok else 1


async def _save(config: BusConfig, out: Path) -> int:
    async with await Bus.open(config, retry_until_s=10.0) as bus:
        print(f"map: {save(await bus.query(keys.BASE_MAP, MapRequest()), out)}")
    return 0


async def _show_live(config: BusConfig) -> tuple[OccupancyMap, np.ndarray]:
    async with await Bus.open(config, retry_until_s=10.0) as bus:
        return to_map(await bus.query(keys.BASE_MAP, MapRequest()))


def _read_path(yaml_path: Path) -> np.ndarray:
    csv_path = yaml_path.with_suffix(".path.csv")
    if not csv_path.exists():
        return np.zeros((0, 2))
    rows = list(csv.reader(open(csv_path)))[1:]
    try:
        return np.array([[float(x), float(y)] for x, y in rows]).reshape(-1, 2)
    except ValueError as exc:
        raise MapFileError(f"{csv_path}: not x_m,y_m rows: {exc}") from exc


def main(argv: list[str] | None = None, prog: str = "mobigrasp map") -> int:
    parser = argparse.ArgumentParser(prog=prog, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="action", required=True)
    build = sub.add_parser("build", help="a fresh map, driven through waypoints, saved")
    build.add_argument("--start", type=parse_pose, default=Pose2D(x_m=0.0, y_m=0.0, yaw_rad=0.0), help="the base's pose in the new map, X,Y[,YAW]")
    build.add_argument("--waypoints", type=parse_waypoints, default=[], help='"X,Y[,YAW];X,Y[,YAW];..." in the map, m and rad')
    build.add_argument("--out", type=Path, help="save it as OUT.yaml + OUT.pgm")
    build.add_argument("--timeout", type=float, default=120.0, help="per waypoint, s")
    save_ = sub.add_parser("save", help="save the base's map (PGM + YAML) and its path")
    save_.add_argument("out", type=Path)
    show = sub.add_parser("show", help="a PNG of a map with the robot's path")
    show.add_argument("map", type=Path, nargs="?", help="a map_server YAML (or --live)")
    show.add_argument("--live", action="store_true", help="the base's map now, with its path")
    show.add_argument("--out", type=Path, required=True)
    for p in (build, save_, show):
        bus_options(p)
    args = parser.parse_args(argv)
    try:
        if args.action == "build":
            return asyncio.run(_build(bus_config(args), args.start, args.waypoints, args.out, args.timeout))
        if args.action == "save":
            return asyncio.run(_save(bus_config(args), args.out))
        if args.live:
            grid, path = asyncio.run(_show_live(bus_config(args)))
        elif args.map is not None:
            grid, path = OccupancyMap.load(args.map), _read_path(args.map)
        else:
            parser.error("map show needs a map file or --live")
        args.out.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(args.out), render(grid, path))
        print(f"picture: {args.out} ({len(path)} path points)")
        return 0
    except MapFileError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    except (BusError, GoalRejected, GoalFailed, TimeoutError) as exc:
        print(f"{prog}: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1


def navigate_main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="mobigrasp navigate", description="drive the base to a pose in the map")
    parser.add_argument("pose", type=parse_pose, help="X,Y[,YAW] in the map, m and rad")
    parser.add_argument("--timeout", type=float, default=120.0)
    bus_options(parser)
    args = parser.parse_args(argv)

    async def run() -> bool:
        async with await Bus.open(bus_config(args), retry_until_s=10.0) as bus:
            return await _navigate(bus, NavigationGoal(mode="pose", pose=args.pose), args.timeout)
    try:
        return 0 if asyncio.run(run()) else 1
    except (BusError, GoalRejected, GoalFailed, TimeoutError) as exc:
        print(f"mobigrasp navigate: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
