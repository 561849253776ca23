"""The real arm driver (Dynamixel X-series, Protocol 2.0 through ROBOTIS's SDK and pyserial)
against the byte-level servo emulator on a pseudo-terminal: our codec against the documented
bytes and the SDK's own CRC; configuration at connect (no joint moves), setpoints in counts,
clamped to the joint range; the servos' bus watchdog when the host goes quiet, hardware errors,
an unplugged bus and corrupted replies, each a fault that refuses setpoints until a new command
re-arms; clear errors at connect."""

from __future__ import annotations

import asyncio
import math
import struct
import threading

import numpy as np
import pytest

from common.robot import ROBOT
from common.runtime.driver import DriverError
from common.schemas import JointSetpoint
from services.motion.drivers import dxl_protocol as p
from services.motion.drivers.dxl_protocol import XSeries as X
from services.motion.drivers.dynamixel import RAD_PER_COUNT, TORQUE_PER_AMP_NM_A, DynamixelArm
from services.motion.emulator import XM430_CURRENT_LIMIT, DynamixelEmulator

ZERO = (2048, 2000, 2100, 2048, 2048)
DIRECTIONS = (1, -1, 1, 1, -1)


def test_codec_matches_the_documented_bytes_and_the_sdks_crc():
    # the e-manual's ping example (id 1) and its CRC, written out by hand
    assert p.packet(1, p.PING) == bytes.fromhex("FFFFFD0001030001194E")
    assert p.crc16(bytes.fromhex("FFFFFD00010300 01".replace(" ", ""))) == 0x4E19
    from dynamixel_sdk.protocol2_packet_handler import Protocol2PacketHandler

    sdk = Protocol2PacketHandler()
    rng = np.random.default_rng(0)
    for n in (1, 7, 64, 300):
        data = bytes(rng.integers(0, 256, n, dtype=np.uint8))
        assert p.crc16(data) == sdk.updateCRC(0, list(data), len(data))
    stuffed = p.packet(2, p.WRITE, bytes.fromhex("7400FFFFFD00"))  # a goal whose bytes look like a header
    assert b"\xff\xff\xfd\xfd" in stuffed[4:]
    assert p.split(bytearray(b"\x00\x13" + stuffed)) == (2, p.WRITE, bytes.fromhex("7400FFFFFD00"))
    with pytest.raises(p.PacketError, match="CRC"):
        p.split(bytearray(stuffed[:-1] + bytes([stuffed[-1] ^ 1])))


def _setpoint(q, seq: int = 1) -> JointSetpoint:
    return JointSetpoint(stamp_ns=1, sequence=seq, names=ROBOT.arm_joint_names, position=tuple(q))


async def _until(read, predicate, timeout_s: float = 3.0):
    async with asyncio.timeout(timeout_s):
        while True:
            state = await read()
            if predicate(state):
                return state


@pytest.fixture
def emulator():
    emu = DynamixelEmulator()
    for i, servo in emu.servos.items():  # the arm as it was left: near each joint's zero
        servo.position = float(ZERO[i - 1] + 40)
    with emu:
        yield emu


@pytest.fixture
async def arm(emulator):
    driver = DynamixelArm(port=emulator.port, zero_counts=ZERO, directions=DIRECTIONS, watchdog_s=0.1)
    await driver.connect()
    try:
        yield driver
    finally:
        await driver.close()


