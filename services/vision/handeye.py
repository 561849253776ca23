"""Hand-eye calibration from ChArUco board views: detect the board, estimate its pose in each
view (PnP with the frame's intrinsics), pair each with the flange pose from FK at that view's
joint state, and solve ``T_flange_camera`` (``common.robot.calibration.solve_ax_xb``)."""

from __future__ import annotations

import cv2
import numpy as np

from common.errors import MobigraspError
from common.robot.calibration import TARGET, CharucoTarget, solve_ax_xb
from common.robot.kinematics import fk
from common.schemas import RGBDFrame


class CalibrationError(MobigraspError, ValueError):
    """Too few usable views, or a view where the board cannot be seen well enough."""


def board_pose(frame: RGBDFrame, target: CharucoTarget = TARGET, min_corners: int = 8) -> np.ndarray:
    """``T_camera_board`` from one frame; CalibrationError if the board is not seen well."""
    board = target.board()
    gray = cv2.cvtColor(frame.color, cv2.COLOR_RGB2GRAY)
    corners, ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(gray)
    if corners is None or len(corners) < min_corners:
        raise CalibrationError(f"board not seen in frame {frame.sequence} ({0 if corners is None else len(corners)} corners)")
    obj, img = board.matchImagePoints(corners, ids)
    k = frame.intrinsics
    K = np.array([[k.fx_px, 0, k.cx_px], [0, k.fy_px, k.cy_px], [0, 0, 1.0]])
    dist = np.array(k.distortion[:5] if k.distortion else [0.0] * 5, dtype=float)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise CalibrationError(f"no board pose in frame {frame.sequence}")
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
    return T


def calibrate(frames: list[RGBDFrame], target: CharucoTarget = TARGET) -> tuple[np.ndarray, int]:
    """``(T_flange_camera, views used)`` from frames that carry their joint state."""
    flanges, boards = [], []
    for frame in frames:
        if frame.joint_state is None:
            continue
        try:
            boards.append(board_pose(frame, target))
        except CalibrationError:
            continue
        flanges.append(fk(frame.joint_state.position, "flange"))
    if len(boards) < 3:
        raise CalibrationError(f"only {len(boards)} usable views; need at least 3 with the board in sight")
    return solve_ax_xb(flanges, boards), len(boards)


def twin_views(views: int = 14, seed: int = 1, spread_seed: int = 7) -> list[RGBDFrame]:
    """Frames of the calibration board in the twin, from ``views`` arm poses around the look pose."""
    import tempfile
    from pathlib import Path

    from common.robot import ROBOT
    from common.schemas import JointState
    from services.sim.config import LOOK_POSE_RAD
    from services.sim.scene import make_scene
    from services.sim.sensors import WristCamera
    from services.sim.truth import INTRINSICS
    from services.sim.twin import Twin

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
        frames.append(RGBDFrame(stamp_ns=twin.time_ns, sequence=n, color=color, depth=depth, depth_scale_m=0.001, intrinsics=INTRINSICS,
                                joint_state=JointState(stamp_ns=twin.time_ns, names=ROBOT.arm_joint_names, position=tuple(q.tolist()))))
    camera.close()
    return frames


def write_mount(description_py: str, X: np.ndarray) -> str:
    """The robot description's source with the camera mount replaced by ``X`` (``T_flange_camera``)."""
    import re

    from common.robot.kinematics import matrix_rpy

    xyz = ", ".join(f"{v:.6f}" for v in X[:3, 3])
    rpy = ", ".join(f"{v:.6f}" for v in matrix_rpy(X[:3, :3]))
    text, n1 = re.subn(r"mount_xyz_m: Vec3 = \([^)]*\)(\n    \"\"\"Camera optical centre)", f"mount_xyz_m: Vec3 = ({xyz})\\1", description_py)
    text, n2 = re.subn(r"mount_rpy_rad: Vec3 = \([^)]*\)(\n    \"\"\"Optical frame orientation)", f"mount_rpy_rad: Vec3 = ({rpy})\\1", text)
    if (n1, n2) != (1, 1):
        raise CalibrationError("the camera mount lines were not found in the robot description")
    return text


def main(argv: list[str]) -> int:
    """``mobigrasp calibrate hand-eye --twin [--views N] [--write]``."""
    import argparse
    import json
    import math

    from common.robot.kinematics import T_flange_camera, matrix_rpy

    parser = argparse.ArgumentParser(prog="mobigrasp calibrate hand-eye", description=__doc__)
    parser.add_argument("what", choices=("hand-eye",))
    parser.add_argument("--twin", action="store_true", help="calibrate in the MuJoCo twin (the board rendered on the table)")
    parser.add_argument("--views", type=int, default=14)
    parser.add_argument("--write", action="store_true", help="write the result into common/robot/description.py and regenerate")
    args = parser.parse_args(argv)
    if not args.twin:
        print("mobigrasp calibrate: only --twin for now; on the robot, views are taken while the motion service "
              "moves the arm (issue #6)", file=__import__("sys").stderr)
        return 2
    X, used = calibrate(twin_views(args.views))
    truth = T_flange_camera()
    angle = math.degrees(math.acos(np.clip((np.trace(X[:3, :3].T @ truth[:3, :3]) - 1) / 2, -1, 1)))
    report = {"views_used": used, "mount_xyz_m": [round(float(v), 6) for v in X[:3, 3]],
              "mount_rpy_rad": [round(float(v), 6) for v in matrix_rpy(X[:3, :3])],
              "vs_description_mm": round(float(np.linalg.norm(X[:3, 3] - truth[:3, 3])) * 1000, 3), "vs_description_deg": round(angle, 4)}
    if args.write:
        from pathlib import Path

        import common.robot.description as description

        path = Path(description.__file__)
        path.write_text(write_mount(path.read_text(), X))
        report["written"] = str(path)
        report["next"] = "run `mobigrasp robot generate` to refresh the URDF and MJCF from it"
    print(json.dumps(report))
    return 0
