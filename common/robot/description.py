"""The one description of the mobigrasp robot: a crawler base with a lidar, a 5-DoF arm with a
parallel gripper, and a RealSense D415 on the wrist.

Everything else is derived from this file: forward kinematics (``kinematics.py``), the URDF for
placo and pinocchio (``urdf.py``), the MJCF for MuJoCo (``mjcf.py``). The generated files live in
``common/robot/generated/``; nobody edits them by hand (``mobigrasp robot generate`` rewrites
them, a test fails when they are stale).

Conventions: SI units (m, rad, kg, s, N, N*m); the arm follows the standard (distal) Denavit-
Hartenberg convention, link ``i`` transform ``Rz(q_i + theta_offset) Tz(d) Tx(a) Rx(alpha)``;
at q = 0 the arm stands straight up with the tool pointing up ("candle"); positive joint1,
joint2 and joint3 lean it forward (towards +x of the arm base). Frames:
``base_link`` (mobile base, x forward, z up, on the floor), ``arm_base`` (the arm's DH frame 0),
``flange`` (after joint4), ``tcp`` (between the fingertips), ``camera_color_optical`` (z forward,
x right, y down, as librealsense).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class Joint:
    """One arm joint: its DH row, limits, and the link that follows it (mass at ``com_m`` in the
    link frame, a capsule from the joint to the next one for collision)."""

    name: str
    a_m: float
    alpha_rad: float
    d_m: float
    theta_offset_rad: float
    lower_rad: float
    upper_rad: float
    velocity_rad_s: float
    acceleration_rad_s2: float
    jerk_rad_s3: float
    effort_nm: float
    link_mass_kg: float
    link_radius_m: float
    damping_nms_rad: float = 0.5


@dataclass(frozen=True)
class Gripper:
    """A parallel gripper driven by one motor through a lead screw. In the URDF and MJCF ``joint5``
    is the left finger's travel (0 to ``max_width_m / 2``), the right finger mirrors it, so the
    opening between the pads is ``2 * joint5``; messages (GripperState, GripperMotorState) carry the
    opening itself. The current model: ``current = force / force_per_amp + friction``. The motor
    turns a self-locking lead screw: ``opening_per_rev_m`` of opening per motor turn, motor
    position 0 at fully open, positive turns closing; positive torque squeezes."""

    name: str = "joint5"
    min_width_m: float = 0.0
    max_width_m: float = 0.085
    velocity_m_s: float = 0.08
    max_force_n: float = 40.0
    force_per_amp_n_a: float = 20.0
    friction_current_a: float = 0.08
    finger_length_m: float = 0.055
    finger_thickness_m: float = 0.012
    finger_depth_m: float = 0.022
    pad_friction: float = 1.2
    palm_length_m: float = 0.045
    palm_width_m: float = 0.09
    """The palm's size along the closing direction (flange x)."""
    palm_depth_m: float = 0.05
    """And across it (flange y)."""
    mass_kg: float = 0.35
    opening_per_rev_m: float = 0.01

    @property
    def torque_constant_nm_a(self) -> float:
        """Motor torque per amp, so that ``force = current * force_per_amp`` through the screw."""
        return self.force_per_amp_n_a * self.opening_per_rev_m / (2 * math.pi)

    @property
    def tcp_from_flange_m(self) -> float:
        """Flange to the point between the finger pads' centres, along the flange z axis."""
        return self.palm_length_m + self.finger_length_m / 2


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics at one resolution (pixels)."""

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float


@dataclass(frozen=True)
class DepthCamera:
    """The wrist D415, depth aligned to color. Depth noise follows the stereo model
    ``sigma_z = z^2 * subpixel / (f * baseline)`` (librealsense's depth RMS formula)."""

    name: str = "d415"
    color: Intrinsics = Intrinsics(640, 480, 615.0, 615.0, 320.0, 240.0)
    rate_hz: float = 30.0
    depth_scale_m: float = 0.001
    min_range_m: float = 0.16
    max_range_m: float = 10.0
    baseline_m: float = 0.055
    subpixel_px: float = 0.08
    mount_xyz_m: Vec3 = (0.0, 0.065, 0.02)
    """Camera optical centre in the flange frame: beside the gripper, looking along the tool."""
    mount_rpy_rad: Vec3 = (0.0, 0.0, math.pi / 2)
    """Optical frame orientation in the flange frame (roll, pitch, yaw about fixed x, y, z)."""
    mass_kg: float = 0.072
    size_m: Vec3 = (0.099, 0.023, 0.020)

    @property
    def depth_sigma_per_m2(self) -> float:
        """The depth noise's RMS over the depth squared (``sigma_z / z^2``, 1/m)."""
        return self.subpixel_px / (self.color.fx_px * self.baseline_m)

    def intrinsics(self):
        """The color (and aligned depth) stream's intrinsics as the ``CameraIntrinsics`` a frame
        carries: the one place the twin's camera model is turned into a message field."""
        from common.schemas import CameraIntrinsics

        c = self.color
        return CameraIntrinsics(width_px=c.width_px, height_px=c.height_px, fx_px=c.fx_px, fy_px=c.fy_px, cx_px=c.cx_px, cy_px=c.cy_px)

    @property
    def hfov_rad(self) -> float:
        return 2 * math.atan(self.color.width_px / (2 * self.color.fx_px))

    @property
    def vfov_rad(self) -> float:
        return 2 * math.atan(self.color.height_px / (2 * self.color.fy_px))


@dataclass(frozen=True)
class Lidar:
    """Hokuyo UTM-30LX: 1081 beams over 270 degrees at 40 Hz, 0.1 to 30 m."""

    name: str = "utm30lx"
    beams: int = 1081
    fov_rad: float = math.radians(270.0)
    rate_hz: float = 40.0
    min_range_m: float = 0.1
    max_range_m: float = 30.0
    noise_m: float = 0.01
    mount_xyz_m: Vec3 = (0.26, 0.0, 0.20)
    """Optical centre in ``base_link``: in a cut-out at the front of the base, low enough that its
    plane meets table aprons and furniture rather than passing over a table top (a planar lidar
    does not see what lies above or below its plane)."""


@dataclass(frozen=True)
class Base:
    """The crawler (skid-steer) base. ``track_width_m`` is between the track centres; slip makes
    the real turn rate ``slip_angular`` of the commanded one."""

    length_m: float = 0.62
    width_m: float = 0.46
    height_m: float = 0.26
    ground_clearance_m: float = 0.04
    track_width_m: float = 0.38
    mass_kg: float = 28.0
    max_linear_m_s: float = 0.6
    max_angular_rad_s: float = 1.2
    max_linear_accel_m_s2: float = 0.8
    max_angular_accel_rad_s2: float = 2.0
    slip_linear: float = 0.97
    slip_angular: float = 0.85
    odom_drift_linear: float = 0.01
    """Odometry scale error: a fraction of the distance driven."""
    odom_drift_yaw_rad_m: float = 0.004
    """Odometry heading drift per metre driven."""
    arm_mount_xyz_m: Vec3 = (0.02, 0.0, 0.26)
    """The arm's DH frame 0 in ``base_link``: centre top of the base."""


@dataclass(frozen=True)
class Robot:
    name: str
    joints: tuple[Joint, ...]
    gripper: Gripper
    camera: DepthCamera
    lidar: Lidar
    base: Base
    payload_kg: float = 1.0

    @property
    def arm_joint_names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    @property
    def reach_m(self) -> float:
        """Shoulder to TCP, fully stretched."""
        return sum(j.a_m for j in self.joints) + sum(j.d_m for j in self.joints[1:]) + self.gripper.tcp_from_flange_m


_PI2 = math.pi / 2

ROBOT = Robot(
    name="mobigrasp",
    joints=(
        #      name      a      alpha  d      offset  lower            upper           vel  acc  jerk  effort mass radius
        Joint("joint0", 0.0, -_PI2, 0.12, 0.0, math.radians(-170), math.radians(170), 1.5, 4.0, 40.0, 30.0, 1.3, 0.055),
        Joint("joint1", 0.28, 0.0, 0.0, -_PI2, math.radians(-100), math.radians(100), 1.2, 3.0, 30.0, 40.0, 1.1, 0.045),
        Joint("joint2", 0.26, 0.0, 0.0, 0.0, math.radians(-140), math.radians(140), 1.5, 4.0, 40.0, 20.0, 0.8, 0.040),
        Joint("joint3", 0.0, -_PI2, 0.0, -_PI2, math.radians(-125), math.radians(125), 2.0, 6.0, 60.0, 8.0, 0.4, 0.035),
        Joint("joint4", 0.0, 0.0, 0.08, 0.0, math.radians(-175), math.radians(175), 2.5, 8.0, 80.0, 4.0, 0.3, 0.035),
    ),
    gripper=Gripper(),
    camera=DepthCamera(),
    lidar=Lidar(),
    base=Base(),
)

LOOK_NEAR_RAD = (0.0, -0.2, 0.9, 1.6, 0.0)
"""An arm pose from which the wrist camera sees the work table in front of the base (0.3 to 0.8 m
ahead): where the twin's arm starts, and where a grasp looks again after a miss."""
LOOK_FAR_RAD = (0.0, -0.2, 0.9, 1.2, 0.0)
"""The wrist raised: the camera sees a table 0.6 to 1.5 m ahead (a search pose; a target found
from here is driven to with this view, then looked at from ``LOOK_NEAR_RAD``)."""
