"""ODrive CAN Simple, byte for byte: our codec against the layout of ODrive's documented message
table (ids ``node << 5 | cmd``, little-endian IEEE floats and ints, the heartbeat's flag bits), the
driver's frames on a python-can virtual bus as a sniffer sees them, and the emulator's."""

from __future__ import annotations

import asyncio
import math
import struct

import can
import pytest

from common.robot import ROBOT
from services.gripper.drivers import odrive_can as p
from services.gripper.drivers.odrive import OdriveCan

# (message, node, expected id, expected payload): the payloads written out by hand from the table
DOCUMENTED = [
    (p.SetInputPos.of(1.0, 0.5, -0.25), 1, 0x2C, bytes.fromhex("0000803f" "f401" "06ff")),  # the doc's example id: 0x01 << 5 | 0x0C
    (p.SetInputVel(-2.5, 0.25), 1, 0x2D, bytes.fromhex("000020c0" "0000803e")),
    (p.SetInputTorque(0.5), 3, 0x6E, bytes.fromhex("0000003f")),
    (p.SetAxisState(8), 0, 0x07, bytes.fromhex("08000000")),
    (p.SetControllerMode(1, 1), 0, 0x0B, bytes.fromhex("01000000" "01000000")),
    (p.SetLimits(10.0, 2.0), 5, 0xAF, bytes.fromhex("00002041" "00000040")),
    (p.ClearErrors(), 63, 0x7F8, b""),
    (p.Estop(), 2, 0x42, b""),
    (p.Heartbeat.of(0x80000001, 8, encoder_error=True, trajectory_done=True), 1, 0x21, bytes.fromhex("01000080" "08" "00" "01" "80")),
    (p.EncoderEstimates(2.0, -0.5), 0, 0x09, bytes.fromhex("00000040" "000000bf")),
    (p.Iq(1.25, 1.0), 0, 0x14, bytes.fromhex("0000a03f" "0000803f")),
]


@pytest.mark.parametrize("message, node, arbitration, payload", DOCUMENTED, ids=lambda v: type(v).__name__ if isinstance(v, p.Message) else None)
def test_messages_match_the_documented_layout(message, node, arbitration, payload):
    assert p.encode(node, message) == (arbitration, payload)
    assert p.decode(arbitration, payload) == (node, message)


def test_heartbeat_flags_and_error_names():
    hb = p.decode(0x21, bytes.fromhex("01000080" "08000180"))[1]
    assert hb.axis_error == 0x80000001 and hb.axis_state == p.AxisState.CLOSED_LOOP_CONTROL and hb.trajectory_done and not hb.motor_error
    assert p.axis_error_names(0x800 | 0x40000 | 0x10000000) == ["watchdog_timer_expired", "over_temp", "0x10000000"]


@pytest.mark.parametrize("arbitration, data, why", [
    (0x2E, b"\x00\x00", "needs 4 bytes, got 2"),  # Set_Input_Torque, short
    (0x29, b"\x00" * 9, "needs 8 bytes, got 9"),
    (0x29, struct.pack("<ff", math.nan, 0.0), "non-finite"),
    (0x34, b"", r"Iq \(0x14\) needs 8 bytes, got 0"),
    (0x3E, b"", "not one this driver speaks"),  # 0x1E: not a CAN Simple command here
    (0x800, b"", "not an 11-bit id"),
])
def test_malformed_frames_are_refused_with_the_reason(arbitration, data, why):
    with pytest.raises(p.ProtocolError, match=why):
        p.decode(arbitration, data)


def test_ids_out_of_range_are_refused():
    with pytest.raises(p.ProtocolError, match="node id 64"):
        p.arbitration_id(64, 1)
    with pytest.raises(p.ProtocolError, match="node id"):
        OdriveCan("virtual", "x", node_id=70)


async def test_driver_frames_on_the_bus_byte_for_byte():
    """What a bus sniffer sees when the driver commands: the mode and limits first, then the input."""
    channel = "test-gripper-frames"
    sniffer = can.Bus(interface="virtual", channel=channel)
    driver = OdriveCan("virtual", channel, node_id=2)
    await driver.connect()
    try:
        g = ROBOT.gripper
        driver.enable()
        driver.current(0.5, 1.0)
        driver.current(0.6, 1.0)  # same mode, same limits: only the input frame
        driver.position(0.045, 0.6)
        driver.request(p.Iq)
        frames = []
        while (frame := sniffer.recv(0.2)) is not None:
            frames.append(frame)
        seen = [(f.arbitration_id, bytes(f.data), f.is_remote_frame) for f in frames]
        vel_limit = g.velocity_m_s / g.opening_per_rev_m * 1.2
        assert seen == [
            (0x58, b"", False),  # Clear_Errors
            (0x47, bytes.fromhex("08000000"), False),  # closed loop
            (0x4B, bytes.fromhex("0100000001000000"), False),  # torque control, passthrough
            (0x4F, struct.pack("<ff", vel_limit, 1.0), False),
            (0x4E, struct.pack("<f", 0.5 * g.torque_constant_nm_a), False),
            (0x4E, struct.pack("<f", 0.6 * g.torque_constant_nm_a), False),
            (0x4B, bytes.fromhex("0300000001000000"), False),  # position control
            (0x4F, struct.pack("<ff", g.velocity_m_s / g.opening_per_rev_m, 0.6), False),
            (0x4C, struct.pack("<f", (g.max_width_m - 0.045) / g.opening_per_rev_m) + b"\x00\x00\x00\x00", False),
            (0x54, b"", True),  # a remote frame for Get_Iq
        ]
        assert frames[-1].dlc == 8 and not any(f.is_extended_id for f in frames)
    finally:
        await driver.close()
        sniffer.shutdown()


