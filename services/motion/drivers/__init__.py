"""Arm drivers: one interface, the twin's servos (``sim``) and the real Dynamixel X-series bus
(``dynamixel``, tested against a byte-level emulator on a pseudo-terminal)."""

from __future__ import annotations

import numpy as np

from common.robot import ROBOT
from common.runtime.driver import Driver, DriverChoice
from common.schemas import JointSetpoint, JointState

BACKENDS = {"sim": "services.motion.drivers.sim:SimArm", "dynamixel": "services.motion.drivers.dynamixel:DynamixelArm"}
"""Driver name -> ``module:Class`` (constructed with the bus and the motion settings; dynamixel
also with its own settings, ``MotionSettings.dynamixel``)."""
ARM_DRIVERS = DriverChoice("arm", BACKENDS)


class ArmDriver(Driver):
    """Position-controlled arm joints (joint0..joint4)."""

    kind = "arm"

    async def read_state(self, timeout_s: float) -> JointState:
        """The next measured joint state; ``TimeoutError`` if none within ``timeout_s``."""
        raise NotImplementedError

    def send(self, setpoint: JointSetpoint) -> JointSetpoint:
        """Apply ``setpoint`` clamped to the joint limits; returns what was applied."""
        raise NotImplementedError

    faults: tuple[str, ...] = ()
    """What is wrong now (a servo's hardware error, its watchdog tripped); ``send`` refuses meanwhile."""

    def enable(self) -> None:
        """Re-arm after a fault, for a new command (nothing to do for a driver without faults)."""


def clamp_setpoint(setpoint: JointSetpoint) -> JointSetpoint:
    """``setpoint`` within the description's position and velocity limits (``clamped`` set if changed)."""
    if tuple(setpoint.names) != ROBOT.arm_joint_names:
        from common.runtime.driver import DriverError

        raise DriverError(f"setpoint names {setpoint.names} are not the arm's joints {ROBOT.arm_joint_names}")
    if not np.isfinite(setpoint.position).all() or not np.isfinite(setpoint.velocity or [0.0]).all():
        from common.runtime.driver import DriverError

        raise DriverError(f"setpoint {setpoint.sequence} has a non-finite position or velocity: refused")
    lower = np.array([j.lower_rad for j in ROBOT.joints])
    upper = np.array([j.upper_rad for j in ROBOT.joints])
    position = np.clip(setpoint.position, lower, upper)
    velocity = setpoint.velocity
    if velocity:
        limit = np.array([j.velocity_rad_s for j in ROBOT.joints])
        velocity = tuple(np.clip(velocity, -limit, limit).tolist())
    clamped = not np.array_equal(position, setpoint.position) or velocity != setpoint.velocity
    return setpoint.model_copy(update={"position": tuple(position.tolist()), "velocity": velocity, "clamped": clamped})
