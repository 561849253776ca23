"""The arm's real servos: Dynamixel X-series (XM430/XM540) on one Protocol 2.0 bus, through
ROBOTIS's ``dynamixel-sdk`` (on a U2D2 or any USB-RS485 adapter: ``dynamixel.port=/dev/ttyUSB0``).

One thread owns the port (the SDK is blocking and not thread-safe). Each cycle, at ``state_hz``,
it sync-writes the newest setpoint's goal positions (if there is one), then sync-reads present
current, velocity and position (addresses 126-135) of every joint; every tenth cycle also the
hardware error status and the bus watchdog field. States reach asyncio through a one-slot queue.

At connect: every id must answer a ping with an X-series model; the operating mode is set to
current-based position control (position control whose current, so torque, is capped by the goal
current: a setpoint's ``effort_limit`` becomes each servo's goal current, else its current
limit), the position limits to the description's joint range (torque off: EEPROM), the
profile to none (ruckig shapes the motion), the goal to where the servo is, the servo's own bus
watchdog to ``watchdog_s``, and the torque on. So no joint moves at connect, and a servo whose
host goes quiet (this process hung, the cable pulled) stops by itself.

Faults (``faults``): a hardware error (overload, overheating, voltage, encoder, shock), the bus
watchdog having tripped, a joint not answering. While any is present ``send`` refuses setpoints
(the arm holds); ``enable()`` (the motion service calls it for a new command) re-arms: the
watchdog field cleared and set again, goals set to the present positions; a servo with a
hardware error (its firmware has already turned its torque off) is rebooted and configured
again. Joint ``i`` is servo ``ids[i]``;
``q = direction * (counts - zero_counts) * 2 pi / 4096``.
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
from typing import Any

from common.robot import ROBOT
from common.runtime.driver import DriverError
from common.schemas import JointSetpoint, JointState
from services.motion.drivers import ArmDriver, clamp_setpoint
from services.motion.drivers.dxl_protocol import XSeries as X

log = logging.getLogger("mobigrasp.motion.dynamixel")
X_SERIES_MODELS = {1020: "XM430-W350", 1030: "XM430-W210", 1120: "XM540-W270", 1130: "XM540-W150", 1060: "XL430-W250"}
RAD_PER_COUNT = 2 * math.pi / X.COUNTS_PER_REV
LOST_AFTER = 5  # failed sync reads in a row: the bus is down
REBOOT_S = 0.3  # a rebooted servo answers again after this


CONFIG_TRIES = 3
"""A configuration read or write whose status packet does not come is sent again this many times in all."""
TORQUE_PER_AMP_NM_A = 1.78
"""An XM430-W350's output torque per ampere of present current (4.1 N*m stall at 2.3 A, 12 V):
``JointState.effort`` in N*m, as the contact sensing reads it (near enough linear; what it
compares is a change)."""

class DynamixelArm(ArmDriver):
    def __init__(self, bus: Any = None, settings: Any = None, *, port: str | None = None, baudrate: int | None = None,
                 ids: tuple[int, ...] | None = None, zero_counts: tuple[int, ...] | None = None, directions: tuple[int, ...] | None = None,
                 torque_per_amp_nm_a: tuple[float, ...] | None = None, state_hz: float = 100.0, watchdog_s: float = 0.1) -> None:
        super().__init__()
        n = len(ROBOT.joints)
        self.port = port or "/dev/ttyUSB0"
        self.baudrate = baudrate or 1_000_000
        self.ids = tuple(ids) if ids else tuple(range(1, n + 1))
        self.zero_counts = tuple(zero_counts) if zero_counts else (X.CENTER,) * n
        self.directions = tuple(directions) if directions else (1,) * n
        self.torque_per_amp = tuple(torque_per_amp_nm_a) if torque_per_amp_nm_a else (TORQUE_PER_AMP_NM_A,) * n
        for name, values in (("ids", self.ids), ("zero_counts", self.zero_counts), ("directions", self.directions),
                             ("torque_per_amp_nm_a", self.torque_per_amp)):
            if len(values) != n:
                raise DriverError(f"dynamixel arm: {name} needs {n} values (joint0..joint{n - 1}), got {len(values)}")
        if any(d not in (1, -1) for d in self.directions):
            raise DriverError(f"dynamixel arm: directions must be 1 or -1, got {self.directions}")
        if len(set(self.ids)) != n or not all(0 <= i <= 252 for i in self.ids):
            raise DriverError(f"dynamixel arm: ids must be {n} distinct values in 0..252, got {self.ids}")
        for i, joint in enumerate(ROBOT.joints):  # position mode is one turn: the joint's range must fit in it
            lo, hi = sorted((self.to_counts_one(i, joint.lower_rad), self.to_counts_one(i, joint.upper_rad)))
            if lo < 0 or hi > X.COUNTS_PER_REV - 1:
                raise DriverError(f"dynamixel arm: {joint.name}'s range maps to servo counts {lo}..{hi}, outside 0..4095: "
                                  f"its zero ({self.zero_counts[i]}) must leave room on both sides")
        self.period_s = 1.0 / state_hz
        self.watchdog_units = max(1, min(127, round(watchdog_s / X.WATCHDOG_UNIT_S)))
        self.faults: tuple[str, ...] = ()
        self.comm_errors = 0
        self.models: dict[int, str] = {}
        self._lock = threading.Lock()
        self._pending: list[int] | None = None
        self.current_limit: dict[int, int] = {}  # each servo's CURRENT_LIMIT (counts), read at connect
        self._goal_currents: tuple[int, ...] | None = None  # what the next cycle writes, when it changed
        self._sent_currents: tuple[int, ...] | None = None
        self._rearm = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._queue: asyncio.Queue[JointState] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._sdk: Any = None

    # ------------------------------------------------------------------------ conversions
    def to_counts(self, q) -> list[int]:
        return [self.to_counts_one(i, v) for i, v in enumerate(q)]

    def to_counts_one(self, i: int, q: float) -> int:
        return int(round(self.zero_counts[i] + self.directions[i] * q / RAD_PER_COUNT))

    def to_rad(self, counts) -> list[float]:
        return [d * (c - z) * RAD_PER_COUNT for c, z, d in zip(counts, self.zero_counts, self.directions)]

    # ------------------------------------------------------------------------ lifecycle
    async def connect(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._queue = asyncio.Queue(maxsize=1)
        await asyncio.to_thread(self._open)
        self._stop.clear()
        self._thread = threading.Thread(target=self._io, name="dynamixel-bus", daemon=True)
        self._thread.start()
        await super().connect()

    async def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            await asyncio.to_thread(self._thread.join, 2.0)
        if self._sdk is not None:
            self._sdk[0].closePort()  # the torque stays on: the servos hold where they are
            self._sdk = None
        await super().close()

    def _open(self) -> None:
        import dynamixel_sdk as dxl

        port, packet = dxl.PortHandler(self.port), dxl.PacketHandler(2.0)
        try:
            opened = port.openPort()
        except Exception as exc:  # noqa: BLE001 - pyserial's SerialException, OSError: all mean the same here
            raise DriverError(f"dynamixel arm: cannot open {self.port}: {exc}") from exc
        if not opened or not port.setBaudRate(self.baudrate):
            raise DriverError(f"dynamixel arm: cannot open {self.port} at {self.baudrate} baud")
        self._sdk = (port, packet, dxl)
        try:
            for joint, dxl_id in zip(ROBOT.joints, self.ids):
                model, result, error = packet.ping(port, dxl_id)
                if result != dxl.COMM_SUCCESS:
                    raise DriverError(f"dynamixel arm: {joint.name} (id {dxl_id}) does not answer on {self.port}: "
                                      f"{packet.getTxRxResult(result)}")
                if model not in X_SERIES_MODELS:
                    raise DriverError(f"dynamixel arm: {joint.name} (id {dxl_id}) is model {model}, not an X-series servo")
                self.models[dxl_id] = X_SERIES_MODELS[model]
                self._configure(joint, dxl_id)
        except BaseException:
            port.closePort()
            self._sdk = None
            raise

    def _write(self, dxl_id: int, field, value: int, what: str) -> None:
        port, packet, dxl = self._sdk
        call = {1: packet.write1ByteTxRx, 2: packet.write2ByteTxRx, 4: packet.write4ByteTxRx}[field.size]
        for _ in range(CONFIG_TRIES):  # a status packet lost on the wire (noise, a busy host) is tried again
            result, error = call(port, dxl_id, field.address, value & ((1 << (8 * field.size)) - 1))
            if result == dxl.COMM_SUCCESS:
                break
        if result != dxl.COMM_SUCCESS or error & 0x7F:
            why = packet.getTxRxResult(result) if result != dxl.COMM_SUCCESS else packet.getRxPacketError(error)
            raise DriverError(f"dynamixel arm: id {dxl_id}: setting {what} failed: {why}")

    def _read(self, dxl_id: int, field) -> int:
        port, packet, dxl = self._sdk
        call = {1: packet.read1ByteTxRx, 2: packet.read2ByteTxRx, 4: packet.read4ByteTxRx}[field.size]
        for _ in range(CONFIG_TRIES):
            value, result, error = call(port, dxl_id, field.address)
            if result == dxl.COMM_SUCCESS:
                break
        if result != dxl.COMM_SUCCESS:
            raise DriverError(f"dynamixel arm: id {dxl_id}: reading address {field.address} failed: {packet.getTxRxResult(result)}")
        return value

    def _configure(self, joint, dxl_id: int) -> None:
        self._write(dxl_id, X.TORQUE_ENABLE, 0, "torque off (to configure)")
        self._write(dxl_id, X.OPERATING_MODE, X.CURRENT_POSITION_MODE, "current-based position control mode")
        self.current_limit[dxl_id] = self._read(dxl_id, X.CURRENT_LIMIT)
        i = self.ids.index(dxl_id)
        lo, hi = sorted((self.to_counts_one(i, joint.lower_rad), self.to_counts_one(i, joint.upper_rad)))
        self._write(dxl_id, X.MIN_POSITION_LIMIT, lo, f"the minimum position ({joint.lower_rad:.3f} rad)")
        self._write(dxl_id, X.MAX_POSITION_LIMIT, hi, f"the maximum position ({joint.upper_rad:.3f} rad)")
        self._arm_servo(dxl_id)
        self._write(dxl_id, X.TORQUE_ENABLE, 1, "torque on")

    def _arm_servo(self, dxl_id: int) -> None:
        """The watchdog cleared and set, no profile, the goal where the servo is (no jump)."""
        self._write(dxl_id, X.BUS_WATCHDOG, 0, "the bus watchdog (clear)")
        self._write(dxl_id, X.PROFILE_VELOCITY, 0, "no profile velocity")
        self._write(dxl_id, X.PROFILE_ACCELERATION, 0, "no profile acceleration")
        here = self._read(dxl_id, X.PRESENT_POSITION)
        self._write(dxl_id, X.GOAL_POSITION, here, "the goal to the present position")
        self._write(dxl_id, X.BUS_WATCHDOG, self.watchdog_units, f"the bus watchdog ({self.watchdog_units * 20} ms)")

    # ------------------------------------------------------------------------ commands
    def send(self, setpoint: JointSetpoint) -> JointSetpoint:
        self._require()
        if self.faults:
            raise DriverError(f"dynamixel arm: {', '.join(self.faults)}: setpoint refused (the arm holds; a new command re-arms)")
        applied = clamp_setpoint(setpoint)
        currents = self.goal_currents(applied.effort_limit)
        with self._lock:
            self._pending = self.to_counts(applied.position)
            self._goal_currents = currents
        return applied

    def goal_currents(self, effort_limit: tuple[float, ...]) -> tuple[int, ...]:
        """Each servo's goal current (counts) for a setpoint's torque caps: the cap over the torque
        constant, never above the servo's current limit; no caps: the current limits."""
        limits = [self.current_limit.get(i, 0) for i in self.ids]
        if not effort_limit:
            return tuple(limits)
        return tuple(min(limit, max(1, round(abs(torque) / k / X.CURRENT_UNIT_A)))
                     for limit, torque, k in zip(limits, effort_limit, self.torque_per_amp))

    def enable(self) -> None:
        """Re-arm after a fault (done by the bus thread before its next cycle)."""
        with self._lock:
            self._rearm = True
            self._pending = None

    async def read_state(self, timeout_s: float) -> JointState:
        self._require()
        assert self._queue is not None
        async with asyncio.timeout(timeout_s):
            return await self._queue.get()

    # ------------------------------------------------------------------------ the bus thread
    def _io(self) -> None:
        port, packet, dxl = self._sdk
        state = dxl.GroupSyncRead(port, packet, X.STATE_ADDRESS, X.STATE_LENGTH)
        health = dxl.GroupSyncRead(port, packet, X.HARDWARE_ERROR_STATUS.address, X.BUS_WATCHDOG.address - X.HARDWARE_ERROR_STATUS.address + 1)
        goals = dxl.GroupSyncWrite(port, packet, X.GOAL_POSITION.address, X.GOAL_POSITION.size)
        caps = dxl.GroupSyncWrite(port, packet, X.GOAL_CURRENT.address, X.GOAL_CURRENT.size)
        for dxl_id in self.ids:
            state.addParam(dxl_id)
            health.addParam(dxl_id)
        failures, cycle, next_t = 0, 0, time.monotonic()
        while not self._stop.is_set():
            with self._lock:
                pending, self._pending = self._pending, None
                currents = self._goal_currents
                rearm, self._rearm = self._rearm, False
            try:
                if rearm:
                    self._recover()
                if pending is not None and not self.faults and currents is not None and currents != self._sent_currents:
                    caps.clearParam()  # the caps before the goal they are for
                    for dxl_id, counts in zip(self.ids, currents):
                        caps.addParam(dxl_id, int(counts).to_bytes(2, "little"))
                    if caps.txPacket() == dxl.COMM_SUCCESS:
                        self._sent_currents = currents
                    else:
                        self.comm_errors += 1
                if pending is not None and not self.faults:
                    goals.clearParam()
                    for dxl_id, counts in zip(self.ids, pending):
                        goals.addParam(dxl_id, int(counts).to_bytes(4, "little", signed=True))
                    if goals.txPacket() != dxl.COMM_SUCCESS:
                        self.comm_errors += 1
                result = state.txRxPacket()
                if result == dxl.COMM_SUCCESS:
                    failures = 0
                    if "no_answer" in self.faults:
                        log.info("dynamixel arm: the servos answer again on %s", self.port)
                        self._set_fault("no_answer", False)
                    self._publish(state)
                else:
                    failures += 1
                    self.comm_errors += 1
                    if failures == LOST_AFTER:
                        log.error("dynamixel arm: %d sync reads failed in a row on %s (%s)", failures, self.port, packet.getTxRxResult(result))
                    self._set_fault("no_answer", failures >= LOST_AFTER)
                if cycle % 10 == 0 and failures == 0:
                    self._check_health(health)
            except DriverError as exc:
                log.error("%s", exc)
            except Exception:  # noqa: BLE001 - the bus thread must survive a bad moment (a replugged adapter)
                self.comm_errors += 1
                log.exception("dynamixel arm: bus cycle failed")
            cycle += 1
            next_t += self.period_s
            delay = next_t - time.monotonic()
            if delay < -self.period_s:  # fell behind (a slow bus): no burst to catch up
                next_t = time.monotonic()
            self._stop.wait(max(0.0, delay))

    def _publish(self, group) -> None:
        counts, velocity, current = [], [], []
        for dxl_id in self.ids:
            counts.append(_signed(group.getData(dxl_id, X.PRESENT_POSITION.address, 4), 32))
            velocity.append(_signed(group.getData(dxl_id, X.PRESENT_VELOCITY.address, 4), 32) * X.VELOCITY_UNIT_RPM * 2 * math.pi / 60)
            current.append(_signed(group.getData(dxl_id, X.PRESENT_CURRENT.address, 2), 16) * X.CURRENT_UNIT_A)
        msg = JointState(stamp_ns=time.time_ns(), names=ROBOT.arm_joint_names, position=tuple(self.to_rad(counts)),
                         velocity=tuple(d * v for d, v in zip(self.directions, velocity)),
                         effort=tuple(d * c * k for d, c, k in zip(self.directions, current, self.torque_per_amp)))  # N*m from the current
        assert self._loop is not None
        self._loop.call_soon_threadsafe(self._deliver, msg)

    def _deliver(self, msg: JointState) -> None:
        assert self._queue is not None
        if self._queue.full():
            self._queue.get_nowait()
        self._queue.put_nowait(msg)

    def _check_health(self, group) -> None:
        if group.txRxPacket() != self._sdk[2].COMM_SUCCESS:
            self.comm_errors += 1
            return
        faults = set(f for f in self.faults if f == "no_answer")
        for joint, dxl_id in zip(ROBOT.joints, self.ids):
            bits = group.getData(dxl_id, X.HARDWARE_ERROR_STATUS.address, 1)
            for bit, name in X.HW_NAMES.items():
                if bits & bit:
                    faults.add(f"{joint.name}_{name}")
            if group.getData(dxl_id, X.BUS_WATCHDOG.address, 1) == 0xFF:
                faults.add(f"{joint.name}_bus_watchdog")
        self._update_faults(tuple(sorted(faults)))

    def _set_fault(self, name: str, present: bool) -> None:
        faults = set(self.faults)
        (faults.add if present else faults.discard)(name)
        self._update_faults(tuple(sorted(faults)))

    def _update_faults(self, faults: tuple[str, ...]) -> None:
        if faults != self.faults:
            (log.error if faults else log.info)("dynamixel arm faults: %s", ", ".join(faults) or "none")
        self.faults = faults

    def _recover(self) -> None:
        """Watchdogs off (so that none trips meanwhile), the servos with a hardware error
        rebooted (it latches until then) and configured again, then every servo armed."""
        port, packet, dxl = self._sdk
        for dxl_id in self.ids:
            self._write(dxl_id, X.BUS_WATCHDOG, 0, "the bus watchdog (clear)")
        broken = [(joint, dxl_id) for joint, dxl_id in zip(ROBOT.joints, self.ids)
                  if any(f.startswith(joint.name + "_") and not f.endswith("_bus_watchdog") for f in self.faults)]
        for joint, dxl_id in broken:
            packet.reboot(port, dxl_id)
        if broken:
            time.sleep(REBOOT_S)
        for joint, dxl_id in broken:
            self._configure(joint, dxl_id)
        for dxl_id in self.ids:
            self._arm_servo(dxl_id)
        self._update_faults(tuple(f for f in self.faults if f == "no_answer"))


def _signed(value: int, bits: int) -> int:
    return value - (1 << bits) if value >= 1 << (bits - 1) else value
