"""Base and lidar drivers: one interface per kind. Lidar: ``sim`` (the twin's scans over its
device key) and ``hokuyo`` (the UTM-30LX over SCIP 2.0, USB serial or TCP; tested against the
emulator in ``services/base/emulator.py``). Base: ``sim`` (the twin's tracks); see
``BaseDriver`` for what a real crawler's driver must do."""

from __future__ import annotations

import numpy as np

from common.frozen import Signature, digest
from common.robot import ROBOT
from common.runtime.driver import Driver, DriverChoice
from common.schemas import LidarScan, Odometry, VelocityCommand

BASE_BACKENDS = {"sim": "services.base.drivers.sim:SimBase"}
LIDAR_BACKENDS = {"sim": "services.base.drivers.sim:SimLidar", "hokuyo": "services.base.drivers.hokuyo:HokuyoLidar"}
BASE_DRIVERS = DriverChoice("base", BASE_BACKENDS)
LIDAR_DRIVERS = DriverChoice("lidar", LIDAR_BACKENDS, emulated=("hokuyo",))


class BaseDriver(Driver):
    """The skid-steer base: body-frame velocity in, wheel odometry out.

    The real crawler's driver goes here, beside ``SimBase``, as ``BASE_BACKENDS["crawler"]``: the
    two track motor controllers on CAN (python-can, as the gripper's ODrive driver in
    ``services/gripper/drivers/odrive_can.py``). What it must do:

    * ``send_velocity``: clamp to ``ROBOT.base`` limits, turn (v, w) into track speeds
      ``v -/+ w * track_width_m / 2`` (m/s, then motor turns/s through the sprocket radius and the
      gear ratio), send both in one control period, return what was applied;
    * arm each controller's own CAN watchdog (``BASE_COMMAND_TIMEOUT_S`` in the twin: 0.5 s), so
      a dead process or a cut bus stops the tracks without this code;
    * ``read_odometry``: integrate the controllers' encoder estimates (skid-steer kinematics, the
      same ``odom`` frame the twin reports) and stamp each sample with the service clock;
    * report a controller fault (over-current, under-voltage, a missed heartbeat) as
      ``DriverError``, and refuse velocities until it is cleared.

    It is not written: the crawler's controllers and their CAN protocol are not known here.
    """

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


def scan_signature(scan: LidarScan) -> Signature:
    """What makes two scans the same, for the frozen-lidar check (``common/frozen.py``): the
    stamp, and every range and intensity bit for bit. A live lidar's range noise (the twin's
    too) never repeats over a scan's 1081 beams; a frozen one repeats them all."""
    intensities = scan.intensities if scan.intensities is not None else np.empty(0, np.float32)
    return scan.stamp_ns, digest(np.ascontiguousarray(scan.ranges_m), np.ascontiguousarray(intensities))


def clamp_velocity(command: VelocityCommand) -> VelocityCommand:
    b = ROBOT.base
    v = min(max(command.linear_m_s, -b.max_linear_m_s), b.max_linear_m_s)
    w = min(max(command.angular_rad_s, -b.max_angular_rad_s), b.max_angular_rad_s)
    return command.model_copy(update={"linear_m_s": v, "angular_rad_s": w})
