"""An emulated chain of Dynamixel X-series servos (Protocol 2.0) on a pseudo-terminal, for tests:
the ``dynamixel`` arm driver opens ``emulator.port`` exactly as it opens ``/dev/ttyUSB0`` on the
robot, through ROBOTIS's SDK and pyserial, so every byte between them is the real protocol.

What it models of the firmware: PING, READ, WRITE, SYNC_READ, SYNC_WRITE and REBOOT (status
packets in id order for a sync read; none for a sync write or a broadcast); the control table
fields in ``XSeries`` (EEPROM fields writable only with the torque off, read-only ones refused);
position control: with the torque on the present position moves towards the goal at up to
``speed_rad_s`` (goals clamped to the position limits); the bus watchdog: no packet for the
servo within ``BUS_WATCHDOG x 20 ms`` stops it where it is and sets the field to -1, after which
goal writes are refused until the field is written 0. Fault injection: ``silent`` (the bus
unplugged: nothing answers), ``hardware_error(id, bits)`` (an alert in every status, the torque
off), ``corrupt_next`` (the next status packet goes out with a bad CRC), ``stuck(id)`` (the
motor does not move).
"""

from __future__ import annotations

import math
import os
import select
import struct
import threading
import time
import tty

from services.motion.drivers import dxl_protocol as p
from services.motion.drivers.dxl_protocol import XSeries as X

RAD_PER_COUNT = 2 * math.pi / X.COUNTS_PER_REV
XM430_CURRENT_LIMIT = 1193  # the factory current limit, x CURRENT_UNIT_A (3.2 A)
READ_ONLY = tuple(f for f in vars(X).values() if isinstance(f, p.Field) and not f.writable)


class EmulatedServo:
    def __init__(self, dxl_id: int, model: int = p.MODEL_XM430_W350) -> None:
        self.id = dxl_id
        self.table = bytearray(X.TABLE_SIZE)
        self._put(X.MODEL_NUMBER, model)
        self._put(X.FIRMWARE_VERSION, 46)
        self._put(X.ID, dxl_id)
        self._put(X.BAUD_RATE, 3)  # 1 Mbps
        self._put(X.RETURN_DELAY_TIME, 0)
        self._put(X.OPERATING_MODE, X.POSITION_MODE)
        self._put(X.CURRENT_LIMIT, XM430_CURRENT_LIMIT)
        self._put(X.GOAL_CURRENT, XM430_CURRENT_LIMIT)
        self.load_a = 0.0
        """The current holding the goal would take beyond the servo's own (an outside force on the
        joint, set by a test): past the goal current, in current-based position mode, it stalls."""
        self._put(X.MAX_POSITION_LIMIT, X.COUNTS_PER_REV - 1)
        self._put(X.MIN_POSITION_LIMIT, 0)
        self._put(X.PRESENT_INPUT_VOLTAGE, 120)
        self._put(X.PRESENT_TEMPERATURE, 36)
        self.position = float(X.CENTER)  # counts, continuous
        self._put(X.PRESENT_POSITION, X.CENTER)
        self._put(X.GOAL_POSITION, X.CENTER)
        self.last_rx = time.monotonic()
        self.stuck = False

    def _put(self, field: p.Field, value: int) -> None:
        self.table[field.address: field.address + field.size] = int(value).to_bytes(field.size, "little", signed=value < 0)

    def get(self, field: p.Field, signed: bool = False) -> int:
        return int.from_bytes(self.table[field.address: field.address + field.size], "little", signed=signed)

    @property
    def torque(self) -> bool:
        return bool(self.table[X.TORQUE_ENABLE.address])

    def write(self, address: int, data: bytes) -> int:
        """Apply a WRITE; the error byte's result (0: done)."""
        end = address + len(data)
        if address < 0 or end > X.TABLE_SIZE:
            return p.ERR_DATA_RANGE
        if any(f.address < end and address < f.address + f.size for f in READ_ONLY):
            return p.ERR_ACCESS
        if address < X.EEPROM_END and self.torque and not (address == X.TORQUE_ENABLE.address):
            return p.ERR_ACCESS  # EEPROM with the torque on
        tripped = self.table[X.BUS_WATCHDOG.address] == 0xFF
        goal = X.GOAL_POSITION
        if tripped and address < goal.address + goal.size and goal.address < end:
            return p.ERR_DATA_RANGE  # the watchdog tripped: no new goal until the field is cleared
        if self.get(X.HARDWARE_ERROR_STATUS) and address == X.TORQUE_ENABLE.address and data[:1] != b"\x00":
            return p.ERR_RESULT_FAIL  # an alert latches the torque off until a reboot
        if address == X.BUS_WATCHDOG.address and tripped and data[:1] not in (b"\x00",):
            return p.ERR_DATA_RANGE
        self.table[address:end] = data
        cap = X.GOAL_CURRENT
        if address < cap.address + cap.size and cap.address < end:  # the firmware keeps it within the current limit
            self._put(cap, min(self.get(cap), self.get(X.CURRENT_LIMIT)))
        if address <= goal.address < end or address < goal.address + goal.size <= end:
            lo, hi = self.get(X.MIN_POSITION_LIMIT), self.get(X.MAX_POSITION_LIMIT)
            self._put(goal, min(max(self.get(goal, signed=True), lo), hi))
        return 0

    def step(self, dt: float, speed_counts_s: float) -> None:
        watchdog = self.table[X.BUS_WATCHDOG.address]
        if watchdog not in (0, 0xFF) and time.monotonic() - self.last_rx > watchdog * X.WATCHDOG_UNIT_S:
            self.table[X.BUS_WATCHDOG.address] = 0xFF  # tripped: stop where it is
            self._put(X.GOAL_POSITION, int(round(self.position)))
        velocity = 0.0
        cap_a = self.get(X.GOAL_CURRENT) * X.CURRENT_UNIT_A if self.get(X.OPERATING_MODE) == X.CURRENT_POSITION_MODE else math.inf
        stalled = self.load_a > cap_a  # the position loop cannot push through what holds it
        if self.torque and not self.stuck and not stalled:
            error = self.get(X.GOAL_POSITION, signed=True) - self.position
            move = max(-speed_counts_s * dt, min(error, speed_counts_s * dt))
            self.position += move
            velocity = move / dt if dt > 0 else 0.0
        self._put(X.PRESENT_POSITION, int(round(self.position)))
        self._put(X.PRESENT_VELOCITY, int(round(velocity * 60.0 / X.COUNTS_PER_REV / X.VELOCITY_UNIT_RPM)))
        current = min(0.12 + self.load_a + 0.02 * abs(velocity) / max(speed_counts_s, 1.0), cap_a)
        self._put(X.PRESENT_CURRENT, int(round(current / X.CURRENT_UNIT_A)))
        self._put(X.MOVING, int(abs(velocity) > 1.0))


