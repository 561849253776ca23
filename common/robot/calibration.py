"""Hand-eye calibration: the target (a ChArUco board), the board's pose in a frame (PnP with the
frame's intrinsics), the AX = XB solver, and ``calibrate`` over frames that carry their joint
state (the flange pose from FK at each view). The twin's views are in ``services/sim/handeye.py``.

Eye-in-hand: with the board fixed in the arm base frame, every view i gives
``T_arm_board = T_arm_flange_i @ X @ T_camera_board_i``, where X = ``T_flange_camera`` is the
unknown. Pairs of views give ``A X = X B`` with ``A = inv(F_j) F_i``, ``B = C_j inv(C_i)``; the
rotation comes from the axis-angle vectors (Park and Martin's least squares, by SVD), the
translation from a linear least squares. (OpenCV's ``calibrateHandEye`` is not in the 5.0 Python
wheel; this is the same method as its ``CALIB_HAND_EYE_PARK``.)
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import cv2
import numpy as np

from common.errors import MobigraspError
from common.robot.kinematics import fk
from common.schemas import RGBDFrame


@dataclass(frozen=True)
class CharucoTarget:
    squares_x: int = 7
    squares_y: int = 5
    square_m: float = 0.03
    marker_m: float = 0.022
    dictionary: str = "DICT_5X5_100"

    def board(self):
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_m, self.marker_m,
                                      cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary)))

    def image(self, px_per_square: int = 100):
        """The board as a grayscale image (what gets printed, or textured in the twin)."""
        return self.board().generateImage((self.squares_x * px_per_square, self.squares_y * px_per_square), marginSize=0)

    @property
    def size_m(self) -> tuple[float, float]:
        return self.squares_x * self.square_m, self.squares_y * self.square_m


TARGET = CharucoTarget()


def _log_rotation(R: np.ndarray) -> np.ndarray:
    angle = np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))
    if angle < 1e-9:
        return np.zeros(3)
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2 * np.sin(angle))
    return axis * angle


def solve_ax_xb(T_arm_flange: list[np.ndarray], T_camera_board: list[np.ndarray]) -> np.ndarray:
    """``T_flange_camera`` from at least three views with non-parallel rotations between them."""
    if len(T_arm_flange) != len(T_camera_board) or len(T_arm_flange) < 3:
        raise ValueError("hand-eye calibration needs three or more paired views")
    alphas, betas, rows, rhs = [], [], [], []
    pairs = list(combinations(range(len(T_arm_flange)), 2))
    motions = []
    for i, j in pairs:
        A = np.linalg.inv(T_arm_flange[j]) @ T_arm_flange[i]
        B = T_camera_board[j] @ np.linalg.inv(T_camera_board[i])
        a, b = _log_rotation(A[:3, :3]), _log_rotation(B[:3, :3])
        if np.linalg.norm(a) < 1e-3:  # (almost) no rotation between the two views: no information
            continue
        alphas.append(a)
        betas.append(b)
        motions.append((A, B))
    if len(alphas) < 2:
        raise ValueError("the views must rotate the wrist about at least two different axes")
    H = np.stack(betas).T @ np.stack(alphas)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    for A, B in motions:
        rows.append(A[:3, :3] - np.eye(3))
        rhs.append(R @ B[:3, 3] - A[:3, 3])
    t, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
    X = np.eye(4)
    X[:3, :3], X[:3, 3] = R, t
    return X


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
