"""The twin as a process on the bus: sensor streams with the description's shapes, device
commands, the clock, ground truth, reset by seed."""

from __future__ import annotations

import numpy as np
import pytest

from common.bus import keys, now_ns
from common.robot import ROBOT
from common.schemas import GripperMotorCommand, JointSetpoint, Probe, SimReset, VelocityCommand
from tests.support.stack import wait_alive

pytestmark = pytest.mark.slow


async def test_twin_streams_commands_clock_truth_and_reset(bus, procs, tmp_path):
    frames = bus.subscribe(keys.SIM_CAMERA, camera="wrist")
    scans = bus.subscribe(keys.SIM_LIDAR)
    arm = bus.subscribe(keys.SIM_ARM_STATE)
    gripper = bus.subscribe(keys.SIM_GRIPPER_STATE)
    clock = bus.subscribe(keys.SIM_CLOCK)
    truth = bus.subscribe(keys.SIM_TRUTH)
    procs.start("-m", "common.cli", "sim", "--set", "seed=3", "--record", str(tmp_path / "rec"), "--set", "record_period_s=0.5", name="sim")
    await wait_alive(bus, "sim", timeout_s=30)

    frame = await frames.recv(timeout_s=10)
    c = ROBOT.camera.color
    assert frame.color.shape == (c.height_px, c.width_px, 3) and frame.depth.shape == (c.height_px, c.width_px)
    assert (frame.intrinsics.fx_px, frame.intrinsics.cx_px) == (c.fx_px, c.cx_px)
    assert frame.depth_scale_m == ROBOT.camera.depth_scale_m and (frame.depth > 0).mean() > 0.5
    assert frame.joint_state is not None and frame.joint_state.stamp_ns == frame.stamp_ns  # sim time, at capture
    scan = await scans.recv(timeout_s=5)
    assert scan.ranges_m.shape == (ROBOT.lidar.beams,)
    tick = await clock.recv(timeout_s=5)
    assert tick.sim_time_ns > 0

    # the arm servos follow a setpoint at their speed limit
    target = (0.3, 0.2, 0.6, 1.2, 0.5)
    await bus.publish(keys.SIM_ARM_COMMAND, JointSetpoint(stamp_ns=now_ns(), sequence=1, names=ROBOT.arm_joint_names, position=target))
    for _ in range(400):
        state = await arm.recv(timeout_s=5)
        if np.allclose(state.position, target, atol=0.02):
            break
    assert np.allclose(state.position, target, atol=0.02)

    # the gripper opens on a position command
    await bus.publish(keys.SIM_GRIPPER_COMMAND, GripperMotorCommand(stamp_ns=now_ns(), mode="position", width_m=0.06))
    for _ in range(400):
        g = await gripper.recv(timeout_s=5)
        if abs(g.width_m - 0.06) < 0.003:
            break
    assert abs(g.width_m - 0.06) < 0.003

    # drive back a little; ground truth sees the base move
    for _ in range(10):
        await bus.publish(keys.SIM_BASE_COMMAND, VelocityCommand(stamp_ns=now_ns(), linear_m_s=-0.3, angular_rad_s=0.0))
        t = await truth.recv(timeout_s=5)
    assert t.seed == 3 and t.base_position_m[0] < -0.01 and len(t.objects) >= 3

    before = (await clock.recv(timeout_s=5)).sim_time_ns
    done = await bus.query(keys.SIM_RESET, SimReset(seed=5))
    assert done.seed == 5 and done.objects
    for _ in range(50):
        t = await truth.recv(timeout_s=5)
        if t.seed == 5:
            break
    assert t.seed == 5 and [o.name for o in t.objects] == list(done.objects)
    for _ in range(30):  # the twin lives on after a reset, and its clock runs on (no time going back)
        tick = await clock.recv(timeout_s=5)
        assert tick.sim_time_ns >= before
    assert tick.realtime_factor >= 0
    assert (await bus.query(keys.PROBE_QUERY, Probe(stamp_ns=now_ns(), sequence=1), service="sim")).sequence == 1
    import cv2

    snapshots = sorted((tmp_path / "rec").glob("*.png"))
    names = {p.name.rsplit("_", 1)[0] for p in snapshots}
    assert {"overview", "wrist", "wrist_depth"} <= names
    wrist = cv2.imread(str(next(p for p in snapshots if p.name.startswith("wrist_0"))))
    assert wrist.shape == (480, 640, 3)
