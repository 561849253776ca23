"""Gripper drivers. The real gripper is a motor controller on CAN (issue #5: the driver speaks
ODrive's CAN Simple protocol). In sim deployments an emulator of that controller runs inside the
gripper process and takes its physics from the twin's gripper motor, through ``SimGripperMotor``:
so the CAN driver under test is the one that runs on the robot."""

from __future__ import annotations

from common.robot import ROBOT
from common.runtime.driver import Driver
from common.schemas import GripperMotorCommand, GripperMotorState

MOTOR_BACKENDS = {"sim": "services.gripper.drivers.sim:SimGripperMotor"}


class GripperMotor(Driver):
    """The physical motor behind the controller: force, velocity or position commands in;
    opening, rate and current out."""

    kind = "gripper motor"

    def send(self, command: GripperMotorCommand) -> GripperMotorCommand:
        """Apply ``command`` with its force limit capped at the gripper's; returns what was applied."""
        raise NotImplementedError

    async def read_state(self, timeout_s: float) -> GripperMotorState:
        raise NotImplementedError


def clamp_motor_command(command: GripperMotorCommand) -> GripperMotorCommand:
    g = ROBOT.gripper
    return command.model_copy(update={
        "force_n": max(-g.max_force_n, min(command.force_n, g.max_force_n)),
        "force_limit_n": min(command.force_limit_n, g.max_force_n),
        "width_m": max(g.min_width_m, min(command.width_m, g.max_width_m)),
        "velocity_m_s": max(-g.velocity_m_s, min(command.velocity_m_s, g.velocity_m_s)),
    })
