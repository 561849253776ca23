"""Arm messages: joint state, setpoints, trajectories and the motion service's command."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, model_validator

from common.schemas.message import Message, Struct
from common.schemas.types import Fraction, Identifier, Sequence, ShortText, Stamp, Vec3


def _same_length(names: tuple[str, ...], **columns: tuple[float, ...]) -> None:
    for field, values in columns.items():
        if values and len(values) != len(names):
            raise ValueError(f"{field} has {len(values)} values for {len(names)} joint names")


class JointState(Message):
    """Measured joint state. Revolute joints in rad, rad/s, N*m; a gripper finger joint
    (``joint5``, the URDF's left finger: half the opening) in m, m/s and N. Empty
    ``velocity``/``effort`` mean not measured."""

    SCHEMA = "JointState"
    VERSION = 1

    stamp_ns: Stamp
    names: tuple[ShortText, ...] = Field(min_length=1, max_length=32)
    position: tuple[float, ...]
    velocity: tuple[float, ...] = ()
    effort: tuple[float, ...] = ()

    @model_validator(mode="after")
    def _lengths(self) -> "JointState":
        if len(self.position) != len(self.names):
            raise ValueError(f"position has {len(self.position)} values for {len(self.names)} joint names")
        _same_length(self.names, velocity=self.velocity, effort=self.effort)
        return self


class JointSetpoint(Message):
    """One joint-space setpoint, as streamed to the arm driver (and the applied one, after
    clamping, that the driver reports). Units as in :class:`JointState`. ``effort_limit``: the
    most torque each joint may apply for it (N*m; a compliant move: a finger that meets something
    presses no harder than that allows), empty for the servos' own limits. Version 2 added
    ``effort_limit``."""

    SCHEMA = "JointSetpoint"
    VERSION = 2

    stamp_ns: Stamp
    sequence: Sequence
    names: tuple[ShortText, ...] = Field(min_length=1, max_length=32)
    position: tuple[float, ...]
    velocity: tuple[float, ...] = ()
    acceleration: tuple[float, ...] = ()
    effort_limit: tuple[Annotated[float, Field(gt=0.0)], ...] = ()
    clamped: bool = False
    """True when the driver changed the requested values to respect the limits."""

    @model_validator(mode="after")
    def _lengths(self) -> "JointSetpoint":
        if len(self.position) != len(self.names):
            raise ValueError(f"position has {len(self.position)} values for {len(self.names)} joint names")
        _same_length(self.names, velocity=self.velocity, acceleration=self.acceleration, effort_limit=self.effort_limit)
        return self


class TrajectoryPoint(Struct):
    """A waypoint at ``time_from_start_s``: positions (rad), velocities (rad/s), accelerations (rad/s^2)."""

    time_from_start_s: float = Field(ge=0.0)
    position: tuple[float, ...]
    velocity: tuple[float, ...] = ()
    acceleration: tuple[float, ...] = ()


class JointTrajectory(Message):
    """A planned joint trajectory (published for preview and for the pre-execution check)."""

    SCHEMA = "JointTrajectory"
    VERSION = 1

    stamp_ns: Stamp
    plan_id: Identifier
    names: tuple[ShortText, ...] = Field(min_length=1, max_length=32)
    points: tuple[TrajectoryPoint, ...] = Field(min_length=1, max_length=100_000)

    @model_validator(mode="after")
    def _shape(self) -> "JointTrajectory":
        previous = -1.0
        for i, point in enumerate(self.points):
            if len(point.position) != len(self.names):
                raise ValueError(f"points[{i}].position has {len(point.position)} values for {len(self.names)} joints")
            if point.time_from_start_s <= previous:
                raise ValueError(f"points[{i}].time_from_start_s is not increasing")
            previous = point.time_from_start_s
        return self


class ArmCommand(Message):
    """A command to the motion service outside a grasp: halt, hold, or move to joints or a point.

    ``halt`` stops through a jerk-limited ramp; ``joints`` needs ``joint_target``; ``point`` needs
    ``point_base_m`` (arm base frame) and uses ``approach``. ``speed_scale`` scales every limit.
    """

    SCHEMA = "ArmCommand"
    VERSION = 2

    stamp_ns: Stamp
    command_id: Identifier
    mode: Literal["halt", "hold", "joints", "point"]
    joint_target: tuple[float, ...] = ()
    point_base_m: Vec3 | None = None
    approach: Literal["auto", "top", "front"] = "auto"
    speed_scale: Fraction = 1.0
    source: ShortText = ""
    """Who sends it (``console``, ``voice``, ``cli``...): command ids are unique per sender."""

    @model_validator(mode="after")
    def _target(self) -> "ArmCommand":
        if self.mode == "joints" and not self.joint_target:
            raise ValueError("mode 'joints' needs joint_target")
        if self.mode == "point" and self.point_base_m is None:
            raise ValueError("mode 'point' needs point_base_m")
        return self
