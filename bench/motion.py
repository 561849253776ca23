"""Motion planning on this CPU: placo IK on the generated URDF and ruckig streaming.

* ``ik_success_rate``, ``ik_error_mm`` (p99, checked with our DH FK; target <= 1) and
  ``ik_solve_ms`` p50/p99 over ``--targets`` random targets in the grasping workspace that an
  independent solver reaches top-down (``services/sim/truth.py``); the baseline in the same run is
  that solver (damped Gauss-Newton on numerical derivatives): ``ik_speed_ratio`` = placo / baseline.
* ``ruckig_update_us`` p50: one control cycle of the 5-joint streamer.
* ``moving_target_error_mm`` (p99; target <= 10): the arm streams to a target, which moves 5 cm in a
  random direction when 40 % of the way there; IK is solved again and ruckig follows. The final
  TCP against the moved target.
* ``grasp_success_rate``: null until the grasp action lands (issue #6).
Last line: one JSON object. Usage: ``.venv/bin/python bench/motion.py [--targets 200]``.
"""

from __future__ import annotations

import argparse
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


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--targets", type=int, default=200)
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
    for target in targets[:50]:
        start = ik.solve(targets[int(rng.integers(len(targets)))], "top").q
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
    report["targets_met"] = {"ik_error_mm<=1": report["ik_error_mm"] <= 1.0, "moving_target_error_mm<=10": report["moving_target_error_mm"] <= 10.0}
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
