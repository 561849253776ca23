"""The motion service in the twin: streamed moves to joints and to points (IK), refusals with
their reasons (out of reach, stale, e-stop), a controlled stop when the joint state goes stale,
and no motion afterwards until a new command."""

from __future__ import annotations

import asyncio
import os
import signal

import numpy as np
import pytest

from common.bus import keys, now_ns
from common.robot.kinematics import T_base_arm, fk
from common.runtime.clock import bus_clock
from common.runtime.safety import request_release
from common.schemas import ArmCommand, EStop
from tests.support.stack import drain, recv_until, wait_alive

pytestmark = pytest.mark.slow


async def test_motion_streams_moves_and_refuses_what_it_must(bus, procs):
    states = bus.subscribe(keys.JOINT_STATE, policy="latest")
    applied = bus.subscribe(keys.ARM_APPLIED, policy="fifo", depth=4096)
    beats = bus.subscribe(keys.HEARTBEAT, service="motion", instance="*", policy="fifo")
    commands = bus.publisher(keys.ARM_COMMAND)
    estop = bus.publisher(keys.ESTOP)
    sim = procs.start("-m", "services.sim", "--set", "seed=3", "--set", "camera_hz=0", "--set", "lidar_hz=0", name="sim")
    motion = procs.start("-m", "services.motion", "--set", "heartbeat_period_s=0.2", name="motion")
    await wait_alive(bus, "sim", timeout_s=30)
    await wait_alive(bus, "motion", timeout_s=30)
    await states.recv(timeout_s=10)

    plans = bus.subscribe(keys.ARM_TRAJECTORY, policy="fifo")
    target = (0.3, 0.5, 0.9, 1.3, -0.4)
    commands.put(ArmCommand(stamp_ns=now_ns(), command_id="j1", mode="joints", joint_target=target))
    plan = await plans.recv(timeout_s=5)  # the checked plan, for a preview
    assert np.allclose(plan.points[-1].position, target, atol=1e-6) and plan.points[-1].time_from_start_s > 0.3
    reached = await recv_until(states, lambda s: np.abs(np.array(s.position[:5]) - target).max() < 0.01, timeout_s=10)
    assert reached
    setpoints = await drain(applied)
    velocities = np.array([sp.velocity for sp in setpoints])
    assert len(setpoints) > 20 and np.abs(velocities[-1]).max() < 1e-6  # streamed, and at rest at the end

    point = np.array([0.45, 0.05, 0.40])  # base frame, in reach top-down
    commands.put(ArmCommand(stamp_ns=now_ns(), command_id="p1", mode="point", point_base_m=tuple(point), approach="top"))
    await asyncio.sleep(0.5)
    done = await recv_until(states, lambda s: np.linalg.norm((T_base_arm() @ fk(s.position[:5], "tcp"))[:3, 3] - point) < 0.003, timeout_s=10)
    tcp = T_base_arm() @ fk(done.position[:5], "tcp")
    assert tcp[2, 2] < -0.99  # pointing down

    commands.put(ArmCommand(stamp_ns=now_ns(), command_id="far", mode="point", point_base_m=(1.6, 0.4, 0.4)))
    beat = await recv_until(beats, lambda b: "far" not in b.detail and "refused" in b.detail)
    assert "not reachable" in beat.detail and "the base could stand at" in beat.detail
    commands.put(ArmCommand(stamp_ns=now_ns() - 3_000_000_000, command_id="old", mode="joints", joint_target=target))
    await recv_until(beats, lambda b: "stale" in b.detail)
    commands.put(ArmCommand(stamp_ns=now_ns(), command_id="fold", mode="joints", joint_target=(0.0, -1.6, -2.3, 0.0, 0.0)))
    beat = await recv_until(beats, lambda b: "of the base" in b.detail)  # the pre-execution check
    assert "joints refused" in beat.detail

    estop.put(EStop(stamp_ns=now_ns(), engaged=True, source="test", reason="drill"))
    await asyncio.sleep(0.2)
    commands.put(ArmCommand(stamp_ns=now_ns(), command_id="j2", mode="joints", joint_target=(0.0, 0.3, 0.8, 1.2, 0.0)))
    beat = await recv_until(beats, lambda b: "joints refused: stopped: e-stop engaged by test: drill" in b.detail)
    refused = int(beat.detail.rsplit("; ", 1)[-1].split()[0])
    estop.put(EStop(stamp_ns=now_ns(), engaged=False, source="test"))  # releases nothing: only the safety service's latch does
    await asyncio.sleep(0.2)
    commands.put(ArmCommand(stamp_ns=now_ns(), command_id="j2b", mode="joints", joint_target=(0.0, 0.3, 0.8, 1.2, 0.0)))
    await recv_until(beats, lambda b: f"{refused + 1} commands refused" in b.detail)
    assert (await request_release(bus, "test", "drill over")).released
    await asyncio.sleep(0.2)

    commands.put(ArmCommand(stamp_ns=now_ns(), command_id="j3", mode="joints", joint_target=(-0.6, 0.2, 1.2, 1.4, 0.8)))
    await recv_until(applied, lambda sp: np.abs(np.array(sp.velocity)).max() > 0.3)  # under way
    os.kill(sim.pid, signal.SIGSTOP)  # the arm's state freezes mid-motion
    try:
        stop = await recv_until(beats, lambda b: "controlled stop" in b.detail, timeout_s=5)
        assert stop
        tail = await drain(applied, 0.5)
        assert tail and np.abs(np.array(tail[-1].velocity)).max() < 1e-6  # ramped down to rest
        assert len(tail) < 150  # and then nothing more: no motion of its own
    finally:
        os.kill(sim.pid, signal.SIGCONT)
    await asyncio.sleep(1.0)
    # the twin is back: one hold where the arm is measured (not where the ramp ended: the frozen
    # twin's servos never saw the ramp), and then no motion without a new command
    after = await drain(applied, 0.5)
    assert len(after) == 1 and np.abs(np.array(after[0].velocity)).max() == 0.0, after
    with pytest.raises(TimeoutError):
        await applied.recv(timeout_s=1.0)

    # motion itself frozen mid-motion: the servos go on to the last setpoint and stand there;
    # after SIGCONT, the states queued meanwhile (oldest first) must not be taken for where the
    # arm is: one hold at the pose the twin reports after the freeze, and nothing more
    twin = bus.subscribe(keys.SIM_ARM_STATE, policy="latest")
    commands.put(ArmCommand(stamp_ns=now_ns(), command_id="j4", mode="joints", joint_target=(0.4, 0.4, 1.0, 1.2, -0.5)))
    await recv_until(applied, lambda sp: np.abs(np.array(sp.velocity)).max() > 0.3)  # under way
    os.kill(motion.pid, signal.SIGSTOP)
    try:
        await asyncio.sleep(1.2)
        resting = np.array((await twin.recv(timeout_s=2)).position[:5])
        await drain(applied, 0.2)
    finally:
        os.kill(motion.pid, signal.SIGCONT)
    stop = await recv_until(beats, lambda b: "control loop stalled" in b.detail, timeout_s=5)
    assert "controlled stop" in stop.detail
    after = await drain(applied, 0.8)
    assert len(after) == 1 and np.abs(np.array(after[0].velocity)).max() == 0.0, after
    assert np.abs(np.array(after[0].position) - resting).max() < 1e-3, (after[0].position, resting)
    with pytest.raises(TimeoutError):
        await applied.recv(timeout_s=1.0)