async def _poll(driver: OdriveCan, seconds: float):
    """``feedback()`` at 200 Hz for ``seconds``, as the control loop polls it; the last."""
    for _ in range(round(seconds / 0.005)):
        driver.feedback()
        await asyncio.sleep(0.005)
    return driver.feedback()


async def test_a_stall_of_this_process_is_not_taken_for_a_lost_link():
    """The link timeouts count from the last frame, or from when the driver's process came back
    after a gap in polling longer than the feedback timeout (a stall: the frames queued meanwhile
    were not read yet). Then the feedback is stale, not faulted; silence after that is a fault."""
    channel = "test-gripper-stall"
    axis = can.Bus(interface="virtual", channel=channel)
    now = [100.0]
    driver = OdriveCan("virtual", channel, heartbeat_timeout_s=0.3, feedback_timeout_s=0.1, clock=lambda: now[0])
    await driver.connect()

    async def frames() -> None:
        axis.send(can.Message(arbitration_id=0x01, data=p.Heartbeat.of(0, 8).pack(), is_extended_id=False))
        axis.send(can.Message(arbitration_id=0x09, data=struct.pack("<ff", 1.0, 0.0), is_extended_id=False))
        await asyncio.sleep(0.05)  # the frames are read (at the fake time ``now``)

    def poll_until(t: float):
        while now[0] < t - 1e-9:
            now[0] += 0.005
            fb = driver.feedback()
        return fb

    try:
        assert set(driver.feedback().faults) == {"no_feedback", "no_heartbeat"}  # never heard from: not up
        assert set(poll_until(100.35).faults) == {"no_feedback", "no_heartbeat"}
        await frames()
        assert poll_until(100.4).faults == ()
        now[0] = 101.0  # this process stalled for 0.6 s
        stale = driver.feedback()
        assert stale.faults == () and stale.feedback_age_s == pytest.approx(0.65) and stale.heartbeat_age_s > 0.3
        await frames()  # the drive's frames (queued meanwhile) are read
        fb = poll_until(101.05)
        assert fb.faults == () and fb.feedback_age_s < 0.06
        now[0] = 102.0  # a stall, and nothing comes after it
        assert driver.feedback().faults == ()
        assert poll_until(102.09).faults == ()
        assert poll_until(102.12).faults == ("no_feedback",)
        assert set(poll_until(102.31).faults) == {"no_feedback", "no_heartbeat"}
    finally:
        await driver.close()
        axis.shutdown()


async def test_driver_reads_feedback_and_drops_what_is_not_for_it():
    channel = "test-gripper-feedback"
    axis = can.Bus(interface="virtual", channel=channel)
    driver = OdriveCan("virtual", channel, node_id=1, heartbeat_timeout_s=0.3, feedback_timeout_s=0.05)
    await driver.connect()
    try:
        g = ROBOT.gripper

        def send(arbitration: int, data: bytes, **flags) -> None:
            axis.send(can.Message(arbitration_id=arbitration, data=data, **{"is_extended_id": False, **flags}))

        send(0x21, p.Heartbeat.of(0, 8).pack())
        send(0x29, struct.pack("<ff", 3.0, -1.0))  # 3 turns closed, opening at 1 turn/s
        send(0x34, struct.pack("<ff", 0.4, 0.38))
        for bad in ((0x29, b"\x01"), (0x34, struct.pack("<ff", math.inf, 0.0)), (0x3E, b"\x00" * 8)):  # ours, malformed
            send(*bad)
        send(0x49, struct.pack("<ff", 9.0, 9.0))  # node 2's estimates: not ours
        send(0x29, struct.pack("<ff", 9.0, 9.0), is_extended_id=True)  # another protocol's 29-bit id
        send(0x29, b"", is_remote_frame=True)  # someone's request
        await asyncio.sleep(0.1)
        fb = driver.feedback()
        assert fb.enabled and fb.heartbeat_age_s < 0.2
        assert fb.width_m == pytest.approx(g.max_width_m - 3.0 * g.opening_per_rev_m)
        assert fb.velocity_m_s == pytest.approx(g.opening_per_rev_m) and fb.current_a == pytest.approx(0.38)
        assert fb.bad_frames == 3
        assert {"no_feedback"} <= set((await _poll(driver, 0.1)).faults)  # the feedback stops: the link is reported
        assert {"no_feedback", "no_heartbeat"} <= set((await _poll(driver, 0.25)).faults)
    finally:
        await driver.close()
        axis.shutdown()


async def test_emulator_survives_a_motor_state_just_below_zero():
    """The twin's closed fingers can read -1e-15 m: the emulated drive keeps running (it once died
    on it, silently)."""
    from common.schemas import GripperMotorState
    from services.gripper.drivers import GripperMotor
    from services.gripper.emulator import OdriveEmulator

    class ClosedMotor(GripperMotor):
        sent: list = []

        def send(self, command):
            self.sent.append(command)
            return command

        async def read_state(self, timeout_s):
            await asyncio.sleep(0.005)
            return GripperMotorState(stamp_ns=1, sequence=1, width_m=-1.6e-15, velocity_m_s=0.0, current_a=0.0, applied_force_n=0.0)

    motor = ClosedMotor()
    emulator = OdriveEmulator(motor, "test-gripper-closed")
    driver = OdriveCan("virtual", "test-gripper-closed")
    await emulator.start()
    await driver.connect()
    try:
        await asyncio.sleep(0.3)
        fb = driver.feedback()
        assert not fb.faults and fb.width_m == pytest.approx(0.0, abs=1e-9)
        assert motor.sent and all(c.width_m >= 0.0 for c in motor.sent)
    finally:
        await driver.close()
        await emulator.stop()
