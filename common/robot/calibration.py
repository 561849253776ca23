"""The hand-eye calibration target (a ChArUco board) and the AX = XB solver.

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

import numpy as np


@dataclass(frozen=True)
class CharucoTarget:
    squares_x: int = 7
    squares_y: int = 5
    square_m: float = 0.03
    marker_m: float = 0.022
    dictionary: str = "DICT_5X5_100"

    def board(self):
        import cv2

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
