"""Gripper drivers, two hardware kinds:

* ``MotorController``: the gripper's motor controller on CAN, as the service sees it (in the
  gripper's units: opening in m, current in A). ``odrive`` speaks ODrive's CAN Simple protocol
  through python-can (``odrive.py``, protocol in ``odrive_can.py``); a CANopen CiA 402 drive
  would be a second entry in ``CONTROLLER_BACKENDS``.
* ``GripperMotor``: the physical motor behind the controller. Only the twin has one to drive
  (``SimGripperMotor``): in sim deployments an emulator of the ODrive (``emulator.py``) runs in the
  gripper process on a python-can virtual bus and takes its physics from it, so the CAN driver
  under test is the one that runs on the robot.
"""

from __future__ import annotations

from dataclasses import dataclass

from common.robot import ROBOT
from common.runtime.driver import Driver, DriverChoice
from common.schemas import GripperMotorCommand, GripperMotorState

MOTOR_BACKENDS = {"sim": "services.gripper.drivers.sim:SimGripperMotor"}
CONTROLLER_BACKENDS = {"odrive": "services.gripper.drivers.odrive:OdriveCan"}
GRIPPER_DRIVERS = DriverChoice("gripper", CONTROLLER_BACKENDS, emulated=("odrive",))
"""``odrive`` (the drive on ``can``) or ``odrive-emulated`` (the same driver, an emulated ODrive on
a virtual CAN bus driving the twin's gripper motor)."""


@dataclass
class ControllerFeedback:
    """The controller's latest measurements and link health. Ages are in seconds since the last
    frame of that kind (``inf``: never). ``faults`` names what is wrong now."""

    width_m: float = float("nan")
    velocity_m_s: float = 0.0  # rate of the opening: negative while closing
    current_a: float = 0.0  # measured motor current, closing positive
    current_setpoint_a: float = 0.0
    enabled: bool = False  # the axis is in closed-loop control
    feedback_age_s: float = float("inf")
    heartbeat_age_s: float = float("inf")
    faults: tuple[str, ...] = ()
    bad_frames: int = 0


class MotorController(Driver):
    """A motor controller on the gripper's lead screw. Every command returns at once (frames are
    queued); ``feedback()`` is the latest state and never blocks. A controller keeps no motion of
    its own going after a fault: after ``enable()`` it holds until told otherwise."""

    kind = "gripper motor controller"

    def enable(self) -> None:
        """Clear latched errors and enter closed-loop control (the motor holds)."""
        raise NotImplementedError

    def disable(self) -> None:
        raise NotImplementedError

    def velocity(self, opening_m_s: float, current_limit_a: float) -> None:
        """Drive the opening at ``opening_m_s`` (negative closes), the current clamped."""
        raise NotImplementedError

    def current(self, current_a: float, current_limit_a: float) -> None:
        """Squeeze with ``current_a`` (positive closes), clamped to ``current_limit_a``."""
        raise NotImplementedError

    def position(self, width_m: float, current_limit_a: float) -> None:
        """Drive the opening to ``width_m`` and hold it there, the current clamped."""
        raise NotImplementedError

    def feedback(self) -> ControllerFeedback:
        raise NotImplementedError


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
