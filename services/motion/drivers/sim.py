"""The twin's arm servos, over the twin's device keys."""

from __future__ import annotations

from common.bus import Bus, keys
from common.runtime.driver import SubscribedStream
from common.schemas import JointSetpoint, JointState
from services.motion.drivers import ArmDriver, clamp_setpoint


class SimArm(ArmDriver):
    def __init__(self, bus: Bus, settings=None) -> None:
        super().__init__()
        self._state = SubscribedStream(bus, keys.SIM_ARM_STATE)
        self._streams.append(self._state)
        self._commands = bus.publisher(keys.SIM_ARM_COMMAND)

    async def read_state(self, timeout_s: float) -> JointState:
        self._require()
        return await self._state.next(timeout_s)

    def send(self, setpoint: JointSetpoint) -> JointSetpoint:
        self._require()
        applied = clamp_setpoint(setpoint)
        self._commands.put(applied)
        return applied
