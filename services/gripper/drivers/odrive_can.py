"""ODrive's "CAN Simple" protocol (firmware 0.5.x), as documented in ODrive's ``can-protocol.rst``
and its message table (``docs/_static/can-protocol.csv``): encoding and decoding only, no I/O.

Frame: 11-bit arbitration id ``node_id << 5 | cmd_id`` (node 0..63, command 0..31); all multibyte
values little-endian. The messages used here, with their payloads:

====  ========================  ======  ===============================================================
id    name                      sender  payload (start byte: type)
====  ========================  ======  ===============================================================
0x01  Heartbeat                 axis    0: u32 axis error, 4: u8 axis state, 5.0 motor error flag,
                                        6.0 encoder error flag, 7.0 controller error flag,
                                        7.7 trajectory done flag
0x02  Estop                     master  (none)
0x07  Set Axis Requested State  master  0: u32 state (1 idle, 8 closed loop)
0x09  Get Encoder Estimates     axis    0: f32 position (rev), 4: f32 velocity (rev/s)
0x0B  Set Controller Modes      master  0: i32 control mode (1 torque, 2 velocity, 3 position), 4: i32 input mode
0x0C  Set Input Pos             master  0: f32 position (rev), 4: i16 vel FF (x0.001 rev/s), 6: i16 torque FF (x0.001 Nm)
0x0D  Set Input Vel             master  0: f32 velocity (rev/s), 4: f32 torque FF (Nm)
0x0E  Set Input Torque          master  0: f32 torque (Nm)
0x0F  Set Limits                master  0: f32 velocity limit (rev/s), 4: f32 current limit (A)
0x14  Get Iq                    axis    0: f32 Iq setpoint (A), 4: f32 Iq measured (A)
0x17  Get Bus Voltage Current   axis    0: f32 bus voltage (V), 4: f32 bus current (A)
0x18  Clear Errors              master  (none)
====  ========================  ======  ===============================================================

"Get" messages are sent cyclically by the axis (heartbeat every 100 ms and encoder estimates every
10 ms by default; Iq when ``axis.config.can.iq_rate_ms`` is set) or on request: a remote (RTR)
frame with the same id. Every decode checks the id range, the length and the values (no NaN),
and raises ``ProtocolError`` naming what was wrong.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, fields
from enum import IntEnum
from typing import ClassVar

from common.errors import MobigraspError

MAX_NODE_ID = 0x3F


class ProtocolError(MobigraspError, ValueError):
    """A frame that is not a valid CAN Simple message: the message says which and why."""


class Cmd(IntEnum):
    HEARTBEAT = 0x01
    ESTOP = 0x02
    SET_AXIS_STATE = 0x07
    GET_ENCODER_ESTIMATES = 0x09
    SET_CONTROLLER_MODE = 0x0B
    SET_INPUT_POS = 0x0C
    SET_INPUT_VEL = 0x0D
    SET_INPUT_TORQUE = 0x0E
    SET_LIMITS = 0x0F
    GET_IQ = 0x14
    GET_BUS_VOLTAGE_CURRENT = 0x17
    CLEAR_ERRORS = 0x18


class AxisState(IntEnum):
    UNDEFINED = 0
    IDLE = 1
    STARTUP_SEQUENCE = 2
    FULL_CALIBRATION_SEQUENCE = 3
    CLOSED_LOOP_CONTROL = 8


class ControlMode(IntEnum):
    VOLTAGE = 0
    TORQUE = 1
    VELOCITY = 2
    POSITION = 3


class InputMode(IntEnum):
    INACTIVE = 0
    PASSTHROUGH = 1
    VEL_RAMP = 2
    POS_FILTER = 3
    TRAP_TRAJ = 5


class AxisError(IntEnum):
    """The axis error bits of firmware 0.5.x that a gripper meets."""

    INVALID_STATE = 0x1
    MOTOR_FAILED = 0x40
    ENCODER_FAILED = 0x100
    CONTROLLER_FAILED = 0x200
    WATCHDOG_TIMER_EXPIRED = 0x800
    ESTOP_REQUESTED = 0x4000
    OVER_TEMP = 0x40000


def axis_error_names(bits: int) -> list[str]:
    names = [e.name.lower() for e in AxisError if bits & e]
    unknown = bits & ~sum(AxisError)
    return names + ([f"0x{unknown:x}"] if unknown else [])


def arbitration_id(node_id: int, cmd: int) -> int:
    if not 0 <= node_id <= MAX_NODE_ID:
        raise ProtocolError(f"node id {node_id} outside 0..{MAX_NODE_ID}")
    if not 0 <= cmd <= 0x1F:
        raise ProtocolError(f"command id {cmd} outside 0..0x1f")
    return node_id << 5 | cmd


def split_id(arbitration: int) -> tuple[int, int]:
    """(node id, command id) of an 11-bit arbitration id."""
    if not 0 <= arbitration <= 0x7FF:
        raise ProtocolError(f"arbitration id 0x{arbitration:x} is not an 11-bit id")
    return arbitration >> 5, arbitration & 0x1F


@dataclass(frozen=True)
class Message:
    """One CAN Simple message; subclasses declare their command and ``struct`` layout."""

    CMD: ClassVar[Cmd]
    LAYOUT: ClassVar[str] = ""  # struct format after "<"; empty: no payload

    def pack(self) -> bytes:
        return struct.pack("<" + self.LAYOUT, *(getattr(self, f.name) for f in fields(self))) if self.LAYOUT else b""

    @classmethod
    def size(cls) -> int:
        return struct.calcsize("<" + cls.LAYOUT) if cls.LAYOUT else 0

    @classmethod
    def unpack(cls, data: bytes) -> Message:
        if len(data) != cls.size():
            raise ProtocolError(f"{cls.__name__} (0x{cls.CMD:02x}) needs {cls.size()} bytes, got {len(data)}")
        values = struct.unpack("<" + cls.LAYOUT, bytes(data)) if cls.LAYOUT else ()
        if any(isinstance(v, float) and not math.isfinite(v) for v in values):
            raise ProtocolError(f"{cls.__name__} (0x{cls.CMD:02x}) carries a non-finite value: {values}")
        return cls(*values)


@dataclass(frozen=True)
class Heartbeat(Message):
    CMD = Cmd.HEARTBEAT
    LAYOUT = "IBBBB"
    axis_error: int
    axis_state: int
    motor_flags: int = 0  # byte 5: bit 0 motor error
    encoder_flags: int = 0  # byte 6: bit 0 encoder error
    controller_flags: int = 0  # byte 7: bit 0 controller error, bit 7 trajectory done

    @classmethod
    def of(cls, axis_error: int, axis_state: int, motor_error: bool = False, encoder_error: bool = False,
           controller_error: bool = False, trajectory_done: bool = False) -> Heartbeat:
        return cls(axis_error, axis_state, int(motor_error), int(encoder_error), int(controller_error) | (0x80 if trajectory_done else 0))

    @property
    def motor_error(self) -> bool:
        return bool(self.motor_flags & 1)

    @property
    def trajectory_done(self) -> bool:
        return bool(self.controller_flags & 0x80)


@dataclass(frozen=True)
class Estop(Message):
    CMD = Cmd.ESTOP


@dataclass(frozen=True)
class SetAxisState(Message):
    CMD = Cmd.SET_AXIS_STATE
    LAYOUT = "I"
    state: int


@dataclass(frozen=True)
class EncoderEstimates(Message):
    CMD = Cmd.GET_ENCODER_ESTIMATES
    LAYOUT = "ff"
    pos_rev: float
    vel_rev_s: float


@dataclass(frozen=True)
class SetControllerMode(Message):
    CMD = Cmd.SET_CONTROLLER_MODE
    LAYOUT = "ii"
    control_mode: int
    input_mode: int


@dataclass(frozen=True)
class SetInputPos(Message):
    """``vel_ff`` and ``torque_ff`` travel as int16 in thousandths: use :meth:`of` with SI values."""

    CMD = Cmd.SET_INPUT_POS
    LAYOUT = "fhh"
    pos_rev: float
    vel_ff_milli: int = 0
    torque_ff_milli: int = 0

    @classmethod
    def of(cls, pos_rev: float, vel_ff_rev_s: float = 0.0, torque_ff_nm: float = 0.0) -> SetInputPos:
        def milli(v: float) -> int:
            return max(-32768, min(32767, round(v * 1000)))
        return cls(pos_rev, milli(vel_ff_rev_s), milli(torque_ff_nm))


@dataclass(frozen=True)
class SetInputVel(Message):
    CMD = Cmd.SET_INPUT_VEL
    LAYOUT = "ff"
    vel_rev_s: float
    torque_ff_nm: float = 0.0


@dataclass(frozen=True)
class SetInputTorque(Message):
    CMD = Cmd.SET_INPUT_TORQUE
    LAYOUT = "f"
    torque_nm: float


@dataclass(frozen=True)
class SetLimits(Message):
    CMD = Cmd.SET_LIMITS
    LAYOUT = "ff"
    vel_limit_rev_s: float
    current_limit_a: float


@dataclass(frozen=True)
class Iq(Message):
    CMD = Cmd.GET_IQ
    LAYOUT = "ff"
    setpoint_a: float
    measured_a: float


@dataclass(frozen=True)
class BusVoltageCurrent(Message):
    CMD = Cmd.GET_BUS_VOLTAGE_CURRENT
    LAYOUT = "ff"
    voltage_v: float
    current_a: float


@dataclass(frozen=True)
class ClearErrors(Message):
    CMD = Cmd.CLEAR_ERRORS


MESSAGES: dict[int, type[Message]] = {cls.CMD: cls for cls in (
    Heartbeat, Estop, SetAxisState, EncoderEstimates, SetControllerMode, SetInputPos, SetInputVel, SetInputTorque, SetLimits, Iq,
    BusVoltageCurrent, ClearErrors)}
FROM_AXIS = (Cmd.HEARTBEAT, Cmd.GET_ENCODER_ESTIMATES, Cmd.GET_IQ, Cmd.GET_BUS_VOLTAGE_CURRENT)
"""What an axis sends (cyclically, or answering a remote frame); the rest the master sends."""


def encode(node_id: int, message: Message) -> tuple[int, bytes]:
    """(arbitration id, payload) of ``message`` for ``node_id``."""
    return arbitration_id(node_id, message.CMD), message.pack()


def decode(arbitration: int, data: bytes) -> tuple[int, Message]:
    """(node id, message) of a data frame; ``ProtocolError`` if it is not a known, well-formed one."""
    node, cmd = split_id(arbitration)
    cls = MESSAGES.get(cmd)
    if cls is None:
        raise ProtocolError(f"command 0x{cmd:02x} (id 0x{arbitration:03x}) is not one this driver speaks")
    return node, cls.unpack(data)