async def test_connect_configures_without_moving_and_setpoints_arrive_in_counts(emulator, arm):
    assert set(arm.models.values()) == {"XM430-W350"}
    for k, (joint, servo) in enumerate(zip(ROBOT.joints, emulator.servos.values())):
        assert servo.get(X.OPERATING_MODE) == X.CURRENT_POSITION_MODE and servo.torque
        assert servo.get(X.BUS_WATCHDOG) == 5  # 100 ms
        assert servo.get(X.GOAL_POSITION) == ZERO[k] + 40  # the goal where it stood: no jump
        limits = sorted(ZERO[k] + DIRECTIONS[k] * q / RAD_PER_COUNT for q in (joint.lower_rad, joint.upper_rad))
        assert servo.get(X.MIN_POSITION_LIMIT) == round(limits[0]) and servo.get(X.MAX_POSITION_LIMIT) == round(limits[1])
    first = await arm.read_state(1.0)
    assert np.allclose(first.position, [d * 40 * RAD_PER_COUNT for d in DIRECTIONS], atol=1e-9)

    q = (0.3, 0.5, -0.4, 1.0, -0.6)
    applied = arm.send(_setpoint(q))
    assert not applied.clamped
    state = await _until(lambda: arm.read_state(1.0), lambda s: np.abs(np.array(s.position) - q).max() < 2 * RAD_PER_COUNT)
    for k, servo in enumerate(emulator.servos.values()):
        assert servo.get(X.GOAL_POSITION) == round(ZERO[k] + DIRECTIONS[k] * q[k] / RAD_PER_COUNT)
    # effort in N*m: the present current (the emulator's 0.12 A at rest, a little more moving) times the torque constant
    assert len(state.effort) == 5
    assert np.all((np.abs(state.effort) >= 0.11 * TORQUE_PER_AMP_NM_A) & (np.abs(state.effort) < 0.2 * TORQUE_PER_AMP_NM_A)), state.effort

    wild = (0.0, 5.0, 0.0, 0.0, -9.0)  # beyond joint1's and joint4's ranges
    applied = arm.send(_setpoint(wild, 2))
    assert applied.clamped and applied.position[1] == ROBOT.joints[1].upper_rad and applied.position[4] == ROBOT.joints[4].lower_rad
    await asyncio.sleep(0.1)
    assert emulator.servos[2].get(X.GOAL_POSITION) == round(ZERO[1] - ROBOT.joints[1].upper_rad / RAD_PER_COUNT)
    with pytest.raises(DriverError, match="non-finite"):  # the message refuses NaN; the driver too, for what skips validation
        arm.send(JointSetpoint.model_construct(stamp_ns=1, sequence=3, names=ROBOT.arm_joint_names, position=(0.0, math.nan, 0.0, 0.0, 0.0),
                                               velocity=(), acceleration=(), clamped=False))


async def test_a_setpoints_torque_caps_become_goal_currents_and_a_capped_servo_stalls_against_a_load(emulator, arm):
    """A compliant move: ``effort_limit`` (N*m) over the torque constant is each servo's goal
    current in current-based position mode; a load the cap cannot push through holds the joint
    where it is (the finger on the object presses no harder), and no caps restore the limits."""
    here = (await arm.read_state(1.0)).position
    caps = (0.5, 1.0, 2.0, 0.8, 100.0)  # the last is above what the servo can give: its current limit
    arm.send(_setpoint(here, 1).model_copy(update={"effort_limit": caps}))
    want = [min(XM430_CURRENT_LIMIT, round(c / TORQUE_PER_AMP_NM_A / X.CURRENT_UNIT_A)) for c in caps]
    await _until(lambda: arm.read_state(1.0), lambda s: [servo.get(X.GOAL_CURRENT) for servo in emulator.servos.values()] == want)
    assert want[-1] == XM430_CURRENT_LIMIT

    servo = emulator.servos[2]
    servo.load_a = 1.0  # pushed against: more than joint1's cap (1 N*m / 1.78 N*m/A = 0.56 A)
    start = servo.position
    target = list(here)
    target[1] += 0.2
    arm.send(_setpoint(target, 2).model_copy(update={"effort_limit": caps}))
    state = await _until(lambda: arm.read_state(1.0), lambda s: abs(s.effort[1]) > 0.9 * caps[1])
    assert abs(servo.position - start) < 2  # stalled where it met the load
    assert abs(state.effort[1]) <= caps[1] * 1.01  # pressing no harder than the cap

    arm.send(_setpoint(target, 3))  # no caps: the current limits again, and the load is pushed through
    await _until(lambda: arm.read_state(1.0), lambda s: abs(s.position[1] - target[1]) < 2 * RAD_PER_COUNT)
    assert all(servo.get(X.GOAL_CURRENT) == XM430_CURRENT_LIMIT for servo in emulator.servos.values())


