"""An emulated ODrive (CAN Simple, firmware 0.5.x) on a python-can bus, driving a ``GripperMotor``.

In sim deployments it runs inside the gripper process on a ``virtual`` bus, with the twin's
gripper motor as its motor: the ``odrive`` driver then talks to it exactly as to the drive on the
robot. What it models of the firmware:

* axis state: IDLE at boot, CLOSED_LOOP_CONTROL on request (Set_Axis_Requested_State 8); an axis
  with an error refuses closed loop until Clear_Errors;
* control modes TORQUE, VELOCITY and POSITION (passthrough input), with Set_Limits' current limit
  clamping the squeeze and its velocity limit the speed;
* cyclic frames: heartbeat every ``heartbeat_ms``, encoder estimates and Iq every
  ``feedback_ms``; "get" messages also on request (remote frames);
* the axis watchdog (``axis.config.enable_watchdog``): no frame for ``watchdog_s`` sets
  WATCHDOG_TIMER_EXPIRED and drops to IDLE. Idle, the self-locking screw keeps the opening and the
  squeeze relaxes (the motor holds position with a token force);
* Estop: ESTOP_REQUESTED and IDLE; no motor state for ``ENCODER_TIMEOUT_S``: ENCODER_FAILED
  and IDLE (the encoder is lost). Until the first motor state it sends nothing (still booting);

Fault injection for tests: ``silent`` (stops transmitting, as a drive that hung or lost power),
``axis_error`` (latch an error), ``error_frame`` (what a SocketCAN interface reports on bus-off,
error-passive or a restart; from bus-off to the restart nothing else gets through), ``send_raw``
(any bytes).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time

import can

from common.robot import ROBOT
from common.schemas import GripperMotorCommand, GripperMotorState
from services.gripper.drivers import GripperMotor
from services.gripper.drivers import odrive_can as p
from services.gripper.drivers.odrive import CAN_ERR_BUSOFF, CAN_ERR_CRTL, CAN_ERR_CRTL_ACTIVE, CAN_ERR_CRTL_RX_PASSIVE, CAN_ERR_RESTARTED

log = logging.getLogger("mobigrasp.gripper.emulator")
ENCODER_TIMEOUT_S = 0.5  # no motor state for this long: ENCODER_FAILED (in the twin: the sim stopped). A real
# encoder is wired to the drive and never pauses; the twin's motor state comes over the bus, and on
# a loaded 2-core machine (a world rebuild, a service restarting) it paused 0.2 s now and then
IDLE_HOLD_FORCE_N = 2.0  # what the self-locking screw holds against when the motor is off
ERROR_FRAMES = {
    "bus_off": (CAN_ERR_BUSOFF, b"\x00" * 8),
    "error_passive": (CAN_ERR_CRTL, bytes([0, CAN_ERR_CRTL_RX_PASSIVE, 0, 0, 0, 0, 0, 0])),
    "error_active": (CAN_ERR_CRTL, bytes([0, CAN_ERR_CRTL_ACTIVE, 0, 0, 0, 0, 0, 0])),
    "restarted": (CAN_ERR_RESTARTED, b"\x00" * 8),
}


class OdriveEmulator:
    def __init__(self, motor: GripperMotor, channel: str, node_id: int = 0, interface: str = "virtual", heartbeat_ms: float = 100.0,
                 feedback_ms: float = 10.0, watchdog_s: float | None = 0.5, now_ns=time.monotonic_ns) -> None:
        self.motor, self.channel, self.interface, self.node_id = motor, channel, interface, node_id
        self.heartbeat_ms, self.feedback_ms, self.watchdog_s = heartbeat_ms, feedback_ms, watchdog_s
        self._now_ns = now_ns
        self.axis_state = p.AxisState.IDLE
        self.axis_error = 0
        self.control_mode, self.input_mode = p.ControlMode.POSITION, p.InputMode.PASSTHROUGH
        self.vel_limit_rev_s, self.current_limit_a = 10.0, 10.0
        self.input_pos_rev = self.input_vel_rev_s = self.input_torque_nm = 0.0
        self.silent = False
        self.ignored = 0
        self._state: GripperMotorState | None = None
        self._idle_width: float | None = None
        self._applied_at = -math.inf
        self._last_rx = time.monotonic()
        self._bus: can.BusABC | None = None
        self._tasks: list[asyncio.Task] = []
        self._running = True

    async def start(self) -> None:
        self._bus = can.Bus(interface=self.interface, channel=self.channel, receive_own_messages=False)
        reader = can.AsyncBufferedReader()
        self._notifier = can.Notifier(self._bus, [reader], loop=asyncio.get_running_loop())
        self._last_rx = time.monotonic()
        self._tasks = [asyncio.create_task(self._receive(reader), name="odrive-emulator-rx"),
                       asyncio.create_task(self._motor_state(), name="odrive-emulator-motor"),
                       asyncio.create_task(self._cyclic(), name="odrive-emulator-tx")]

    async def stop(self) -> None:
        self._running = False
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self._notifier.stop()
        if self._bus is not None:
            self._bus.shutdown()

    # ------------------------------------------------------------------------------- physics
    async def _motor_state(self) -> None:
        while self._running:  # a flag as well as cancel(): 3.11's wait_for can swallow a cancellation
            try:
                self._state = await self.motor.read_state(timeout_s=ENCODER_TIMEOUT_S)
            except TimeoutError:  # the motor's encoder went quiet: the firmware faults the axis
                if self._state is None:
                    continue  # still booting: nothing is sent before the first encoder reading
                if not self.axis_error & p.AxisError.ENCODER_FAILED:
                    log.warning("emulated ODrive: no encoder data for %.1f s, axis idle", ENCODER_TIMEOUT_S)
                self.axis_error |= p.AxisError.ENCODER_FAILED
                self.axis_state = p.AxisState.IDLE

    def _apply(self) -> None:
        """The firmware's control output, as a motor command: on every input, and every feedback
        period without one (which also feeds the twin's own watchdog)."""
        self._applied_at = time.monotonic()
        g = ROBOT.gripper
        stamp = self._now_ns()
        width = min(max(self._state.width_m, 0.0), g.max_width_m) if self._state is not None else g.max_width_m  # no -1e-15
        limit_n = min(self.current_limit_a * g.force_per_amp_n_a, g.max_force_n)
        if self.axis_state != p.AxisState.CLOSED_LOOP_CONTROL:
            if self._idle_width is None:  # the screw stops where the motor went idle
                self._idle_width = width
            cmd = GripperMotorCommand(stamp_ns=stamp, mode="position", width_m=self._idle_width, force_limit_n=IDLE_HOLD_FORCE_N)
        elif self.control_mode == p.ControlMode.TORQUE:
            force = self.input_torque_nm * 2 * math.pi / g.opening_per_rev_m
            cmd = GripperMotorCommand(stamp_ns=stamp, mode="force", force_n=max(-limit_n, min(force, limit_n)), force_limit_n=limit_n)
        elif self.control_mode == p.ControlMode.VELOCITY:
            vel = max(-self.vel_limit_rev_s, min(self.input_vel_rev_s, self.vel_limit_rev_s))
            cmd = GripperMotorCommand(stamp_ns=stamp, mode="velocity", velocity_m_s=max(-1.0, min(-vel * g.opening_per_rev_m, 1.0)),
                                      force_limit_n=limit_n)
        else:
            target = g.max_width_m - self.input_pos_rev * g.opening_per_rev_m
            cmd = GripperMotorCommand(stamp_ns=stamp, mode="position", width_m=max(0.0, min(target, 0.5)), force_limit_n=limit_n)
        self.motor.send(cmd)

    # ------------------------------------------------------------------------------- receive
    async def _receive(self, reader: can.AsyncBufferedReader) -> None:
        async for frame in reader:
            if frame.is_error_frame or frame.is_extended_id or (frame.arbitration_id >> 5) != self.node_id:
                self.ignored += 1
                continue
            self._last_rx = time.monotonic()  # the firmware feeds the watchdog on any frame for the axis
            cmd = frame.arbitration_id & 0x1F
            if frame.is_remote_frame:
                self._answer(cmd)
                continue
            try:
                _, message = p.decode(frame.arbitration_id, bytes(frame.data))
                self._on_message(message)
            except p.ProtocolError as exc:
                log.warning("emulated ODrive ignores a frame: %s", exc)
                self.ignored += 1
            except Exception:  # noqa: BLE001 - as the firmware, never stop listening
                log.exception("emulated ODrive: handling a frame failed")

    def _on_message(self, m: p.Message) -> None:
        if isinstance(m, p.SetAxisState):
            if m.state == p.AxisState.CLOSED_LOOP_CONTROL and not self.axis_error:
                self.axis_state, self._idle_width = p.AxisState.CLOSED_LOOP_CONTROL, None
                if self._state is not None:  # entering closed loop holds where it is
                    g = ROBOT.gripper
                    self.input_pos_rev = (g.max_width_m - self._state.width_m) / g.opening_per_rev_m
                self.input_vel_rev_s = self.input_torque_nm = 0.0
            elif m.state == p.AxisState.IDLE:
                self.axis_state = p.AxisState.IDLE
            elif m.state == p.AxisState.CLOSED_LOOP_CONTROL:
                self.axis_error |= p.AxisError.INVALID_STATE
        elif isinstance(m, p.ClearErrors):
            self.axis_error = 0
        elif isinstance(m, p.Estop):
            self.axis_error |= p.AxisError.ESTOP_REQUESTED
            self.axis_state = p.AxisState.IDLE
        elif isinstance(m, p.SetControllerMode):
            self.control_mode, self.input_mode = p.ControlMode(m.control_mode), p.InputMode(m.input_mode)
        elif isinstance(m, p.SetLimits):
            self.vel_limit_rev_s, self.current_limit_a = abs(m.vel_limit_rev_s), abs(m.current_limit_a)
        elif isinstance(m, p.SetInputPos):
            self.input_pos_rev = m.pos_rev
        elif isinstance(m, p.SetInputVel):
            self.input_vel_rev_s = m.vel_rev_s
        elif isinstance(m, p.SetInputTorque):
            self.input_torque_nm = m.torque_nm
        else:
            self.ignored += 1
            return
        self._apply()

    # -------------------------------------------------------------------------------- transmit
    def _messages(self) -> dict[int, p.Message]:
        g = ROBOT.gripper
        s = self._state
        width, velocity = (s.width_m, s.velocity_m_s) if s is not None else (g.max_width_m, 0.0)
        measured = 0.0
        if s is not None:
            measured = math.copysign(s.current_a, -s.applied_force_n) if s.applied_force_n else s.current_a
        setpoint = -(s.applied_force_n if s is not None else 0.0) / g.force_per_amp_n_a
        return {
            p.Cmd.HEARTBEAT: p.Heartbeat.of(self.axis_error, self.axis_state, controller_error=bool(self.axis_error & p.AxisError.CONTROLLER_FAILED)),
            p.Cmd.GET_ENCODER_ESTIMATES: p.EncoderEstimates((g.max_width_m - width) / g.opening_per_rev_m, -velocity / g.opening_per_rev_m),
            p.Cmd.GET_IQ: p.Iq(setpoint, measured),
            p.Cmd.GET_BUS_VOLTAGE_CURRENT: p.BusVoltageCurrent(24.0, abs(measured) * 0.2),
        }

    def _transmit(self, message: p.Message) -> None:
        if self.silent or self._bus is None or self._state is None:  # silent, or booting (no encoder reading yet)
            return
        arbitration, data = p.encode(self.node_id, message)
        with contextlib.suppress(can.CanError):
            self._bus.send(can.Message(arbitration_id=arbitration, data=data, is_extended_id=False))

    def _answer(self, cmd: int) -> None:
        message = self._messages().get(cmd)
        if message is not None:
            self._transmit(message)

    async def _cyclic(self) -> None:
        period = self.feedback_ms / 1000.0
        beats = max(1, round(self.heartbeat_ms / self.feedback_ms))
        tick = 0
        next_t = time.monotonic()
        while True:
            try:
                self._cycle(tick, beats)
            except Exception:  # noqa: BLE001 - the emulated drive keeps running, and says what went wrong
                log.exception("emulated ODrive: cycle failed")
            tick += 1
            next_t += period
            await asyncio.sleep(max(0.0, next_t - time.monotonic()))

    def _cycle(self, tick: int, beats: int) -> None:
        if self.watchdog_s and self.axis_state == p.AxisState.CLOSED_LOOP_CONTROL and time.monotonic() - self._last_rx > self.watchdog_s:
            self.axis_error |= p.AxisError.WATCHDOG_TIMER_EXPIRED
            self.axis_state = p.AxisState.IDLE
            log.warning("emulated ODrive: watchdog expired, axis idle")
        if time.monotonic() - self._applied_at >= self.feedback_ms / 1000.0:
            self._apply()
        messages = self._messages()
        self._transmit(messages[p.Cmd.GET_ENCODER_ESTIMATES])
        self._transmit(messages[p.Cmd.GET_IQ])
        if tick % beats == 0:
            self._transmit(messages[p.Cmd.HEARTBEAT])

    # ------------------------------------------------------------------------- fault injection
    def error_frame(self, kind: str) -> None:
        """Put on the bus the error frame a SocketCAN interface delivers for ``kind``."""
        arbitration, data = ERROR_FRAMES[kind]
        assert self._bus is not None
        if kind == "restarted":
            self.silent = False
        self._bus.send(can.Message(arbitration_id=arbitration, data=data, is_error_frame=True, is_extended_id=False))
        if kind == "bus_off":  # an interface that is bus-off receives nothing until it restarts
            self.silent = True

    def send_raw(self, arbitration_id: int, data: bytes, **flags: bool) -> None:
        assert self._bus is not None
        self._bus.send(can.Message(arbitration_id=arbitration_id, data=data, **{"is_extended_id": False, **flags}))
