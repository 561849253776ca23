"""The gripper service process: commands in (``gripper/command``), state out (``gripper/state``
at ``state_hz``), the grip logic (``control.py``, ``loop.py``) at ``control_hz`` on the motor
controller's feedback (``drivers/``).

In sim deployments (``gripper_driver=odrive-emulated``) an emulated ODrive runs here on a
python-can virtual bus, with the twin's gripper motor behind it; on the robot the same ``odrive``
driver talks to the real drive on ``can.interface``/``can.channel``. Safety: commands older than ``command_max_age_s`` or
arriving during a fault are refused (logged, counted in the heartbeat); any controller fault puts
the grip in ``fault`` (hold where it is, no squeeze) and the service's health in ``fault`` with
the faults named; the axis is re-armed only by a new command, never by itself. The safety latch
(``common/runtime/safety.py``: engaged, or no fresh ``safety/state``) keeps the present grip
without squeezing harder, holds moving fingers where they are, and refuses every finger-moving
command (open, release, position, grip) until it is released: dropping a held object is not a
safe stop. Command ids are unique per sender; a repeated one is refused.
"""

from __future__ import annotations

from common.bus import keys
from common.runtime.driver import load_driver
from common.runtime.safety import FIRST_SAFETY_STATE_S, start_gate
from common.runtime.service import Service
from common.schemas import GripperState
from services.gripper.config import GripperSettings
from services.gripper.drivers import GRIPPER_DRIVERS, MOTOR_BACKENDS
from services.gripper.loop import GripperLoop


class GripperService(Service[GripperSettings]):
    """Gripper over CAN with current-feedback PID."""

    name = "gripper"
    settings_type = GripperSettings

    async def run(self) -> None:
        s = self.settings
        can = s.can
        if GRIPPER_DRIVERS.real(s.gripper_driver)[1]:
            from services.gripper.emulator import OdriveEmulator

            motor = load_driver(MOTOR_BACKENDS, "sim", self.bus)
            await motor.connect()
            self.resources.push_async_callback(motor.close)
            self.emulator = OdriveEmulator(motor, can.channel, can.node_id, can.interface, now_ns=self.clock.now_ns)
            await self.emulator.start()
            self.resources.push_async_callback(self.emulator.stop)
        controller = GRIPPER_DRIVERS.load(s.gripper_driver, interface=can.interface, channel=can.channel, bitrate=can.bitrate,
                                          node_id=can.node_id, heartbeat_timeout_s=s.heartbeat_timeout_s, feedback_timeout_s=s.feedback_timeout_s)
        await controller.connect()
        self.resources.push_async_callback(controller.close)
        self.loop = GripperLoop(controller, s, self.clock.now_ns)
        self.safety = start_gate(self, self.loop.safety_stop)
        self.loop.stop_reason = lambda: self.safety.stopped
        self._state_pub = self.bus.publisher(keys.GRIPPER_STATE)
        commands = self.bus.subscribe(keys.GRIPPER_COMMAND, policy="fifo")
        self.tasks.create_task(self._commands(commands), name="gripper-commands")
        self.tasks.create_task(self.loop.run(self._on_state, max(1, round(s.control_hz / s.state_hz))), name="gripper-control")
        await self.safety.first_state(FIRST_SAFETY_STATE_S)

    async def _commands(self, commands) -> None:
        async for command in commands:
            self.loop.command(command)

    def _on_state(self, state: GripperState) -> None:
        self._state_pub.put(state)
        loop = self.loop
        self.safety.check()
        refused = f"; {loop.refused} commands refused (last: {loop.last_refusal})" if loop.refused else ""
        if loop.feedback.faults:
            self.set_health("fault", f"faults: {', '.join(loop.feedback.faults)}; phase {state.phase}{refused}")
        elif state.phase == "fault":
            self.set_health("degraded", f"fault cleared ({', '.join(loop.grip.fault_causes)}); holding until the next command{refused}")
        else:
            self.set_health("ready", f"phase {state.phase}, {state.width_m * 1000:.1f} mm, {state.current_a:.2f} A{refused}")
