"""The gripper's control loop in the twin (in-process rig: the twin in real time, the emulated
ODrive on a virtual CAN bus, the real driver and loop): the current PID holds a fragile object
without crushing it and a heavy one without dropping it; every fault is injected through the
emulator and gives the safe output, shows in the state, and never resumes motion by itself."""

from __future__ import annotations

import asyncio
import itertools

import numpy as np
import pytest

from services.gripper.config import GripperSettings
from services.gripper.control import Pid
from tests.support.gripper_rig import GraspRig, GripperStack

_channels = itertools.count()


def channel() -> str:
    return f"test-gripper-{next(_channels)}"


def test_pid_clamps_and_does_not_wind_up():
    pid = Pid(kp=0.3, ki=20.0, kd=0.0)
    for _ in range(500):  # the plant cannot follow (measured stuck at 0): the output saturates...
        out = pid(1.0, 0.0, 0.005, 0.0, 1.5)
    assert out == 1.5 and pid.integral <= 0.5 + 1e-9  # ...and the integral stops at the clamp
    for _ in range(3):  # the plant comes back: no wound-up integral to unwind
        out = pid(1.0, 1.0, 0.005, 0.0, 1.5)
    assert out < 1.5
    assert pid(0.5, 5.0, 0.005, 0.0, 1.5) == 0.0  # never negative: the PID squeezes or lets go


async def test_the_loop_sends_nothing_on_stale_feedback():
    """After a stall of its process the driver gives the link its grace (no fault), and the loop
    computes no output from the stale feedback meanwhile: not one frame goes out until fresh
    frames are read."""
    import struct

    import can

    from services.gripper.drivers import odrive_can as p
    from services.gripper.drivers.odrive import OdriveCan
    from services.gripper.loop import GripperLoop

    name = channel()
    axis, sniffer = can.Bus(interface="virtual", channel=name), can.Bus(interface="virtual", channel=name)
    now = [50.0]
    driver = OdriveCan("virtual", name, clock=lambda: now[0])
    loop = GripperLoop(driver, GripperSettings())

    async def drive_says() -> None:
        axis.send(can.Message(arbitration_id=0x01, data=p.Heartbeat.of(0, 8).pack(), is_extended_id=False))
        axis.send(can.Message(arbitration_id=0x09, data=struct.pack("<ff", 1.0, 0.0), is_extended_id=False))
        axis.send(can.Message(arbitration_id=0x14, data=struct.pack("<ff", 0.0, 0.0), is_extended_id=False))
        await asyncio.sleep(0.05)

    def sent() -> list:
        frames = []
        while (frame := sniffer.recv(0.01)) is not None:
            if frame.arbitration_id in (0x01, 0x09, 0x14):
                continue  # the drive's own
            frames.append(frame)
        return frames

    await driver.connect()
    try:
        await drive_says()
        for _ in range(5):
            now[0] += 0.005
            state = loop.tick(0.005)
        assert not state.faults and sent()  # armed, holding: frames go out every tick
        now[0] += 0.6  # the process stalled
        state = loop.tick(0.005)
        assert not state.faults and sent() == []
        await drive_says()
        now[0] += 0.005
        assert not loop.tick(0.005).faults and sent()
    finally:
        await driver.close()
        axis.shutdown()
        sniffer.shutdown()


async def _open_descend_and_grip(rig: GraspRig, g: GripperStack, profile: str) -> float:
    """Open, bring the fingers down around the object, grip until held; the object's height before."""
    await g.until(lambda s: not s.faults and g.loop.feedback.enabled)
    g.command("open")
    await g.until(lambda s: s.phase == "idle" and s.width_m > 0.08)
    await rig.descend()
    z0 = rig.object_height_m()
    g.command("grip", profile=profile)
    await g.until(lambda s: s.holding, timeout_s=5)
    return z0


async def _grip_and_lift(kind: str, profile: str, **obj) -> tuple[GraspRig, GripperStack, float]:
    rig = GraspRig(kind, **obj)
    async with rig, GripperStack(rig, channel()) as g:
        z0 = await _open_descend_and_grip(rig, g, profile)
        await rig.move_arm(rig.lift)
        await asyncio.sleep(1.0)
        lifted = rig.object_height_m() - z0
        return rig, g, lifted


