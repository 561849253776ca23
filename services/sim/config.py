"""Settings of the twin (units in the names; see `mobigrasp sim --print-settings`)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field

from common.robot.description import LOOK_NEAR_RAD
from common.runtime.settings import ServiceSettings

LOOK_POSE_RAD = LOOK_NEAR_RAD
"""An arm pose from which the wrist camera sees the work table in front of the robot."""


class SimSettings(ServiceSettings):
    """The MuJoCo digital twin: world, physics rate, sensor rates."""

    seed: int = Field(default=0, ge=0, description="scene seed: same seed, same scene")
    variant: Literal["indoor", "outdoor"] = Field(default="indoor", description="room, or an outdoor-like field")
    layout: Literal["spread", "clutter"] = Field(default="spread", description="the work table's objects: spread apart, or a clutter "
                                                 "of 6-10, some in contact")
    physics_hz: float = Field(default=500.0, ge=200.0, le=5000.0, description="physics step rate, Hz")
    realtime_factor: float = Field(default=1.0, ge=0.0, le=100.0, description="sim seconds per wall second to aim at; 0 = as fast as possible")
    camera_hz: float = Field(default=30.0, ge=0.0, le=90.0, description="wrist RGB-D rate, Hz (0 = off)")
    lidar_hz: float = Field(default=40.0, ge=0.0, le=100.0, description="lidar scan rate, Hz (0 = off)")
    joint_state_hz: float = Field(default=100.0, gt=0.0, le=1000.0, description="arm servo state rate, Hz")
    gripper_hz: float = Field(default=200.0, gt=0.0, le=1000.0, description="gripper motor state rate, Hz")
    odom_hz: float = Field(default=50.0, gt=0.0, le=500.0, description="wheel odometry rate, Hz")
    truth_hz: float = Field(default=10.0, ge=0.0, le=100.0, description="ground-truth rate, Hz (tests only)")
    clock_hz: float = Field(default=100.0, gt=0.0, le=1000.0, description="sim clock rate, Hz")
    command_max_age_s: float = Field(default=0.1, gt=0.0, description="an arm setpoint or base command stamped this long before the "
                                     "twin's time is dropped: a servo on its serial line never gets one late, but over the bus a "
                                     "backlog arrives after an outage (checked when the sender is on the twin's clock), s")
    max_catchup_s: float = Field(default=0.05, gt=0.0, description="most sim time stepped in one go when behind, s")
    start_pose_rad: tuple[float, float, float, float, float] = Field(default=LOOK_POSE_RAD, description="arm joint targets at start, rad")
    record_dir: Path | None = Field(default=None, description="save PNG snapshots (overview and wrist) here")
    record_period_s: float = Field(default=1.0, gt=0.0, description="sim time between snapshots, s")
