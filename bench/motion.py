"""Motion planning on this CPU: placo IK on the generated URDF and ruckig streaming.

* ``ik_success_rate``, ``ik_error_mm`` (p99, checked with our DH FK; target <= 1) and
  ``ik_solve_ms`` p50/p99 over ``--targets`` random targets in the grasping workspace that an
  independent solver reaches top-down (``services/sim/truth.py``); the baseline in the same run is
  that solver (damped Gauss-Newton on numerical derivatives): ``ik_speed_ratio`` = placo / baseline.
* ``ruckig_update_us`` p50: one control cycle of the 5-joint streamer.
* ``moving_target_error_mm`` (p99; target <= 10): the arm streams to a target, which moves 5 cm in a
  random direction when 40 % of the way there; IK is solved again and ruckig follows. The final
  TCP against the moved target.
* ``grasp_success_rate`` (target >= 0.9): the whole stack as deployed in the twin (router, sim,
  vision, gripper, motion processes), one grasp goal per in-reach object of the scenes of
  ``--seeds`` (in reach: the motion service's planner finds a top-down grasp and approach line for
  the object's true pose from where the robot stands; the others need the base, issue #7),
  pointed out by a click at its most interior pixel in the wrist view, the force profile by kind.
  A success is the goal's ``succeeded`` with ``held``, checked against the twin's ground truth: the
  object 5 cm up or more after the lift, not crushed. The world is rebuilt before each goal.
  ``grasp_trials`` lists each outcome, phase, reason and duration.
Last line: one JSON object. Usage: ``.venv/bin/python bench/motion.py [--targets 200] [--seeds 0-9] [--no-grasp]``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from common.robot.kinematics import T_base_arm, fk  # noqa: E402
from services.motion.ik import ArmIK, IKError  # noqa: E402
from services.motion.trajectory import JointStreamer  # noqa: E402
from services.sim.truth import reachable_grasp_targets, top_down_pose  # noqa: E402
from tests.support.stack import wait_alive  # noqa: E402


async def grasp_trials(seeds, max_grasps: int | None = None) -> list[dict]:
    from bench.gripper import PROFILE  # the same profile by kind as the gripper's own benchmark
    from bench.judge import graspable
    from bench.stack import pick_once, router_and
    from common.bus import Bus, BusConfig, keys
    from common.bus.action import ActionClient
    from common.runtime.clock import bus_clock
    from common.schemas import PromptPoint, SegmentationPrompt
    from services.sim.truth import view, visible_objects

    seeds = list(seeds)
    trials: list[dict] = []
    services = [["services.sim", "--set", f"seed={seeds[0]}", "--set", "lidar_hz=0"], ["services.vision"], ["services.gripper"], ["services.motion"]]
    with router_and(*services, sim_time=True) as (port, _):  # as a sim deployment: a loaded machine's slower twin sets the pace
        async with await Bus.open(BusConfig(robot="bench", connect=(f"tcp/127.0.0.1:{port}",)), retry_until_s=10) as bus:
            for name in ("sim", "vision", "gripper", "motion"):
                await wait_alive(bus, name, timeout_s=60)
            client, ik = ActionClient(bus, keys.GRASP, clock_ns=(await bus_clock(bus)).now_ns), ArmIK()
            truth = bus.subscribe(keys.SIM_TRUTH, policy="latest")
            for seed in seeds:
                _, _, geoms, twin = view(seed)
                clicks = {obj.name: click for obj, _, click in visible_objects(twin, geoms)}
                for obj in twin.spec.objects:
                    if obj.name not in clicks or not graspable(twin, obj, ik):
                        continue
                    if max_grasps is not None and len(trials) >= max_grasps:
                        break
                    x, y = clicks[obj.name]
                    prompt = SegmentationPrompt(points=(PromptPoint(x_px=x, y_px=y),))
                    pick = await pick_once(bus, client, truth, seed, obj.name, prompt, PROFILE[obj.kind], timeout_s=120)
                    trials.append({"seed": seed, "object": f"{obj.color} {obj.kind}", **{k: v for k, v in pick.items() if k != "held"}})
                    print(json.dumps(trials[-1]), file=sys.stderr, flush=True)
    return trials


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--targets", type=int, default=200)
    parser.add_argument("--seeds", default="0-9", help="scenes for the grasp trials, A-B")
    parser.add_argument("--no-grasp", action="store_true", help="skip the grasp trials (the stack in the twin)")
    parser.add_argument("--max-grasps", type=int, default=None, help="stop the grasp trials after this many (a smoke run)")
    args = parser.parse_args()
    ik = ArmIK()
    T = T_base_arm()
    T_inv = np.linalg.inv(T)
    targets = reachable_grasp_targets(args.targets, seed=7)
    solved, errors, times, base_times = 0, [], [], []
    for target in targets:
        t0 = time.perf_counter()
        try:
            result = ik.solve(target, "top")
        except IKError:
            times.append(time.perf_counter() - t0)
            continue
        times.append(time.perf_counter() - t0)
        solved += 1
        errors.append(np.linalg.norm((T @ fk(result.q, "tcp"))[:3, 3] - target))
        t0 = time.perf_counter()
        top_down_pose((T_inv @ np.append(target, 1.0))[:3], 0.0)
        base_times.append(time.perf_counter() - t0)

    streamer = JointStreamer(0.01)
    update_us = []
    rng = np.random.default_rng(3)
    moving_errors = []
    for i, target in enumerate(targets[:50]):
        other = (i + 1 + int(rng.integers(len(targets) - 1))) % len(targets)  # any target but this one: a motion to follow
        start = ik.solve(targets[other], "top").q
        goal = ik.solve(target, "top").q
        streamer.reset(start)
        streamer.set_target(goal)
        total = np.abs(goal - start).max()
        moved = None
        for _ in range(3000):
            t0 = time.perf_counter()
            sp = streamer.step()
            update_us.append((time.perf_counter() - t0) * 1e6)
            if moved is None and np.abs(sp.position - start).max() >= 0.4 * total:
                direction = rng.normal(size=3)
                moved = target + 0.05 * direction / np.linalg.norm(direction)
                try:
                    streamer.set_target(ik.solve(moved, "auto").q)
                except IKError:
                    moved = target  # moved out of reach: the old target stands
            if sp.finished:
                break
        final = (T @ fk(sp.position, "tcp"))[:3, 3]
        moving_errors.append(np.linalg.norm(final - (moved if moved is not None else target)))

    err_mm = np.array(errors) * 1e3
    report = {
        "targets": len(targets), "ik_success_rate": round(solved / len(targets), 4),
        "ik_error_mm": round(float(np.percentile(err_mm, 99)), 4), "ik_error_mm_max": round(float(err_mm.max()), 4),
        "ik_solve_ms_p50": round(float(np.median(times)) * 1e3, 3), "ik_solve_ms_p99": round(float(np.percentile(times, 99)) * 1e3, 3),
        "baseline_solve_ms_p50": round(float(np.median(base_times)) * 1e3, 3),
        "ik_speed_ratio": round(float(np.median(times) / np.median(base_times)), 3),
        "ruckig_update_us": round(float(np.median(update_us)), 2),
        "moving_target_error_mm": round(float(np.percentile(np.array(moving_errors) * 1e3, 99)), 3),
        "grasp_success_rate": None,
    }
    if not args.no_grasp:
        a, _, b = args.seeds.partition("-")
        trials = asyncio.run(grasp_trials(range(int(a), int(b or a) + 1), args.max_grasps))
        report["grasp_trials"] = trials
        report["grasp_success_rate"] = round(sum(t["success"] for t in trials) / len(trials), 3) if trials else None
        report["targets_met"] = {}
    report["targets_met"] = {"ik_error_mm<=1": report["ik_error_mm"] <= 1.0, "moving_target_error_mm<=10": report["moving_target_error_mm"] <= 10.0}
    if report["grasp_success_rate"] is not None:
        report["targets_met"]["grasp_success_rate>=0.9"] = report["grasp_success_rate"] >= 0.9
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