class DynamixelEmulator:
    def __init__(self, ids=(1, 2, 3, 4, 5), speed_rad_s: float = 4.0, period_s: float = 0.002) -> None:
        self.servos = {i: EmulatedServo(i) for i in ids}
        self.speed_counts_s = speed_rad_s / RAD_PER_COUNT
        self.period_s = period_s
        self.silent = False
        self.corrupt_next = False
        self.packets = 0
        self.bad_packets = 0
        self._master, slave = os.openpty()
        tty.setraw(slave)
        self.port = os.ttyname(slave)
        self._slave = slave
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="dxl-emulator", daemon=True)

    def start(self) -> DynamixelEmulator:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        os.close(self._master)
        os.close(self._slave)

    def __enter__(self) -> DynamixelEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------- fault injection
    def hardware_error(self, dxl_id: int, bits: int) -> None:
        servo = self.servos[dxl_id]
        servo.table[X.HARDWARE_ERROR_STATUS.address] = bits
        servo.table[X.TORQUE_ENABLE.address] = 0

    def stuck(self, dxl_id: int, stuck: bool = True) -> None:
        self.servos[dxl_id].stuck = stuck

    # ------------------------------------------------------------------------ the bus
    def _run(self) -> None:
        buffer = bytearray()
        last = time.monotonic()
        while not self._stop.is_set():
            ready, _, _ = select.select([self._master], [], [], self.period_s)
            if ready:
                try:
                    chunk = os.read(self._master, 4096)
                except OSError:
                    return
                if not self.silent:
                    buffer += chunk
            now = time.monotonic()
            for servo in self.servos.values():
                servo.step(now - last, self.speed_counts_s)
            last = now
            while True:
                try:
                    parsed = p.split(buffer)
                except p.PacketError:
                    self.bad_packets += 1
                    continue
                if parsed is None:
                    break
                self.packets += 1
                self._handle(*parsed)

    def _send(self, data: bytes) -> None:
        if self.corrupt_next:
            self.corrupt_next = False
            data = data[:-1] + bytes([data[-1] ^ 0xFF])
        os.write(self._master, data)

    def _reply(self, servo: EmulatedServo, error: int = 0, params: bytes = b"") -> None:
        alert = p.ALERT if servo.get(X.HARDWARE_ERROR_STATUS) else 0
        self._send(p.status(servo.id, error | alert, params))

    def _handle(self, dxl_id: int, instruction: int, params: bytes) -> None:
        now = time.monotonic()
        targets = list(self.servos.values()) if dxl_id == p.BROADCAST_ID else [self.servos[dxl_id]] if dxl_id in self.servos else []
        if instruction == p.SYNC_WRITE:
            address, length = struct.unpack_from("<HH", params)
            for k in range(4, len(params) - length + 1, length + 1):
                servo = self.servos.get(params[k])
                if servo is not None:
                    servo.last_rx = now
                    servo.write(address, params[k + 1: k + 1 + length])
            return
        if instruction == p.SYNC_READ:
            address, length = struct.unpack_from("<HH", params)
            for i in params[4:]:
                servo = self.servos.get(i)
                if servo is not None:
                    servo.last_rx = now
                    self._reply(servo, 0, bytes(servo.table[address: address + length]))
            return
        for servo in targets:
            servo.last_rx = now
            reply = dxl_id != p.BROADCAST_ID or instruction == p.PING
            if instruction == p.PING:
                self._reply(servo, 0, struct.pack("<HB", servo.get(X.MODEL_NUMBER), servo.get(X.FIRMWARE_VERSION)))
            elif instruction == p.READ:
                address, length = struct.unpack_from("<HH", params)
                if address + length > X.TABLE_SIZE:
                    self._reply(servo, p.ERR_DATA_RANGE)
                else:
                    self._reply(servo, 0, bytes(servo.table[address: address + length]))
            elif instruction == p.WRITE:
                error = servo.write(struct.unpack_from("<H", params)[0], params[2:])
                if reply:
                    self._reply(servo, error)
            elif instruction == p.REBOOT:
                servo.table[X.HARDWARE_ERROR_STATUS.address] = 0
                servo.table[X.TORQUE_ENABLE.address] = 0
                servo.table[X.BUS_WATCHDOG.address] = 0
                if reply:
                    self._reply(servo)
            elif reply:
                self._reply(servo, p.ERR_INSTRUCTION)
