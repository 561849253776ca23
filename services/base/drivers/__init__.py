"""Base and lidar drivers: one interface per kind, sim implementations (the real crawler
controllers and the Hokuyo SCIP 2.0 driver join with issue #7)."""

from __future__ import annotations

from common.robot import ROBOT
from common.runtime.driver import Driver
from common.schemas import LidarScan, Odometry, VelocityCommand

BASE_BACKENDS = {"sim": "services.base.drivers.sim:SimBase"}
LIDAR_BACKENDS = {"sim": "services.base.drivers.sim:SimLidar"}


class BaseDriver(Driver):
    """The skid-steer base: body-frame velocity in, wheel odometry out."""

    kind = "base"

    def send_velocity(self, command: VelocityCommand) -> VelocityCommand:
        """Apply ``command`` clamped to the base's speed limits; returns what was applied."""
        raise NotImplementedError

    async def read_odometry(self, timeout_s: float) -> Odometry:
        raise NotImplementedError


class LidarDriver(Driver):
    kind = "lidar"

    async def next_scan(self, timeout_s: float) -> LidarScan:
        raise NotImplementedError


def clamp_velocity(command: VelocityCommand) -> VelocityCommand:
    b = ROBOT.base
    v = min(max(command.linear_m_s, -b.max_linear_m_s), b.max_linear_m_s)
    w = min(max(command.angular_rad_s, -b.max_angular_rad_s), b.max_angular_rad_s)
    return command.model_copy(update={"linear_m_s": v, "angular_rad_s": w})
