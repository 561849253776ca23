"""Hand-eye calibration in the twin: the ChArUco board rendered on the table, seen from arm poses
around the look pose, solved by ``common.robot.calibration.calibrate`` (the same code that
calibrates the real camera from its frames). ``mobigrasp calibrate hand-eye --twin``."""

from __future__ import annotations

import tempfile
from pathlib import Path

import cv2
import numpy as np

from common.robot import ROBOT
from common.robot.calibration import TARGET, calibrate, write_mount
from common.schemas import JointState, RGBDFrame
from services.sim.config import LOOK_POSE_RAD
from services.sim.scene import make_scene
from services.sim.sensors import WristCamera
from services.sim.twin import Twin


def twin_views(views: int = 14, seed: int = 1, spread_seed: int = 7) -> list[RGBDFrame]:
    """Frames of the calibration board in the twin, from ``views`` arm poses around the look pose."""
    with tempfile.TemporaryDirectory() as tmp:
        png = Path(tmp) / "board.png"
        cv2.imwrite(str(png), cv2.cvtColor(TARGET.image(), cv2.COLOR_GRAY2BGR))
        twin = Twin(make_scene(seed, n_objects=0), board_png=str(png))
    camera = WristCamera(twin.model)
    rng = np.random.default_rng(spread_seed)
    frames = []
    for n in range(views):
        twin.place_arm(np.array(LOOK_POSE_RAD) + rng.uniform(-1, 1, 5) * (0.12, 0.1, 0.1, 0.12, 0.6))
        twin.step(1)
        color, depth = camera.render(twin.data)
        q, _, _ = twin.joint_state()
        frames.append(RGBDFrame(stamp_ns=twin.time_ns, sequence=n, color=color, depth=depth, depth_scale_m=ROBOT.camera.depth_scale_m, intrinsics=ROBOT.camera.intrinsics(),
                                joint_state=JointState(stamp_ns=twin.time_ns, names=ROBOT.arm_joint_names, position=tuple(q.tolist()))))
    camera.close()
    return frames


def main(argv: list[str]) -> int:
    """``mobigrasp calibrate hand-eye --twin [--views N] [--write]``."""
    import argparse
    import json
    import math
    import sys

    from common.robot.kinematics import T_flange_camera, matrix_rpy

    parser = argparse.ArgumentParser(prog="mobigrasp calibrate hand-eye", description=__doc__)
    parser.add_argument("what", choices=("hand-eye",))
    parser.add_argument("--twin", action="store_true", help="calibrate in the MuJoCo twin (the board rendered on the table)")
    parser.add_argument("--views", type=int, default=14)
    parser.add_argument("--write", action="store_true", help="write the result into common/robot/description.py and regenerate")
    args = parser.parse_args(argv)
    if not args.twin:
        print("mobigrasp calibrate: only --twin for now; on the robot, views are taken while the motion service "
              "moves the arm, which is not built yet", file=sys.stderr)
        return 2
    X, used = calibrate(twin_views(args.views))
    truth = T_flange_camera()
    angle = math.degrees(math.acos(np.clip((np.trace(X[:3, :3].T @ truth[:3, :3]) - 1) / 2, -1, 1)))
    report = {"views_used": used, "mount_xyz_m": [round(float(v), 6) for v in X[:3, 3]],
              "mount_rpy_rad": [round(float(v), 6) for v in matrix_rpy(X[:3, :3])],
              "vs_description_mm": round(float(np.linalg.norm(X[:3, 3] - truth[:3, 3])) * 1000, 3), "vs_description_deg": round(angle, 4)}
    if args.write:
        import common.robot.description as description

        path = Path(description.__file__)
        path.write_text(write_mount(path.read_text(), X))
        report["written"] = str(path)
        report["next"] = "run `mobigrasp robot generate` to refresh the URDF and MJCF from it"
    print(json.dumps(report))
    return 0
