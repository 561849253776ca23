"""Dynamixel Protocol 2.0, as ROBOTIS documents it, and the X-series control table the arm uses.

Packets: header ``FF FF FD 00``, id, length (2 bytes, little-endian: instruction or status byte,
parameters and CRC), instruction, parameters, CRC-16 (polynomial 0x8005, initial 0, not
reflected; little-endian) over everything before it. Inside the payload ``FF FF FD`` is sent as
``FF FF FD FD`` (byte stuffing); the length counts the stuffed bytes. A status packet's
instruction is ``0x55``, followed by the error byte (bit 7: a hardware alert; the rest: the
result, ``ERR_*``).

This module is what the emulator speaks; the driver itself goes through ROBOTIS's SDK, so the two
sides of the byte-level tests are written independently.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from common.errors import MobigraspError

HEADER = b"\xff\xff\xfd\x00"
BROADCAST_ID = 0xFE
STATUS = 0x55

PING, READ, WRITE, REBOOT, SYNC_READ, SYNC_WRITE = 0x01, 0x02, 0x03, 0x08, 0x82, 0x83
ERR_RESULT_FAIL, ERR_INSTRUCTION, ERR_CRC, ERR_DATA_RANGE, ERR_DATA_LENGTH, ERR_DATA_LIMIT, ERR_ACCESS = 1, 2, 3, 4, 5, 6, 7
ALERT = 0x80


@dataclass(frozen=True)
class Field:
    address: int
    size: int
    writable: bool = True


class XSeries:
    """The X-series (XM430/XM540, firmware 2.x) control-table fields the arm driver uses."""

    MODEL_NUMBER = Field(0, 2, False)
    FIRMWARE_VERSION = Field(6, 1, False)
    ID = Field(7, 1)
    BAUD_RATE = Field(8, 1)
    RETURN_DELAY_TIME = Field(9, 1)
    OPERATING_MODE = Field(11, 1)  # 3: position control; 5: current-based position control
    CURRENT_LIMIT = Field(38, 2)  # the most goal current may be (EEPROM), x CURRENT_UNIT_A
    MAX_POSITION_LIMIT = Field(48, 4)
    MIN_POSITION_LIMIT = Field(52, 4)
    TORQUE_ENABLE = Field(64, 1)
    HARDWARE_ERROR_STATUS = Field(70, 1, False)
    BUS_WATCHDOG = Field(98, 1)  # x 20 ms; 0: off; the servo sets -1 (255) when it trips
    GOAL_CURRENT = Field(102, 2)  # current-based position mode: the position loop's current cap
    GOAL_POSITION = Field(116, 4)
    PROFILE_ACCELERATION = Field(108, 4)
    PROFILE_VELOCITY = Field(112, 4)
    MOVING = Field(122, 1, False)
    PRESENT_CURRENT = Field(126, 2, False)
    PRESENT_VELOCITY = Field(128, 4, False)
    PRESENT_POSITION = Field(132, 4, False)
    PRESENT_INPUT_VOLTAGE = Field(144, 2, False)
    PRESENT_TEMPERATURE = Field(146, 1, False)

    # torque-off-only (EEPROM) area: writing it with the torque on is an access error
    EEPROM_END = 64
    TABLE_SIZE = 256
    POSITION_MODE = 3
    CURRENT_POSITION_MODE = 5
    COUNTS_PER_REV = 4096
    CENTER = 2048
    VELOCITY_UNIT_RPM = 0.229
    CURRENT_UNIT_A = 0.00269
    WATCHDOG_UNIT_S = 0.020
    # Hardware Error Status bits
    HW_INPUT_VOLTAGE, HW_OVERHEATING, HW_ENCODER, HW_ELECTRICAL_SHOCK, HW_OVERLOAD = 0x01, 0x04, 0x08, 0x10, 0x20
    HW_NAMES = {0x01: "input_voltage", 0x04: "overheating", 0x08: "motor_encoder", 0x10: "electrical_shock", 0x20: "overload"}

    # the status block the driver reads each cycle: current, velocity, position (126..135)
    STATE_ADDRESS = 126
    STATE_LENGTH = 10


MODEL_XM430_W350 = 1020


class PacketError(MobigraspError, ValueError):
    """Bytes that are not a valid Protocol 2.0 packet; the message says what is wrong."""


def crc16(data: bytes) -> int:
    crc = 0
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
    return crc


def stuff(payload: bytes) -> bytes:
    return payload.replace(b"\xff\xff\xfd", b"\xff\xff\xfd\xfd")


def unstuff(payload: bytes) -> bytes:
    return payload.replace(b"\xff\xff\xfd\xfd", b"\xff\xff\xfd")


def packet(dxl_id: int, instruction: int, params: bytes = b"") -> bytes:
    """A whole packet: header, id, length, instruction, stuffed parameters, CRC."""
    body = stuff(params)
    head = HEADER + bytes([dxl_id]) + struct.pack("<H", len(body) + 3) + bytes([instruction])
    frame = head + body
    return frame + struct.pack("<H", crc16(frame))


def status(dxl_id: int, error: int = 0, params: bytes = b"") -> bytes:
    return packet(dxl_id, STATUS, bytes([error]) + params)


def split(buffer: bytearray) -> tuple[int, int, bytes] | None:
    """Take one packet from the front of ``buffer`` (bytes before a header are dropped):
    (id, instruction, parameters), or None while it is incomplete. Raises PacketError on a bad
    CRC or length, after dropping that packet's bytes."""
    start = buffer.find(HEADER)
    if start < 0:
        del buffer[: max(0, len(buffer) - 3)]  # keep a possible partial header
        return None
    del buffer[:start]
    if len(buffer) < 7:
        return None
    length = struct.unpack_from("<H", buffer, 5)[0]
    if length < 3:
        del buffer[:4]
        raise PacketError(f"length {length} is shorter than instruction + CRC")
    total = 7 + length
    if len(buffer) < total:
        return None
    frame = bytes(buffer[:total])
    del buffer[:total]
    if crc16(frame[:-2]) != struct.unpack_from("<H", frame, total - 2)[0]:
        raise PacketError(f"CRC mismatch in a packet for id {frame[4]}")
    return frame[4], frame[7], unstuff(frame[8:-2])