async def test_a_quiet_host_trips_the_servo_watchdog_and_only_a_new_command_re_arms(emulator, arm):
    far = (1.2, 0.0, 0.0, 0.0, 0.0)
    arm.send(_setpoint(far))
    await asyncio.sleep(0.1)  # under way
    arm._stop.set()  # the host hangs: no packet reaches the servos
    await asyncio.to_thread(arm._thread.join, 2.0)
    await asyncio.sleep(0.3)
    stopped = emulator.servos[1].position
    assert emulator.servos[1].get(X.BUS_WATCHDOG) == 0xFF
    assert abs(stopped - (ZERO[0] + 1.2 / RAD_PER_COUNT)) > 100  # it stopped short of the goal...
    await asyncio.sleep(0.2)
    assert emulator.servos[1].position == stopped  # ...and stays there
    arm._stop.clear()  # the host comes back
    arm._thread = threading.Thread(target=arm._io, daemon=True)
    arm._thread.start()
    await _until(lambda: arm.read_state(1.0), lambda s: "joint0_bus_watchdog" in arm.faults)
    with pytest.raises(DriverError, match="bus_watchdog"):
        arm.send(_setpoint(far, 2))  # no resuming by itself
    arm.enable()  # what a new command does
    await _until(lambda: arm.read_state(1.0), lambda s: not arm.faults)
    arm.send(_setpoint(far, 3))
    await _until(lambda: arm.read_state(1.0), lambda s: abs(s.position[0] - 1.2) < 2 * RAD_PER_COUNT, timeout_s=4)


async def test_hardware_errors_unplugging_and_corrupt_replies_are_faults_or_counted(emulator, arm):
    emulator.hardware_error(3, X.HW_OVERLOAD)
    await _until(lambda: arm.read_state(1.0), lambda s: "joint2_overload" in arm.faults)
    with pytest.raises(DriverError, match="joint2_overload"):
        arm.send(_setpoint((0.0,) * 5))
    arm.enable()  # reboots the servo, configures it again
    await _until(lambda: arm.read_state(1.0), lambda s: not arm.faults, timeout_s=4)
    assert emulator.servos[3].torque and emulator.servos[3].get(X.HARDWARE_ERROR_STATUS) == 0

    before = arm.comm_errors
    emulator.corrupt_next = True
    await _until(lambda: arm.read_state(1.0), lambda s: arm.comm_errors > before)
    assert not arm.faults  # one bad reply is counted, not a fault

    emulator.silent = True  # the cable pulled
    with pytest.raises(TimeoutError):
        while True:
            await arm.read_state(0.3)
    assert "no_answer" in arm.faults
    emulator.silent = False  # plugged back: the states come again...
    await _until(lambda: arm.read_state(1.0), lambda s: "no_answer" not in arm.faults and arm.faults)
    assert set(arm.faults) == {f"joint{i}_bus_watchdog" for i in range(5)}  # ...but the servos stopped meanwhile: they hold
    arm.enable()
    await _until(lambda: arm.read_state(1.0), lambda s: not arm.faults)


async def test_connect_refuses_with_the_reason(emulator):
    with pytest.raises(DriverError, match="cannot open /dev/nonexistent"):
        await DynamixelArm(port="/dev/nonexistent").connect()
    with pytest.raises(DriverError, match=r"joint4 \(id 9\) does not answer"):
        await DynamixelArm(port=emulator.port, ids=(1, 2, 3, 4, 9)).connect()
    emulator.servos[2].table[0:2] = struct.pack("<H", 350)  # an MX-28, not an X-series servo
    with pytest.raises(DriverError, match=r"joint1 \(id 2\) is model 350"):
        await DynamixelArm(port=emulator.port).connect()
    with pytest.raises(DriverError, match="directions must be 1 or -1"):
        DynamixelArm(port=emulator.port, directions=(1, 2, 1, 1, 1))
    with pytest.raises(DriverError, match=r"joint1's range maps to servo counts -114\.\.2162, outside 0\.\.4095"):
        DynamixelArm(port=emulator.port, zero_counts=(2048, 1024, 2048, 2048, 2048), directions=(1, -1, 1, 1, 1))