async def test_on_the_twins_clock_the_arm_moves_at_the_planned_speed_in_the_twins_time(bus, procs):
    """A twin at half real time (a loaded machine's): motion on its clock (as a sim deployment
    runs it) streams the trajectory by the twin's time, so the move takes the planned time in the
    twin's physics; one step per wall period would run it through in half of that, the arm at
    twice the speed planned (a finger landing on an object pressed it that much harder)."""
    states = bus.subscribe(keys.JOINT_STATE, policy="latest")
    applied = bus.subscribe(keys.ARM_APPLIED, policy="fifo", depth=4096)
    plans = bus.subscribe(keys.ARM_TRAJECTORY, policy="fifo")
    procs.start("-m", "services.sim", "--set", "seed=3", "--set", "camera_hz=0", "--set", "lidar_hz=0", "--set", "realtime_factor=0.5", name="sim")
    procs.start("-m", "services.motion", name="motion", env={"MOBIGRASP_USE_SIM_TIME": "1"})
    await wait_alive(bus, "sim", timeout_s=30)
    await wait_alive(bus, "motion", timeout_s=30)
    start = np.array((await states.recv(timeout_s=10)).position[:5])
    clock = await bus_clock(bus)
    target = (0.3, 0.5, 0.9, 1.3, -0.4)
    bus.publisher(keys.ARM_COMMAND).put(ArmCommand(stamp_ns=clock.now_ns(), command_id="j1", mode="joints", joint_target=target,
                                                   speed_scale=0.3))  # as slow as an approach: twice that, the servos still follow
    planned = (await plans.recv(timeout_s=5)).points[-1].time_from_start_s
    first = await recv_until(applied, lambda sp: np.abs(np.array(sp.position) - start).max() > 1e-4)  # under way
    reached = await recv_until(states, lambda s: np.abs(np.array(s.position[:5]) - target).max() < 0.01, timeout_s=20)
    took = (reached.stamp_ns - first.stamp_ns) / 1e9  # both on the twin's clock
    assert planned > 1.0 and 0.9 * planned < took < planned + 0.5, (took, planned)
