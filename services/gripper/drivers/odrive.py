"""The gripper's ODrive over CAN (CAN Simple, firmware 0.5.x) through python-can.

Commands map onto the axis' control modes: ``velocity`` is VELOCITY_CONTROL with Set_Input_Vel,
``current`` is TORQUE_CONTROL with Set_Input_Torque (torque = current x the motor's torque
constant), ``position`` is POSITION_CONTROL with Set_Input_Pos; every change of mode or limit is a
Set_Controller_Modes or Set_Limits frame first. Units: the screw turns ``opening_per_rev_m`` of
opening per motor turn, position 0 fully open, positive turns closing (``common/robot``).

Feedback comes from the axis' cyclic frames: the heartbeat (axis error and state), encoder
estimates and Iq (``axis.config.can.heartbeat_rate_ms`` 100, ``encoder_rate_ms`` 10 and
``iq_rate_ms`` 10 on the real drive). The link is watched: no heartbeat within
``heartbeat_timeout_s`` or no feedback within ``feedback_timeout_s`` are faults; so are the
controller's error states as the CAN interface reports them, in error frames (SocketCAN's
``CAN_ERR_BUSOFF``, ``CAN_ERR_CRTL`` with RX/TX passive; ``CAN_ERR_RESTARTED`` clears bus-off) or
in ``bus.state`` where the interface has one (PCAN, ...). Frames from other nodes, unknown
commands, wrong lengths and NaNs are counted and dropped.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time

import can

from common.robot import ROBOT
from common.runtime.driver import DriverError
from services.gripper.drivers import ControllerFeedback, MotorController
from services.gripper.drivers import odrive_can as p

log = logging.getLogger("mobigrasp.gripper.odrive")

# SocketCAN error-frame layout (linux/can/error.h): error class in the id, details in the data
CAN_ERR_CRTL, CAN_ERR_BUSOFF, CAN_ERR_RESTARTED = 0x004, 0x040, 0x100
CAN_ERR_CRTL_RX_PASSIVE, CAN_ERR_CRTL_TX_PASSIVE, CAN_ERR_CRTL_ACTIVE = 0x10, 0x20, 0x40
PASSIVE_CLEAR_S = 2.0  # error-passive is over after this long without error frames (if no "active" report)
ENABLE_GRACE_S = 0.25  # the axis reports closed loop in its next heartbeat (100 ms)
POLL_CREDIT_S = 0.02  # a poll counts for at most this much listening (the control loop polls every 10 ms)


class OdriveCan(MotorController):
    def __init__(self, interface: str = "socketcan", channel: str = "can0", bitrate: int = 1_000_000, node_id: int = 0,
                 heartbeat_timeout_s: float = 0.35, feedback_timeout_s: float = 0.1, clock=time.monotonic) -> None:
        super().__init__()
        p.arbitration_id(node_id, 0)  # a node id out of range is refused now, not at the first frame
        self.interface, self.channel, self.bitrate, self.node_id = interface, channel, bitrate, node_id
        self.heartbeat_timeout_s, self.feedback_timeout_s = heartbeat_timeout_s, feedback_timeout_s
        self._clock = clock
        self._bus: can.BusABC | None = None
        self._notifier: can.Notifier | None = None
        self._reader: can.AsyncBufferedReader | None = None
        self._task: asyncio.Task | None = None
        self._mode: tuple[int, int] | None = None
        self._limits: tuple[float, float] | None = None
        self._enabled_wanted = False
        self._pos_rev = self._vel_rev_s = math.nan
        self._iq_set = self._iq = 0.0
        self._axis_error = 0
        self._axis_state: int = p.AxisState.UNDEFINED  # the heartbeat's raw byte: states beyond AxisState's come too
        self._t_feedback = self._t_heartbeat = -math.inf
        self._bus_off = self._passive = False
        self._t_error = -math.inf
        self._t_enable = -math.inf
        self._t_polled = -math.inf  # the last feedback() call
        self._listened = {"feedback": [-math.inf, 0.0], "heartbeat": [-math.inf, 0.0]}
        """Per stream: [the frame time it refers to, how long this process has listened since it]."""
        self._send_failures = 0
        self.bad_frames = 0

    # ------------------------------------------------------------------------------- lifecycle
    async def connect(self) -> None:
        try:
            self._bus = can.Bus(interface=self.interface, channel=self.channel, bitrate=self.bitrate)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise DriverError(f"CAN interface {self.interface}:{self.channel} cannot be opened: {exc}") from exc
        self._reader = can.AsyncBufferedReader()
        self._notifier = can.Notifier(self._bus, [self._reader], loop=asyncio.get_running_loop())
        self._task = asyncio.create_task(self._receive(), name="odrive-rx")
        await super().connect()

    async def close(self) -> None:
        if self._bus is not None and self._connected:
            with contextlib.suppress(can.CanError, DriverError):
                self._send(p.SetAxisState(p.AxisState.IDLE))
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        if self._notifier is not None:
            self._notifier.stop()
        if self._bus is not None:
            self._bus.shutdown()
        self._bus = self._notifier = self._task = None
        await super().close()

    # -------------------------------------------------------------------------------- commands
    def _put(self, frame: can.Message, what: str) -> None:
        if self._bus is None:
            raise DriverError(f"{self.kind} {self.interface}:{self.channel} is not connected")
        try:
            self._bus.send(frame, timeout=0.01)
        except can.CanError as exc:
            self._send_failures += 1
            raise DriverError(f"CAN send of {what} to node {self.node_id} failed: {exc}") from exc
        self._send_failures = 0

    def _send(self, message: p.Message) -> None:
        arbitration, data = p.encode(self.node_id, message)
        self._put(can.Message(arbitration_id=arbitration, data=data, is_extended_id=False), type(message).__name__)

    def request(self, message_type: type[p.Message]) -> None:
        """Ask the axis for one "get" message now: a remote frame with that message's length."""
        arbitration = p.arbitration_id(self.node_id, message_type.CMD)
        self._put(can.Message(arbitration_id=arbitration, is_extended_id=False, is_remote_frame=True, dlc=message_type.size()),
                  f"a request for {message_type.__name__}")

    def _ensure(self, control: p.ControlMode, current_limit_a: float, vel_limit_rev_s: float) -> None:
        self._require()
        mode = (int(control), int(p.InputMode.PASSTHROUGH))
        if self._mode != mode:
            self._send(p.SetControllerMode(*mode))
            self._mode = mode
        limits = (round(vel_limit_rev_s, 4), round(max(current_limit_a, 0.0), 4))
        if self._limits != limits:
            self._send(p.SetLimits(*limits))
            self._limits = limits

    def enable(self) -> None:
        self._require()
        self._send(p.ClearErrors())
        self._send(p.SetAxisState(p.AxisState.CLOSED_LOOP_CONTROL))
        self._enabled_wanted, self._t_enable = True, self._clock()

    def disable(self) -> None:
        self._require()
        self._send(p.SetAxisState(p.AxisState.IDLE))
        self._enabled_wanted = False

    @staticmethod
    def _rev(width_m: float) -> float:
        g = ROBOT.gripper
        return (g.max_width_m - width_m) / g.opening_per_rev_m

    def velocity(self, opening_m_s: float, current_limit_a: float) -> None:
        g = ROBOT.gripper
        speed = max(-g.velocity_m_s, min(opening_m_s, g.velocity_m_s))
        self._ensure(p.ControlMode.VELOCITY, current_limit_a, g.velocity_m_s / g.opening_per_rev_m * 1.2)
        self._send(p.SetInputVel(-speed / g.opening_per_rev_m, 0.0))

    def current(self, current_a: float, current_limit_a: float) -> None:
        g = ROBOT.gripper
        amps = max(-current_limit_a, min(current_a, current_limit_a))
        self._ensure(p.ControlMode.TORQUE, current_limit_a, g.velocity_m_s / g.opening_per_rev_m * 1.2)
        self._send(p.SetInputTorque(amps * g.torque_constant_nm_a))

    def position(self, width_m: float, current_limit_a: float) -> None:
        g = ROBOT.gripper
        width = max(g.min_width_m, min(width_m, g.max_width_m))
        self._ensure(p.ControlMode.POSITION, current_limit_a, g.velocity_m_s / g.opening_per_rev_m)
        self._send(p.SetInputPos.of(self._rev(width)))

    # -------------------------------------------------------------------------------- feedback
    async def _receive(self) -> None:
        assert self._reader is not None
        async for frame in self._reader:
            try:
                self._on_frame(frame)
            except Exception:  # noqa: BLE001 - a frame must never take the driver down
                self.bad_frames += 1
                log.exception("frame handling failed")

    def _on_frame(self, frame: can.Message) -> None:
        if frame.is_error_frame:
            self._on_error_frame(frame)
            return
        if self._bus_off:  # frames flow again: the controller is back on the bus
            self._bus_off = False
        if frame.is_extended_id or frame.is_remote_frame:
            return  # another protocol's traffic, or someone's request: not ours to read
        try:
            node, message = p.decode(frame.arbitration_id, bytes(frame.data))
        except p.ProtocolError as exc:
            if (frame.arbitration_id >> 5) == self.node_id:
                self.bad_frames += 1
                log.warning("bad frame from node %d: %s", self.node_id, exc)
            return
        if node != self.node_id or message.CMD not in p.FROM_AXIS:
            return
        now = self._clock()
        if isinstance(message, p.Heartbeat):
            self._axis_error, self._axis_state, self._t_heartbeat = message.axis_error, message.axis_state, now
        elif isinstance(message, p.EncoderEstimates):
            self._pos_rev, self._vel_rev_s, self._t_feedback = message.pos_rev, message.vel_rev_s, now
        elif isinstance(message, p.Iq):
            self._iq_set, self._iq = message.setpoint_a, message.measured_a

    def _on_error_frame(self, frame: can.Message) -> None:
        self._t_error = self._clock()
        cls = frame.arbitration_id
        data = bytes(frame.data) + bytes(8)
        if cls & CAN_ERR_BUSOFF:
            self._bus_off = True
            log.error("CAN bus-off on %s", self.channel)
        if cls & CAN_ERR_RESTARTED:
            self._bus_off = False
        if cls & CAN_ERR_CRTL:
            if data[1] & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE):
                self._passive = True
                log.warning("CAN error-passive on %s", self.channel)
            if data[1] & CAN_ERR_CRTL_ACTIVE:
                self._passive = False

    def _bus_state(self) -> None:
        """Interfaces that know their controller's state (PCAN, ...) say so in ``bus.state``."""
        if self._bus is None:
            return
        try:
            state = self._bus.state
        except (NotImplementedError, can.CanError):
            return
        if state == can.BusState.ERROR:
            self._bus_off = True
        elif state == can.BusState.PASSIVE:
            self._passive = True

    def _silence(self, stream: str, t_frame: float, now: float, credit: float) -> float:
        """How long this process has listened on ``stream`` since its last frame at ``t_frame``
        (infinite when never heard)."""
        if math.isinf(t_frame):
            return math.inf
        entry = self._listened[stream]
        if entry[0] != t_frame:  # a new frame: listening starts from it (no more than one poll's credit)
            entry[0], entry[1] = t_frame, min(now - t_frame, POLL_CREDIT_S)
        elif math.isinf(credit):  # this process stalled: what came meanwhile is not read yet
            entry[1] = 0.0
        else:
            entry[1] += credit
        return entry[1]

    def feedback(self) -> ControllerFeedback:
        """The latest state. A link times out after this process has *listened* that long since
        the last frame. A gap in polling longer than the feedback timeout is a stall of this
        process (the frames queued meanwhile had no chance to be read): listening starts again
        after it. A shorter gap (a late poll on a busy machine) counts for at most
        ``POLL_CREDIT_S``. Meanwhile the ages tell the feedback is stale. A drive never heard
        from is not up: a fault from the start."""
        g = ROBOT.gripper
        now = self._clock()
        gap = max(now - self._t_polled, 0.0)
        # a gap longer than the feedback timeout is a stall: listening starts again from here;
        # a shorter one (a late poll) counts for at most POLL_CREDIT_S
        credit = -math.inf if gap > self.feedback_timeout_s else min(gap, POLL_CREDIT_S)
        self._t_polled = now
        self._bus_state()
        fb_age, hb_age = now - self._t_feedback, now - self._t_heartbeat
        faults = []
        if not self._connected:
            faults.append("not_connected")
        if self._silence("heartbeat", self._t_heartbeat, now, credit) > self.heartbeat_timeout_s:
            faults.append("no_heartbeat")  # never heard: not up yet, a fault from the start
        if self._silence("feedback", self._t_feedback, now, credit) > self.feedback_timeout_s:
            faults.append("no_feedback")
        if self._bus_off:
            faults.append("bus_off")
        if self._passive and now - self._t_error > PASSIVE_CLEAR_S and hb_age <= self.heartbeat_timeout_s:
            self._passive = False  # error-free traffic for a while: the error counters are back down
        if self._passive:
            faults.append("error_passive")
        if self._send_failures:
            faults.append("send_failed")
        if self._axis_error:
            faults += [f"axis_{name}" for name in p.axis_error_names(self._axis_error)]
        enabled = self._axis_state == p.AxisState.CLOSED_LOOP_CONTROL
        if self._enabled_wanted and not enabled and hb_age <= self.heartbeat_timeout_s and now - self._t_enable > ENABLE_GRACE_S:
            faults.append("axis_not_in_closed_loop")
        return ControllerFeedback(
            width_m=g.max_width_m - self._pos_rev * g.opening_per_rev_m, velocity_m_s=-self._vel_rev_s * g.opening_per_rev_m,
            current_a=self._iq, current_setpoint_a=self._iq_set, enabled=enabled, feedback_age_s=fb_age, heartbeat_age_s=hb_age,
            faults=tuple(faults), bad_frames=self.bad_frames)
