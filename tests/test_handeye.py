"""Hand-eye calibration: exact on synthetic poses, and in the twin (a ChArUco board rendered on
the table) it recovers the true camera mount within 2 mm and 0.5 degrees."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.robot.calibration import CalibrationError, calibrate, solve_ax_xb, write_mount
from common.robot.kinematics import T_flange_camera, fk
from services.sim.handeye import twin_views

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


def test_twin_calibration_recovers_the_mount():
    frames = twin_views(14)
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