@pytest.mark.slow
async def test_fragile_egg_is_held_without_crushing():
    rig, g, lifted = await _grip_and_lift("egg", "fragile")
    assert not rig.crushed and rig.peak_squeeze_n < rig.obj.crush_force_n
    assert lifted > 0.08  # came up with the arm
    held = [s for s in g.states[-100:]]
    current = np.array([s.current_a for s in held])
    assert all(s.holding and s.phase == "holding" for s in held)
    assert abs(current.mean() - 0.25) < 0.0125  # within 5 % of the fragile target
    assert [p for p, _ in itertools.groupby(s.phase for s in g.states)][-3:] == ["closing", "contact", "holding"]


@pytest.mark.slow
async def test_heavy_slippery_can_is_held_without_dropping():
    rig, g, lifted = await _grip_and_lift("can", "firm", mass_kg=0.4, friction=0.6)  # the heaviest, least grippy can
    assert lifted > 0.08 and not rig.crushed
    assert abs(np.mean([s.current_a for s in g.states[-100:]]) - 1.5) < 0.075


@pytest.mark.slow
async def test_too_light_a_grip_slips_and_regrips():
    """A heavy can with a far too low current target: it slides when lifted, the loop sees the
    slip and squeezes harder (up to the profile's ceiling)."""
    rig = GraspRig("can", mass_kg=0.4, friction=0.6)
    settings = GripperSettings(regrip_max_factor=3.0)
    async with rig, GripperStack(rig, channel(), settings) as g:
        await g.until(lambda s: not s.faults and g.loop.feedback.enabled)
        g.command("open")
        await g.until(lambda s: s.phase == "idle" and s.width_m > 0.08)
        await rig.descend()
        g.command("grip", current_target_a=0.08)
        await g.until(lambda s: s.holding, timeout_s=5)
        since = len(g.states)
        await rig.move_arm(rig.lift)
        await asyncio.sleep(1.0)
        after = g.states[since:]
        regrips = [i for i, s in enumerate(after) if s.phase == "regrip"]
        assert regrips and g.loop.grip.regrips >= 1
        assert max(s.current_setpoint_a for s in after[regrips[0]:]) > 0.08  # squeezed harder after the slip
        final = g.states[-1]
        if rig.object_height_m() < rig.obj.position_m[2] + 0.02:  # lost all the same: then it says so
            assert not final.holding and final.phase == "idle"
        else:
            assert final.holding


async def test_lost_link_gives_a_latched_fault_and_a_safe_hold():
    rig = GraspRig("cube")
    async with rig, GripperStack(rig, channel()) as g:
        await g.until(lambda s: not s.faults and g.loop.feedback.enabled)
        g.command("position", width_m=0.06)
        await g.until(lambda s: s.phase == "idle" and abs(s.width_m - 0.06) < 0.002)
        g.command("grip", profile="firm")  # closes on nothing (the object is below): the fault strikes mid-way
        await g.until(lambda s: s.phase == "closing")
        g.emulator.silent = True
        fault = await g.until(lambda s: s.phase == "fault", timeout_s=1)
        assert "no_feedback" in fault.faults and fault.current_setpoint_a == 0.0
        g.command("grip", profile="firm")  # refused while the link is down
        assert "link fault" in g.loop.last_refusal
        await asyncio.sleep(0.3)
        assert "no_heartbeat" in g.states[-1].faults
        width = rig.twin.gripper_state()[0]
        await asyncio.sleep(0.8)  # the drive's watchdog: no frames reach it... it holds, and so does the twin
        assert abs(rig.twin.gripper_state()[0] - width) < 0.002
        g.emulator.silent = False
        back = await g.until(lambda s: not s.faults, timeout_s=2)
        assert back.phase == "fault"  # latched: no motion of its own
        await asyncio.sleep(0.3)
        assert g.states[-1].phase == "fault" and abs(rig.twin.gripper_state()[0] - width) < 0.002
        g.command("open")  # a new command re-arms the axis (watchdog error cleared) and runs
        opened = await g.until(lambda s: s.phase == "idle" and s.width_m > 0.08, timeout_s=4)
        assert not opened.faults


