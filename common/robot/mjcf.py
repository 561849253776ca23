"""The MJCF of the robot, generated from ``description.py`` (for the MuJoCo twin).

The base moves in the plane through three joints (``base_x``, ``base_y``, ``base_yaw``) driven by
velocity actuators: the twin turns body-frame commands into them, with track slip. The arm joints
are position servos limited to the description's efforts, with the links' weight compensated
through them (``actuatorgravcomp``: the compensation counts against the effort limit, so a payload
beyond what the servos can hold still sags); the gripper is one motor on ``joint5``
(the left finger) with the right finger tied to it by an equality. The wrist camera and the lidar
are a MuJoCo camera and a site. Collision bits: 1 = robot/walls/objects, 2 = floor; the base does
not touch the floor (it rides on its planar joints), everything else does.
"""

from __future__ import annotations

import math

import numpy as np

from common.robot.description import ROBOT, Robot
from common.robot.geometry import arm_links, box_inertia, rotation_to_quat_wxyz
from common.robot.kinematics import T_base_arm, T_base_lidar, T_flange_camera, T_flange_tcp, dh_transform, joint_origin

HEADER = "<!-- GENERATED from common/robot/description.py by `mobigrasp robot generate`: do not edit. -->"


def _f(x: float) -> str:
    return f"{x:.9g}" if abs(x) > 1e-12 else "0"


def _v(values) -> str:
    return " ".join(_f(float(v)) for v in values)


def _frame(T: np.ndarray) -> str:
    return f'pos="{_v(T[:3, 3])}" quat="{_v(rotation_to_quat_wxyz(T[:3, :3]))}"'


def _inertial(mass: float, com, diag_or_full) -> str:
    I = np.asarray(diag_or_full)
    if I.ndim == 1:
        return f'<inertial pos="{_v(com)}" mass="{_f(mass)}" diaginertia="{_v(I)}"/>'
    full = (I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2])
    return f'<inertial pos="{_v(com)}" mass="{_f(mass)}" fullinertia="{_v(full)}"/>'


