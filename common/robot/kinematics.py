"""Forward kinematics from the Denavit-Hartenberg table of ``description.py``, and small
transform helpers. Transforms are 4x4 numpy arrays named ``T_parent_child`` (maps child
coordinates into the parent frame)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from common.robot.description import ROBOT, Joint, Robot

Joints = Sequence[float] | np.ndarray
"""Joint positions (rad), in the arm's joint order: a tuple from a message, or an array."""


def dh_transform(theta_rad: float, d_m: float, a_m: float, alpha_rad: float) -> np.ndarray:
    """Standard DH: ``Rz(theta) Tz(d) Tx(a) Rx(alpha)``."""
    ct, st = math.cos(theta_rad), math.sin(theta_rad)
    ca, sa = math.cos(alpha_rad), math.sin(alpha_rad)
    return np.array([
        [ct, -st * ca, st * sa, a_m * ct],
        [st, ct * ca, -ct * sa, a_m * st],
        [0.0, sa, ca, d_m],
        [0.0, 0.0, 0.0, 1.0],
    ])


def translation(xyz: Sequence[float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = xyz
    return T


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rotation of fixed-axis roll (x), pitch (y), yaw (z): ``Rz(yaw) Ry(pitch) Rx(roll)``, as URDF."""
    cr, sr, cp, sp, cy, sy = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def pose(xyz: Sequence[float], rpy: Sequence[float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    T = translation(xyz)
    T[:3, :3] = rpy_matrix(*rpy)
    return T


def matrix_rpy(R: np.ndarray) -> tuple[float, float, float]:
    """Inverse of :func:`rpy_matrix` (pitch in [-pi/2, pi/2])."""
    pitch = math.atan2(-R[2, 0], math.hypot(R[0, 0], R[1, 0]))
    if abs(math.cos(pitch)) < 1e-9:  # gimbal lock: put everything in yaw
        return 0.0, pitch, math.atan2(-R[0, 1], R[1, 1])
    return math.atan2(R[2, 1], R[2, 2]), pitch, math.atan2(R[1, 0], R[0, 0])


def joint_origin(joints: Sequence[Joint], i: int) -> np.ndarray:
    """The fixed transform from link ``i-1``'s DH frame to joint ``i``'s frame (before it rotates):
    the previous row's ``Tz(d) Tx(a) Rx(alpha)`` then this row's ``Rz(theta_offset)``."""
    T = np.eye(4)
    if i > 0:
        p = joints[i - 1]
        T = dh_transform(0.0, p.d_m, p.a_m, p.alpha_rad)
    return T @ dh_transform(joints[i].theta_offset_rad, 0.0, 0.0, 0.0) if i < len(joints) else T


def T_flange_tcp(robot: Robot = ROBOT) -> np.ndarray:
    return translation((0.0, 0.0, robot.gripper.tcp_from_flange_m))


def T_flange_camera(robot: Robot = ROBOT) -> np.ndarray:
    """The hand-eye transform: camera optical frame in the flange frame."""
    return pose(robot.camera.mount_xyz_m, robot.camera.mount_rpy_rad)


def T_base_arm(robot: Robot = ROBOT) -> np.ndarray:
    """The arm's DH frame 0 in ``base_link``."""
    return translation(robot.base.arm_mount_xyz_m)


def T_odom_arm(odom) -> np.ndarray:
    """The arm base frame in the frame of a planar base pose (4 x 4): ``odom`` is an ``Odometry``
    (its ``frame_id``, ``odom`` or ``map``, is the frame), or the pose as (x, y, yaw)."""
    x, y, yaw = (odom.pose.x_m, odom.pose.y_m, odom.pose.yaw_rad) if hasattr(odom, "pose") else (float(v) for v in odom)
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = ((c, -s), (s, c))
    T[:2, 3] = (x, y)
    return T @ T_base_arm()


def odom_point(odom, point_arm_m: Sequence[float]) -> tuple[float, float, float]:
    """A point of the arm base frame in the frame of ``odom``: ``T_odom_arm @ p``."""
    p = T_odom_arm(odom) @ np.array([*point_arm_m, 1.0])
    return (float(p[0]), float(p[1]), float(p[2]))


def T_base_lidar(robot: Robot = ROBOT) -> np.ndarray:
    return translation(robot.lidar.mount_xyz_m)


def link_frames(q: Joints, robot: Robot = ROBOT) -> list[np.ndarray]:
    """``T_arm_link_i`` for i = 0..n-1 (DH frames 1..n: after each joint's full row)."""
    if len(q) != len(robot.joints):
        raise ValueError(f"expected {len(robot.joints)} joint positions, got {len(q)}")
    T = np.eye(4)
    frames = []
    for joint, qi in zip(robot.joints, q):
        T = T @ dh_transform(qi + joint.theta_offset_rad, joint.d_m, joint.a_m, joint.alpha_rad)
        frames.append(T)
    return frames


def fk(q: Joints, frame: str = "flange", robot: Robot = ROBOT) -> np.ndarray:
    """Pose of ``flange``, ``tcp`` or ``camera`` in the arm base frame, for joint positions ``q`` (rad)."""
    T = link_frames(q, robot)[-1]
    if frame == "flange":
        return T
    if frame == "tcp":
        return T @ T_flange_tcp(robot)
    if frame == "camera":
        return T @ T_flange_camera(robot)
    raise ValueError(f"unknown frame {frame!r}: flange, tcp or camera")


def T_arm_camera(q: Joints, robot: Robot = ROBOT) -> np.ndarray:
    """Camera optical frame in the arm base frame, for the joint state at capture."""
    return fk(q, "camera", robot)
