"""Hand-eye calibration: exact on synthetic poses, and in the twin (a ChArUco board rendered on
the table) it recovers the true camera mount within 2 mm and 0.5 degrees."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from common.robot import ROBOT
from common.robot.calibration import TARGET, solve_ax_xb
from common.robot.kinematics import T_flange_camera, fk
from common.schemas import JointState, RGBDFrame
from services.sim.scene import make_scene
from services.sim.sensors import WristCamera
from services.sim.truth import INTRINSICS
from services.sim.twin import Twin
from services.vision.handeye import CalibrationError, calibrate

LOOK = np.array([0.0, -0.2, 0.9, 1.6, 0.0])


def _angle(R: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip((np.trace(R) - 1) / 2, -1, 1)))


def test_solver_is_exact_on_consistent_poses_and_refuses_degenerate_ones():
    rng = np.random.default_rng(1)
    X = T_flange_camera()
    T_arm_board = np.eye(4)
    T_arm_board[:3, 3] = (0.5, 0.1, -0.2)
    flanges = [fk(LOOK + rng.uniform(-0.4, 0.4, 5)) for _ in range(8)]
    boards = [np.linalg.inv(F @ X) @ T_arm_board for F in flanges]
    assert np.abs(solve_ax_xb(flanges, boards) - X).max() < 1e-9
    with pytest.raises(ValueError, match="three or more"):
        solve_ax_xb(flanges[:2], boards[:2])
    with pytest.raises(ValueError, match="rotate"):
        solve_ax_xb([flanges[0]] * 4, [boards[0]] * 4)


def test_twin_calibration_recovers_the_mount(tmp_path):
    png = tmp_path / "board.png"
    cv2.imwrite(str(png), cv2.cvtColor(TARGET.image(), cv2.COLOR_GRAY2BGR))
    twin = Twin(make_scene(1, n_objects=0), board_png=str(png))
    camera = WristCamera(twin.model)
    rng = np.random.default_rng(7)
    frames = []
    for n in range(14):
        twin.place_arm(LOOK + rng.uniform(-1, 1, 5) * (0.12, 0.1, 0.1, 0.12, 0.6))
        twin.step(1)
        color, depth = camera.render(twin.data)
        q, _, _ = twin.joint_state()
        frames.append(RGBDFrame(stamp_ns=twin.time_ns, sequence=n, color=color, depth=depth, depth_scale_m=0.001, intrinsics=INTRINSICS,
                                joint_state=JointState(stamp_ns=twin.time_ns, names=ROBOT.arm_joint_names, position=tuple(q.tolist()))))
    camera.close()
    X, used = calibrate(frames)
    truth = T_flange_camera()
    assert used >= 8
    assert np.linalg.norm(X[:3, 3] - truth[:3, 3]) < 0.002, f"{np.linalg.norm(X[:3, 3] - truth[:3, 3]) * 1000:.2f} mm"
    assert _angle(X[:3, :3].T @ truth[:3, :3]) < 0.5
    with pytest.raises(CalibrationError, match="usable views"):
        calibrate(frames[:2])


def test_write_mount_rewrites_only_the_camera_mount():
    from pathlib import Path

    import common.robot.description as description
    from services.vision.handeye import write_mount

    source = Path(description.__file__).read_text()
    X = T_flange_camera().copy()
    X[:3, 3] += (0.001, -0.002, 0.0005)
    rewritten = write_mount(source, X)
    changed = [(a, b) for a, b in zip(source.splitlines(), rewritten.splitlines()) if a != b]
    assert len(changed) == 2 and all("mount_" in b for _, b in changed)
    namespace: dict = {}
    exec(compile(rewritten, "description.py", "exec"), namespace)  # noqa: S102 - our own source, rewritten
    assert np.allclose(namespace["DepthCamera"]().mount_xyz_m, X[:3, 3], atol=1e-6)
    with pytest.raises(CalibrationError):
        write_mount("no mount here", X)