@pytest.mark.slow
async def test_a_link_fault_while_carrying_keeps_the_grip():
    """Error frames (error-passive) while an egg is held: a latched fault, and the squeeze stays
    what it was (no PID, no more): the egg comes up with the arm, uncrushed, and is let go only
    when told."""
    rig = GraspRig("egg")
    async with rig, GripperStack(rig, channel()) as g:
        z0 = await _open_descend_and_grip(rig, g, "fragile")
        g.emulator.error_frame("error_passive")
        fault = await g.until(lambda s: s.phase == "fault", timeout_s=1)
        assert "error_passive" in fault.faults and not fault.holding
        assert 0.2 < fault.current_setpoint_a <= 0.25  # the squeeze it was holding with, capped at the target
        await rig.move_arm(rig.lift)
        await asyncio.sleep(0.5)
        assert rig.object_height_m() - z0 > 0.08 and not rig.crushed
        assert all(s.phase == "fault" for s in g.states[-50:])
        assert abs(np.mean([s.current_a for s in g.states[-50:]]) - 0.25) < 0.03
        g.emulator.error_frame("error_active")
        await g.until(lambda s: not s.faults, timeout_s=1)
        await asyncio.sleep(0.2)
        assert g.states[-1].phase == "fault" and rig.object_height_m() - z0 > 0.08  # latched: still gripping
        g.command("release")
        await g.until(lambda s: s.phase == "idle" and s.width_m > 0.08, timeout_s=4)


@pytest.mark.parametrize("error, clear, fault", [("bus_off", "restarted", "bus_off"), ("error_passive", "error_active", "error_passive")])
async def test_can_error_states_are_detected_and_recovered_without_motion(error, clear, fault):
    rig = GraspRig("cube")
    async with rig, GripperStack(rig, channel()) as g:
        await g.until(lambda s: not s.faults and g.loop.feedback.enabled)
        g.command("position", width_m=0.07)
        await g.until(lambda s: s.phase == "idle" and abs(s.width_m - 0.07) < 0.002, timeout_s=4)
        g.emulator.error_frame(error)
        state = await g.until(lambda s: fault in s.faults, timeout_s=1)
        assert state.phase == "fault"
        g.emulator.error_frame(clear)
        await g.until(lambda s: fault not in s.faults, timeout_s=1)
        await asyncio.sleep(0.2)
        assert g.states[-1].phase == "fault"  # recovered, but it waits for a command
        g.command("position", width_m=0.05)
        await g.until(lambda s: s.phase == "idle" and abs(s.width_m - 0.05) < 0.002, timeout_s=4)


async def test_axis_errors_are_faults_until_a_command_clears_them():
    rig = GraspRig("cube")
    async with rig, GripperStack(rig, channel()) as g:
        await g.until(lambda s: not s.faults and g.loop.feedback.enabled)
        g.command("position", width_m=0.07)
        await g.until(lambda s: s.phase == "idle" and abs(s.width_m - 0.07) < 0.002, timeout_s=4)
        g.emulator.axis_error |= 0x40000  # the drive overheats
        state = await g.until(lambda s: s.faults, timeout_s=1)
        assert state.faults == ("axis_over_temp",) and state.phase == "fault"
        g.command("position", width_m=0.05)  # Clear_Errors, closed loop, then the move
        await g.until(lambda s: s.phase == "idle" and abs(s.width_m - 0.05) < 0.002 and not s.faults, timeout_s=4)


async def test_garbage_on_the_bus_is_counted_and_never_stops_the_loop():
    rig = GraspRig("cube")
    async with rig, GripperStack(rig, channel()) as g:
        await g.until(lambda s: not s.faults and g.loop.feedback.enabled)
        for arbitration, data in ((0x009, b"\x01\x02"), (0x014, b"\xff" * 8), (0x01E, b"\x00"), (0x009, b"\x00\x00\xc0\x7f" * 2)):
            g.emulator.send_raw(arbitration, data)  # short, NaN Iq, unknown command, NaN estimates
        g.emulator.send_raw(0x1FFFFFFF, b"\x00" * 8, is_extended_id=True)
        await asyncio.sleep(0.2)
        assert g.driver.bad_frames == 4
        g.command("position", width_m=0.05)
        done = await g.until(lambda s: s.phase == "idle" and abs(s.width_m - 0.05) < 0.002, timeout_s=4)
        assert not done.faults


async def test_stale_commands_are_refused():
    rig = GraspRig("cube")
    async with rig, GripperStack(rig, channel()) as g:
        await g.until(lambda s: not s.faults and g.loop.feedback.enabled)
        from common.schemas import GripperCommand

        g.loop.command(GripperCommand(stamp_ns=1, command_id="old", mode="grip"))
        assert g.loop.refused == 1 and "stale" in g.loop.last_refusal
        await asyncio.sleep(0.1)
        assert g.states[-1].phase == "idle"
