"""Messages of the digital twin: its clock, device-level commands and states of the simulated
hardware (what the services' sim drivers exchange with it), and ground truth. Ground truth is for
tests and benchmarks only: no service may read it."""

from __future__ import annotations

import math
from typing import Literal

from pydantic import Field, model_validator

from common.schemas.message import Message, Struct
from common.schemas.types import Identifier, Pose2D, Quaternion, Sequence, ShortText, Stamp, Vec3


class SimClock(Message):
    """The twin's time. In sim deployments services take their time from it (ROS's use_sim_time),
    so results hold when this machine cannot keep real time. ``realtime_factor`` is sim seconds
    per wall second over the last second."""

    SCHEMA = "SimClock"
    VERSION = 1

    stamp_ns: Stamp
    sim_time_ns: Stamp
    realtime_factor: float = Field(ge=0.0)
    paused: bool = False


class GripperMotorCommand(Message):
    """A command to the simulated gripper motor: ``force`` applies ``force_n`` on the fingers
    (closing positive); ``velocity`` drives the opening at ``velocity_m_s`` (torque-limited to
    ``force_limit_n``); ``position`` drives to ``width_m``; ``off`` lets the motor go limp."""

    SCHEMA = "GripperMotorCommand"
    VERSION = 1

    stamp_ns: Stamp
    mode: Literal["off", "force", "velocity", "position"]
    force_n: float = Field(default=0.0, ge=-200.0, le=200.0)
    velocity_m_s: float = Field(default=0.0, ge=-1.0, le=1.0)
    width_m: float = Field(default=0.0, ge=0.0, le=0.5)
    force_limit_n: float = Field(default=40.0, ge=0.0, le=200.0)


class GripperMotorState(Message):
    """What the simulated gripper motor measures: the finger opening (m), its rate (m/s), the
    motor current (A: from the squeeze force, plus friction, plus noise) and the force it applies."""

    SCHEMA = "GripperMotorState"
    VERSION = 1

    stamp_ns: Stamp
    sequence: Sequence
    width_m: float
    velocity_m_s: float
    current_a: float
    applied_force_n: float


class SimObject(Struct):
    """One graspable object's true state: pose in the world frame, whether it is crushed (it was
    squeezed past its crush force), its segmentation id in rendered images."""

    name: Identifier
    kind: ShortText
    position_m: Vec3
    orientation_wxyz: Quaternion
    segmentation_id: int = Field(ge=0)
    crushed: bool = False
    peak_squeeze_n: float = Field(default=0.0, ge=0.0)
    crush_force_n: float = Field(gt=0.0)
    peak_press_n: float = Field(default=0.0, ge=0.0)
    """The highest downward force the robot put on it (a finger landing on it), N; past the crush
    force it is crushed too."""
    moved_m: float = Field(default=0.0, ge=0.0)
    """How far it has moved on the table (horizontally) since the reset, m."""


class SimGroundTruth(Message):
    """The true state of the world: the robot base pose (world frame), every object, and how
    often the robot has hit something. Version 2 added ``collisions``; version 3 each object's
    ``peak_press_n`` and ``moved_m``."""

    SCHEMA = "SimGroundTruth"
    VERSION = 3

    stamp_ns: Stamp
    sim_time_ns: Stamp
    seed: int
    base_position_m: Vec3
    base_yaw_rad: float
    objects: tuple[SimObject, ...] = Field(max_length=256)
    collisions: int = Field(default=0, ge=0)
    """Contacts of the robot with walls, furniture or tables begun since the reset (not with
    objects or the floor)."""


class SimReset(Message):
    """Rebuild the world from ``seed`` (same seed, same scene); ``variant`` picks the room,
    ``layout`` the objects on its work table (``spread`` apart, or ``clutter``: 6-10, some in
    contact); ``base_pose`` puts the robot there (world frame) instead of at the origin.
    Version 2 added ``base_pose``, version 3 ``layout``."""

    SCHEMA = "SimReset"
    VERSION = 3

    seed: int = Field(ge=0)
    variant: Literal["indoor", "outdoor"] = "indoor"
    layout: Literal["spread", "clutter"] = "spread"
    base_pose: Pose2D | None = None


class SimResetDone(Message):
    """The answer to a reset: the scene that was built."""

    SCHEMA = "SimResetDone"
    VERSION = 1

    stamp_ns: Stamp
    seed: int
    variant: ShortText
    objects: tuple[ShortText, ...] = Field(max_length=256)


class SimObjectMotion(Message):
    """Move one of the twin's objects on its support, as a person or a machine would (tests and
    benchmarks only): at ``velocity_m_s`` (world x, y) and turning at ``yaw_rate_rad_s`` about
    ``center_m`` (world x, y; None: about itself), for ``duration_s``. A push of 5 cm at 5 cm/s is
    ``velocity_m_s=(0.05, 0), duration_s=1``; a turntable is a yaw rate about its axis. The motion
    ends early when the gripper's pads close on the object. The answer echoes the request."""

    SCHEMA = "SimObjectMotion"
    VERSION = 1

    name: Identifier
    velocity_m_s: tuple[float, float] = (0.0, 0.0)
    yaw_rate_rad_s: float = Field(default=0.0, ge=-1.0, le=1.0)
    center_m: tuple[float, float] | None = None
    duration_s: float = Field(gt=0.0, le=600.0)

    @model_validator(mode="after")
    def _speed(self) -> "SimObjectMotion":
        if math.hypot(*self.velocity_m_s) > 0.5:
            raise ValueError(f"velocity_m_s {self.velocity_m_s} is over 0.5 m/s")
        return self


class SimProp(Message):
    """Put the twin's crate (0.3 x 0.3 x 0.6 m) on the floor at ``position_m`` (world x, y), or
    take it away (None): an obstacle that appears in the robot's way, for tests and benchmarks."""

    SCHEMA = "SimProp"
    VERSION = 1

    position_m: tuple[float, float] | None = None
