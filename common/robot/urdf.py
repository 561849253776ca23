"""The URDF of the robot, generated from ``description.py`` (for placo and pinocchio).

Chain: ``base_link`` -(fixed)- ``arm_base`` -joint0- ``link0`` ... -joint4- ``link4`` -(fixed)-
``flange`` -(fixed)- ``tcp``; ``flange`` also carries ``camera_color_optical`` and the two fingers
(``joint5`` the left finger, the right one mimics it); ``base_link`` carries ``lidar``.
"""

from __future__ import annotations

import math

import numpy as np

from common.robot.description import ROBOT, Robot
from common.robot.geometry import arm_links, box_inertia
from common.robot.kinematics import T_base_arm, T_base_lidar, T_flange_camera, T_flange_tcp, dh_transform, joint_origin, matrix_rpy

HEADER = "<!-- GENERATED from common/robot/description.py by `mobigrasp robot generate`: do not edit. -->"


def _f(x: float) -> str:
    return f"{x:.9g}" if abs(x) > 1e-12 else "0"


def _origin(T: np.ndarray) -> str:
    xyz = " ".join(_f(v) for v in T[:3, 3])
    rpy = " ".join(_f(v) for v in matrix_rpy(T[:3, :3]))
    return f'<origin xyz="{xyz}" rpy="{rpy}"/>'


def _inertial(mass: float, com: tuple[float, float, float], I: np.ndarray) -> str:
    c = " ".join(_f(v) for v in com)
    return (f'<inertial><origin xyz="{c}" rpy="0 0 0"/><mass value="{_f(mass)}"/>'
            f'<inertia ixx="{_f(I[0, 0])}" ixy="{_f(I[0, 1])}" ixz="{_f(I[0, 2])}" iyy="{_f(I[1, 1])}" '
            f'iyz="{_f(I[1, 2])}" izz="{_f(I[2, 2])}"/></inertial>')


def _box_link(name: str, mass: float, size: tuple[float, float, float], center: tuple[float, float, float]) -> str:
    I = np.diag(box_inertia(mass, size))
    s = " ".join(_f(v) for v in size)
    c = " ".join(_f(v) for v in center)
    geom = f'<origin xyz="{c}" rpy="0 0 0"/><geometry><box size="{s}"/></geometry>'
    return f'  <link name="{name}">{_inertial(mass, center, I)}<visual>{geom}</visual><collision>{geom}</collision></link>'


def _fixed(name: str, parent: str, child: str, T: np.ndarray) -> str:
    return f'  <joint name="{name}" type="fixed"><parent link="{parent}"/><child link="{child}"/>{_origin(T)}</joint>'


def generate_urdf(robot: Robot = ROBOT) -> str:
    b, g, cam = robot.base, robot.gripper, robot.camera
    out = [HEADER, f'<robot name="{robot.name}">']
    out.append(_box_link("base_link", b.mass_kg, (b.length_m, b.width_m, b.height_m - b.ground_clearance_m),
                         (0.0, 0.0, (b.height_m + b.ground_clearance_m) / 2)))
    out.append('  <link name="arm_base"/>')
    out.append(_fixed("arm_mount", "base_link", "arm_base", T_base_arm(robot)))
    parent = "arm_base"
    for i, (joint, body) in enumerate(zip(robot.joints, arm_links(robot))):
        start = " ".join(_f(v) for v in body.start_m)
        end = np.array(body.end_m)
        length = float(np.linalg.norm(end))
        mid = " ".join(_f(v) for v in end / 2)
        # a cylinder along the link's axis: rotate z onto (end - start)
        yaw = math.atan2(end[1], end[0])
        pitch = math.atan2(math.hypot(end[0], end[1]), end[2])
        geom = f'<origin xyz="{mid}" rpy="0 {_f(pitch)} {_f(yaw)}"/><geometry><cylinder radius="{_f(body.radius_m)}" length="{_f(length)}"/></geometry>'
        out.append(f'  <link name="{body.name}">{_inertial(body.mass_kg, body.com_m, body.inertia_kg_m2())}'
                   f'<visual>{geom}</visual><collision>{geom}</collision></link>')
        out.append(
            f'  <joint name="{joint.name}" type="revolute"><parent link="{parent}"/><child link="{body.name}"/>'
            f'{_origin(joint_origin(robot.joints, i))}<axis xyz="0 0 1"/>'
            f'<limit lower="{_f(joint.lower_rad)}" upper="{_f(joint.upper_rad)}" velocity="{_f(joint.velocity_rad_s)}" effort="{_f(joint.effort_nm)}"/>'
            f'<dynamics damping="{_f(joint.damping_nms_rad)}"/></joint>'
        )
        del start
        parent = body.name
    last = robot.joints[-1]
    out.append(_box_link("flange", g.mass_kg, (g.palm_width_m, g.palm_depth_m, g.palm_length_m), (0.0, 0.0, g.palm_length_m / 2)))
    out.append(_fixed("flange_mount", parent, "flange", dh_transform(0.0, last.d_m, last.a_m, last.alpha_rad)))
    out.append('  <link name="tcp"/>')
    out.append(_fixed("tcp_mount", "flange", "tcp", T_flange_tcp(robot)))
    out.append(_box_link("camera_color_optical", cam.mass_kg, (cam.size_m[0], cam.size_m[2], cam.size_m[1]), (0.0, 0.0, -cam.size_m[1] / 2)))
    out.append(_fixed("camera_mount", "flange", "camera_color_optical", T_flange_camera(robot)))
    finger_size = (g.finger_thickness_m, g.finger_depth_m, g.finger_length_m)
    half = g.max_width_m / 2
    for side, sign, extra in (("left", 1.0, ""), ("right", -1.0, '<mimic joint="joint5" multiplier="1" offset="0"/>')):
        name = "joint5" if side == "left" else "joint5_right"
        center = (sign * g.finger_thickness_m / 2, 0.0, g.finger_length_m / 2)
        out.append(_box_link(f"finger_{side}", 0.03, finger_size, center))
        T = np.eye(4)
        T[:3, 3] = (0.0, 0.0, g.palm_length_m)
        axis = f'{_f(sign)} 0 0'
        out.append(
            f'  <joint name="{name}" type="prismatic"><parent link="flange"/><child link="finger_{side}"/>{_origin(T)}'
            f'<axis xyz="{axis}"/><limit lower="0" upper="{_f(half)}" velocity="{_f(g.velocity_m_s / 2)}" '
            f'effort="{_f(g.max_force_n)}"/>{extra}</joint>'
        )
    out.append('  <link name="lidar"/>')
    out.append(_fixed("lidar_mount", "base_link", "lidar", T_base_lidar(robot)))
    out.append("</robot>")
    return "\n".join(out) + "\n"