def robot_body(robot: Robot = ROBOT) -> str:
    """The ``base_link`` body with everything on it, to go in a ``<worldbody>``."""
    b, g, cam = robot.base, robot.gripper, robot.camera
    chassis_h = b.height_m - b.ground_clearance_m
    lines = [
        '<body name="base_link" pos="0 0 0">',
        '  <joint name="base_x" type="slide" axis="1 0 0" damping="50"/>',
        '  <joint name="base_y" type="slide" axis="0 1 0" damping="50"/>',
        '  <joint name="base_yaw" type="hinge" axis="0 0 1" damping="20"/>',
        f'  {_inertial(b.mass_kg, (0, 0, (b.height_m + b.ground_clearance_m) / 2), box_inertia(b.mass_kg, (b.length_m, b.width_m, chassis_h)))}',
        f'  <geom name="chassis" type="box" size="{_v((b.length_m / 2, b.width_m / 2 - 0.06, chassis_h / 2))}" '
        f'pos="0 0 {_f(b.ground_clearance_m + chassis_h / 2)}" rgba="0.25 0.27 0.3 1" contype="1" conaffinity="1"/>',
    ]
    for side, y in (("left", b.track_width_m / 2), ("right", -b.track_width_m / 2)):
        lines.append(f'  <geom name="track_{side}" type="box" size="{_v((b.length_m / 2, 0.05, 0.09))}" pos="0 {_f(y)} 0.09" '
                     'rgba="0.08 0.08 0.08 1" contype="1" conaffinity="1"/>')
    lines.append(f'  <site name="lidar" pos="{_v(T_base_lidar(robot)[:3, 3])}" size="0.03" rgba="0.9 0.4 0.1 1"/>')
    lines.append(f'  <geom name="lidar_body" type="cylinder" size="0.03 0.04" pos="{_v(T_base_lidar(robot)[:3, 3] - (0, 0, 0.04))}" '
                 'rgba="0.9 0.4 0.1 1" contype="0" conaffinity="0"/>')
    lines.append(f'  <body name="arm_base" {_frame(T_base_arm(robot))}>')
    depth = 2
    for i, (joint, body) in enumerate(zip(robot.joints, arm_links(robot))):
        pad = "  " * depth
        lines.append(f'{pad}<body name="{body.name}" {_frame(joint_origin(robot.joints, i))} gravcomp="1">')
        lines.append(f'{pad}  <joint name="{joint.name}" type="hinge" axis="0 0 1" range="{_f(joint.lower_rad)} {_f(joint.upper_rad)}" '
                     f'damping="{_f(joint.damping_nms_rad)}" armature="0.01" actuatorgravcomp="true" '
                     f'actuatorfrcrange="{_f(-joint.effort_nm)} {_f(joint.effort_nm)}"/>')
        lines.append(f'{pad}  {_inertial(body.mass_kg, body.com_m, body.inertia_kg_m2())}')
        lines.append(f'{pad}  <geom name="{body.name}_geom" type="capsule" fromto="{_v(body.start_m)} {_v(body.end_m)}" '
                     f'size="{_f(body.radius_m)}" rgba="0.85 0.55 0.1 1" contype="1" conaffinity="3"/>')
        depth += 1
    pad = "  " * depth
    last = robot.joints[-1]
    lines += [
        f'{pad}<body name="flange" {_frame(dh_transform(0.0, last.d_m, last.a_m, last.alpha_rad))} gravcomp="1">',
        f'{pad}  {_inertial(g.mass_kg, (0, 0, g.palm_length_m / 2), box_inertia(g.mass_kg, (g.palm_width_m, g.palm_depth_m, g.palm_length_m)))}',
        f'{pad}  <geom name="palm" type="box" size="{_v((g.palm_width_m / 2, g.palm_depth_m / 2, g.palm_length_m / 2))}" pos="0 0 {_f(g.palm_length_m / 2)}" '
        'rgba="0.3 0.3 0.35 1" contype="1" conaffinity="3"/>',
        f'{pad}  <site name="tcp" pos="{_v(T_flange_tcp(robot)[:3, 3])}" size="0.008" rgba="1 0 0 1"/>',
    ]
    T_cam = T_flange_camera(robot)
    # MuJoCo cameras look along -z with +y up; the optical frame looks along +z with +y down.
    T_mj = T_cam.copy()
    T_mj[:3, :3] = T_cam[:3, :3] @ np.diag([1.0, -1.0, -1.0])
    vfov = math.degrees(cam.vfov_rad)
    lines += [
        f'{pad}  <body name="camera_color_optical" {_frame(T_cam)} gravcomp="1">',
        f'{pad}    {_inertial(cam.mass_kg, (0, 0, -cam.size_m[1] / 2), box_inertia(cam.mass_kg, cam.size_m))}',
        f'{pad}    <geom name="camera_body" type="box" size="{_v((cam.size_m[0] / 2, cam.size_m[2] / 2, cam.size_m[1] / 2))}" '
        f'pos="0 0 {_f(-cam.size_m[1] / 2 - 0.001)}" rgba="0.1 0.1 0.1 1" contype="0" conaffinity="0"/>',
        f'{pad}  </body>',
        f'{pad}  <camera name="wrist" {_frame(T_mj)} fovy="{_f(vfov)}" resolution="{cam.color.width_px} {cam.color.height_px}"/>',
    ]
    half = g.max_width_m / 2
    for side, sign, name in (("left", 1.0, "joint5"), ("right", -1.0, "joint5_right")):
        lines += [
            f'{pad}  <body name="finger_{side}" pos="0 0 {_f(g.palm_length_m)}" gravcomp="1">',
            f'{pad}    <joint name="{name}" type="slide" axis="{_f(sign)} 0 0" range="0 {_f(half)}" damping="2" armature="0.05"/>',
            f'{pad}    {_inertial(0.03, (sign * g.finger_thickness_m / 2, 0, g.finger_length_m / 2), box_inertia(0.03, (g.finger_thickness_m, g.finger_depth_m, g.finger_length_m)))}',
            f'{pad}    <geom name="pad_{side}" type="box" size="{_v((g.finger_thickness_m / 2, g.finger_depth_m / 2, g.finger_length_m / 2))}" '
            f'pos="{_f(sign * g.finger_thickness_m / 2)} 0 {_f(g.finger_length_m / 2)}" friction="{_f(g.pad_friction)} 0.02 0.001" '
            'condim="4" solref="0.005 1" rgba="0.2 0.2 0.2 1" contype="1" conaffinity="3"/>',
            f'{pad}  </body>',
        ]
    lines.append(f"{pad}</body>")
    for d in range(depth - 1, 1, -1):
        lines.append("  " * d + "</body>")
    lines += ["  </body>", "</body>"]
    return "\n".join(lines)


