"""The twin's gripper motor, over the twin's device keys."""

from __future__ import annotations

from common.bus import Bus, keys
from common.runtime.driver import SubscribedStream
from common.schemas import GripperMotorCommand, GripperMotorState
from services.gripper.drivers import GripperMotor, clamp_motor_command


class SimGripperMotor(GripperMotor):
    def __init__(self, bus: Bus) -> None:
        super().__init__()
        self._state = SubscribedStream(bus, keys.SIM_GRIPPER_STATE)
        self._streams.append(self._state)
        self._commands = bus.publisher(keys.SIM_GRIPPER_COMMAND)

    def send(self, command: GripperMotorCommand) -> GripperMotorCommand:
        self._require()
        applied = clamp_motor_command(command)
        self._commands.put(applied)
        return applied

    async def read_state(self, timeout_s: float) -> GripperMotorState:
        self._require()
        return await self._state.next(timeout_s)
