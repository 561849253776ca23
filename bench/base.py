"""The base in the twin, as deployed (router, sim and base processes; vision, gripper and motion for
the approach and the far grasps), over the rooms of ``--seeds``.

* Navigation: the world is rebuilt with the robot at the origin, the base starts a fresh map there
  (``base/localize`` with ``reset_map``), and drives to ``--goals`` poses in turn, drawn in the
  room's free space (the robot fits there at any heading, 10 cm to spare) at least 1.5 m apart.
  ``nav_success_rate`` (target >= 0.95): ``succeeded`` and truly within 10 cm and 0.15 rad of the
  goal. ``collisions`` (target 0): the twin's count of contacts of the robot with walls, furniture
  or tables during the drives. ``path_ratio``: the distance truly driven over the shortest
  feasible path (the planner's own A* with no cost weighting on the true room, the footprint's
  inscribed circle as clearance), median. ``loc_error_m``: the base's ``base/pose`` against the
  true pose while driving, median and p95.
* Approach: the robot is put 0.2-0.35 m back from where it can reach the work table, turned by up
  to 0.15 rad; an object is pointed out by a click and confirmed (vision tracks it); the Approach
  action asks for it 0.49 m ahead. ``approach_error_m`` (target <= 0.03): where the object truly
  is in ``base_link`` at the end against where it was asked to be, median and p95.
* ``far_grasp_success_rate`` (target >= 0.8): from the same kind of start, a grasp goal on the
  clicked object: out of reach, motion asks the base to approach, then grasps. A success is
  ``succeeded`` with ``held``, the object 5 cm up after the lift, not crushed.
The objects are those motion can grasp from the origin (``services/sim/truth.py: graspable``) and
that the wrist camera sees from the start. Last line: one JSON object. Usage:
``.venv/bin/python bench/base.py [--seeds 0-9] [--goals 3] [--no-grasp]``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from services.base.footprint import circumscribed_radius_m  # noqa: E402
from services.base.planner import Costmap, CostmapParams, PlanningError, plan_path  # noqa: E402
from services.sim.scene import make_scene  # noqa: E402
from tests.support.rooms import room_obstacles  # noqa: E402
from tests.support.stack import wait_alive  # noqa: E402

STANDOFF_M = 0.49


def draw_goals(seed: int, n: int, rng: np.random.Generator) -> list[tuple[float, float, float]]:
    g, occupied = room_obstacles(seed)
    spec = make_scene(seed)
    walls = [b for b in spec.boxes if b.name.startswith("wall")]
    xs = [b.center_m[0] for b in walls if "front" in b.name or "back" in b.name]
    ys = [b.center_m[1] for b in walls if "left" in b.name or "right" in b.name]
    clearance = cv2.distanceTransform((~occupied).astype(np.uint8), cv2.DIST_L2, 5) * g.resolution_m
    goals: list[tuple[float, float, float]] = []
    last = (0.0, 0.0)
    for _ in range(10_000):
        if len(goals) == n:
            break
        x, y = float(rng.uniform(min(xs), max(xs))), float(rng.uniform(min(ys), max(ys)))
        row, col = g.world_to_cell(x, y)
        if clearance[int(row), int(col)] < circumscribed_radius_m() + 0.1 or math.hypot(x - last[0], y - last[1]) < 1.5:
            continue
        goals.append((x, y, float(rng.uniform(-math.pi, math.pi))))
        last = (x, y)
    return goals


def shortest_m(seed: int, start, goal) -> float:
    g, occupied = room_obstacles(seed)
    costmap = Costmap(g, occupied, params=CostmapParams(safety_margin_m=0.0))
    try:
        return plan_path(costmap, start[:2], goal[:2], cost_weight=0.0, smooth=True).length_m
    except PlanningError:
        return math.nan


async def navigation_trials(bus, seeds, n_goals: int) -> tuple[list[dict], list[float]]:
    from common.bus import keys
    from common.bus.action import ActionClient, GoalFailed
    from common.schemas import LocalizeRequest, NavigationGoal, NavigationResult, Pose2D, SimReset

    client = ActionClient(bus, keys.NAVIGATE)
    truth = bus.subscribe(keys.SIM_TRUTH, policy="latest")
    poses = bus.subscribe(keys.BASE_POSE, policy="fifo", depth=64)
    recent: list = []  # the base's poses (stamp, x, y), to compare with the truth of the same instant

    async def follow_poses() -> None:
        async for p in poses:
            recent.append((p.stamp_ns, p.pose.x_m, p.pose.y_m))
            del recent[:-64]
    follower = asyncio.create_task(follow_poses())
    trials, loc_errors = [], []
    rng = np.random.default_rng(11)
    for seed in seeds:
        await bus.query(keys.SIM_RESET, SimReset(seed=seed))
        await bus.query(keys.BASE_LOCALIZE, LocalizeRequest(pose=Pose2D(x_m=0.0, y_m=0.0, yaw_rad=0.0), reset_map=True))
        await asyncio.sleep(1.0)
        for goal in draw_goals(seed, n_goals, rng):
            start = await truth.recv(timeout_s=5)
            start_xy = start.base_position_m[:2]
            handle = await client.send_goal(NavigationGoal(mode="pose", pose=Pose2D(x_m=goal[0], y_m=goal[1], yaw_rad=goal[2])))
            result_task = asyncio.ensure_future(handle.result(timeout_s=120))
            driven, last, t0 = 0.0, start_xy, time.monotonic()
            while not result_task.done():
                t = await truth.recv(timeout_s=5)
                driven += math.hypot(t.base_position_m[0] - last[0], t.base_position_m[1] - last[1])
                last = t.base_position_m[:2]
                await asyncio.sleep(0.03)  # the pose of the scan at the truth's instant arrives
                same = [r for r in recent if abs(r[0] - t.stamp_ns) <= 2_000_000]
                if same:
                    loc_errors.append(math.hypot(same[0][1] - t.base_position_m[0], same[0][2] - t.base_position_m[1]))
            try:
                result = result_task.result()
            except (TimeoutError, GoalFailed) as exc:  # no result in time: a failed trial, the goal canceled
                with contextlib.suppress(Exception):
                    await handle.cancel("benchmark timeout")
                result = NavigationResult(stamp_ns=0, outcome="failed", pose=Pose2D(x_m=0.0, y_m=0.0, yaw_rad=0.0),
                                          reason=f"no result: {type(exc).__name__} {exc}")
            end = await truth.recv(timeout_s=5)
            error = math.hypot(end.base_position_m[0] - goal[0], end.base_position_m[1] - goal[1])
            yaw_error = abs(math.atan2(math.sin(end.base_yaw_rad - goal[2]), math.cos(end.base_yaw_rad - goal[2])))
            shortest = shortest_m(seed, start_xy, goal)
            trials.append({"seed": seed, "goal": [round(v, 2) for v in goal], "success": result.outcome == "succeeded" and error <= 0.1 and yaw_error <= 0.15,
                           "outcome": result.outcome, "reason": result.reason[:120], "error_m": round(error, 3), "yaw_error_rad": round(yaw_error, 3),
                           "collisions": end.collisions - start.collisions, "driven_m": round(driven, 2), "shortest_m": round(shortest, 2),
                           "seconds": round(time.monotonic() - t0, 1)})
            print(json.dumps(trials[-1]), file=sys.stderr, flush=True)
    follower.cancel()
    return trials, loc_errors


def far_starts(seeds, rng):
    """(seed, start pose, object, click) for each object graspable from the origin and seen from a
    start 0.2-0.35 m back."""
    from bench.judge import graspable
    from services.motion.ik import ArmIK
    from services.sim.truth import view, visible_objects

    ik = ArmIK()
    for seed in seeds:
        at_origin = view(seed)[3]
        start = (-float(rng.uniform(0.2, 0.35)), float(rng.uniform(-0.05, 0.05)), float(rng.uniform(-0.15, 0.15)))
        _, _, geoms, twin = view(seed, settle_steps=300, base_pose=start)
        for obj, _, click in visible_objects(twin, geoms):
            if graspable(at_origin, obj, ik):
                yield seed, start, obj, click


async def reset_at(bus, seed: int, start) -> None:
    from common.bus import keys
    from common.schemas import LocalizeRequest, Pose2D, SimReset

    pose = Pose2D(x_m=start[0], y_m=start[1], yaw_rad=start[2])
    await bus.query(keys.SIM_RESET, SimReset(seed=seed, base_pose=pose))
    await bus.query(keys.BASE_LOCALIZE, LocalizeRequest(pose=pose, reset_map=True))
    await asyncio.sleep(2.0)  # the objects settle, frames and scans flow again


async def approach_trial(bus, seed: int, start, obj, click) -> dict:
    from common.bus import keys
    from common.bus.action import ActionClient, GoalFailed
    from common.schemas import NavigationGoal, NavigationResult, OperatorPrompt, Pose2D, PromptPoint, SegmentationPrompt, SegmentationRequest

    await reset_at(bus, seed, start)
    frame = await bus.subscribe(keys.CAMERA_RGBD, camera="wrist", policy="latest").recv(timeout_s=5)
    ref = frame.ref()
    prompt = SegmentationPrompt(points=(PromptPoint(x_px=click[0], y_px=click[1]),))
    track_id = f"approach-{seed}-{obj.name}"
    await bus.query(keys.SEGMENT, SegmentationRequest(request_id=track_id, frame_ref=ref, prompt=prompt))
    await bus.publish(keys.OPERATOR_PROMPT, OperatorPrompt(stamp_ns=frame.stamp_ns, prompt_id=track_id, source="click", intent="confirm",
                                                           prompt=prompt, frame_ref=ref))
    t0 = time.monotonic()
    handle = await ActionClient(bus, keys.NAVIGATE).send_goal(NavigationGoal(mode="approach", track_id=track_id, standoff_m=STANDOFF_M,
                                                                             position_tolerance_m=0.02, yaw_tolerance_rad=0.05))
    try:
        result = await handle.result(timeout_s=90)
    except (TimeoutError, GoalFailed) as exc:
        with contextlib.suppress(Exception):
            await handle.cancel("benchmark timeout")
        result = NavigationResult(stamp_ns=0, outcome="failed", pose=Pose2D(x_m=0.0, y_m=0.0, yaw_rad=0.0), reason=f"no result: {exc}")
    truth = await bus.subscribe(keys.SIM_TRUTH, policy="latest").recv(timeout_s=5)
    o = next(o for o in truth.objects if o.name == obj.name)
    c, s = math.cos(truth.base_yaw_rad), math.sin(truth.base_yaw_rad)
    dx, dy = o.position_m[0] - truth.base_position_m[0], o.position_m[1] - truth.base_position_m[1]
    in_base = (c * dx + s * dy, -s * dx + c * dy)
    error = math.hypot(in_base[0] - STANDOFF_M, in_base[1])
    return {"seed": seed, "object": f"{obj.color} {obj.kind}", "outcome": result.outcome, "reason": result.reason[:120],
            "error_m": round(error, 4), "target_in_base_m": [round(v, 3) for v in in_base], "seconds": round(time.monotonic() - t0, 1)}


async def far_grasp_trial(bus, seed: int, start, obj, click) -> dict:
    from bench.gripper import PROFILE
    from common.bus import keys
    from common.bus.action import ActionClient, GoalFailed
    from common.schemas import GraspGoal, GraspResult, PromptPoint, SegmentationPrompt

    await reset_at(bus, seed, start)
    truth = bus.subscribe(keys.SIM_TRUTH, policy="latest")
    before = await truth.recv(timeout_s=5)
    z0 = next(o for o in before.objects if o.name == obj.name).position_m[2]
    t0 = time.monotonic()
    goal = GraspGoal(prompt=SegmentationPrompt(points=(PromptPoint(x_px=click[0], y_px=click[1]),)), profile=PROFILE[obj.kind])
    handle = await ActionClient(bus, keys.GRASP).send_goal(goal)
    try:
        result = await handle.result(timeout_s=180)
    except (TimeoutError, GoalFailed) as exc:
        with contextlib.suppress(Exception):
            await handle.cancel("benchmark timeout")
        result = GraspResult(stamp_ns=0, outcome="failed", phase="locate", reason=f"no result: {exc}")
    await asyncio.sleep(0.5)
    after = await truth.recv(timeout_s=5)
    o = next(o for o in after.objects if o.name == obj.name)
    success = result.outcome == "succeeded" and result.held and o.position_m[2] - z0 > 0.05 and not o.crushed
    return {"seed": seed, "object": f"{obj.color} {obj.kind}", "success": bool(success), "outcome": result.outcome, "phase": result.phase,
            "reason": result.reason[:160], "lifted_m": round(o.position_m[2] - z0, 3), "crushed": o.crushed,
            "collisions": after.collisions - before.collisions, "seconds": round(time.monotonic() - t0, 1)}


async def run(seeds, n_goals: int, grasp: bool) -> dict:
    from bench.stack import router_and
    from common.bus import Bus, BusConfig

    names = ["sim", "base"] + (["vision", "gripper", "motion"] if grasp else [])
    services = [["services.sim", "--set", f"seed={seeds[0]}"] + ([] if grasp else ["--set", "camera_hz=0"]), ["services.base"]]
    services += [["services.vision"], ["services.gripper"], ["services.motion"]] if grasp else []
    report: dict = {}
    with router_and(*services) as (port, _):
        async with await Bus.open(BusConfig(robot="bench", connect=(f"tcp/127.0.0.1:{port}",)), retry_until_s=10) as bus:
            for name in names:
                await wait_alive(bus, name, timeout_s=60)
            nav, loc = await navigation_trials(bus, seeds, n_goals)
            ratios = [t["driven_m"] / t["shortest_m"] for t in nav if t["success"] and t["shortest_m"] > 0]
            report.update({
                "nav_trials": len(nav), "nav_success_rate": round(float(np.mean([t["success"] for t in nav])), 3) if nav else None,
                "collisions": int(sum(t["collisions"] for t in nav)),
                "path_ratio": round(float(np.median(ratios)), 3) if ratios else None,
                "loc_error_m": round(float(np.median(loc)), 4) if loc else None,
                "loc_error_m_p95": round(float(np.percentile(loc, 95)), 4) if loc else None,
                "nav_trial_list": nav,
            })
            if grasp:
                starts = list(far_starts(seeds, np.random.default_rng(5)))
                approaches, grasps = [], []
                for seed, start, obj, click in starts:
                    approaches.append(await approach_trial(bus, seed, start, obj, click))
                    print(json.dumps(approaches[-1]), file=sys.stderr, flush=True)
                for seed, start, obj, click in starts:
                    grasps.append(await far_grasp_trial(bus, seed, start, obj, click))
                    print(json.dumps(grasps[-1]), file=sys.stderr, flush=True)
                errors = [t["error_m"] for t in approaches if t["outcome"] == "succeeded"]
                report.update({
                    "approach_trials": len(approaches),
                    "approach_success_rate": round(len(errors) / len(approaches), 3) if approaches else None,
                    "approach_error_m": round(float(np.median(errors)), 4) if errors else None,
                    "approach_error_m_p95": round(float(np.percentile(errors, 95)), 4) if errors else None,
                    "far_grasp_trials": len(grasps),
                    "far_grasp_success_rate": round(float(np.mean([t["success"] for t in grasps])), 3) if grasps else None,
                    "approach_trial_list": approaches, "far_grasp_trial_list": grasps,
                })
    return report


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", default="0-9", help="rooms, A-B")
    parser.add_argument("--goals", type=int, default=3, help="navigation goals per room")
    parser.add_argument("--no-grasp", action="store_true", help="navigation only (no vision, gripper, motion)")
    args = parser.parse_args()
    a, _, b = args.seeds.partition("-")
    seeds = list(range(int(a), int(b or a) + 1))
    t0 = time.monotonic()
    report = asyncio.run(run(seeds, args.goals, not args.no_grasp))
    report["seeds"] = args.seeds
    report["wall_s"] = round(time.monotonic() - t0, 1)
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