def robot_actuators(robot: Robot = ROBOT) -> str:
    """Velocity actuators on the base joints, position servos on the arm, a force motor on the gripper."""
    b, g = robot.base, robot.gripper
    lines = [
        f'<velocity name="base_x" joint="base_x" kv="4000" forcerange="-2000 2000" ctrlrange="{_f(-b.max_linear_m_s * 2)} {_f(b.max_linear_m_s * 2)}"/>',
        f'<velocity name="base_y" joint="base_y" kv="4000" forcerange="-2000 2000" ctrlrange="{_f(-b.max_linear_m_s * 2)} {_f(b.max_linear_m_s * 2)}"/>',
        f'<velocity name="base_yaw" joint="base_yaw" kv="800" forcerange="-800 800" ctrlrange="{_f(-b.max_angular_rad_s * 2)} {_f(b.max_angular_rad_s * 2)}"/>',
    ]
    for joint in robot.joints:
        kp = 20.0 * joint.effort_nm  # stiff, as a servo's position loop; gravity is compensated through it
        lines.append(f'<position name="{joint.name}" joint="{joint.name}" kp="{_f(kp)}" kv="{_f(0.15 * kp)}" '
                     f'forcerange="{_f(-joint.effort_nm)} {_f(joint.effort_nm)}" ctrlrange="{_f(joint.lower_rad)} {_f(joint.upper_rad)}"/>')
    lines.append(f'<motor name="joint5" joint="joint5" ctrlrange="{_f(-g.max_force_n)} {_f(g.max_force_n)}" gear="1"/>')
    return "\n".join(lines)


def robot_sections(robot: Robot = ROBOT) -> str:
    """What goes after the ``<worldbody>`` for the robot: the finger equality, the contact
    exclusions between neighbouring links, the actuators (shared by the robot-alone model and the
    twin's scenes, so both simulate the same robot)."""
    return "\n".join([
        '<equality><joint name="finger_mimic" joint1="joint5_right" joint2="joint5" polycoef="0 1 0 0 0"/></equality>',
        '<contact>',
        '  <exclude body1="base_link" body2="link0"/>',
        '  <exclude body1="base_link" body2="link1"/>',
        '  <exclude body1="finger_left" body2="finger_right"/>',
        '  <exclude body1="link2" body2="link4"/>',
        '</contact>',
        '<actuator>',
        _indent(robot_actuators(robot), 2),
        '</actuator>',
    ])


def generate_mjcf(robot: Robot = ROBOT) -> str:
    """The robot alone on a floor: what the kinematics tests load, and what scenes build on."""
    return "\n".join([
        HEADER,
        f'<mujoco model="{robot.name}">',
        '  <compiler angle="radian" autolimits="true"/>',
        '  <option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="5"/>',
        '  <worldbody>',
        '    <geom name="floor" type="plane" size="20 20 0.1" rgba="0.6 0.6 0.6 1" contype="2" conaffinity="2"/>',
        _indent(robot_body(robot), 4),
        '  </worldbody>',
        _indent(robot_sections(robot), 2),
        '</mujoco>',
        "",
    ])


def _indent(text: str, n: int) -> str:
    return "\n".join(" " * n + line for line in text.splitlines())
