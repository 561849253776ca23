"""The sim drivers against the twin process: the same interface the real drivers will have
(connect, read, command -> applied after clamping, close)."""

from __future__ import annotations

import numpy as np
import pytest

from common.bus import now_ns
from common.errors import ConfigError
from common.robot import ROBOT
from common.runtime.driver import DriverError, load_driver
from common.schemas import GripperMotorCommand, JointSetpoint, VelocityCommand
from services.base.drivers import BASE_BACKENDS, LIDAR_BACKENDS
from services.gripper.drivers import MOTOR_BACKENDS
from services.motion.drivers import BACKENDS as ARM_BACKENDS
from services.vision.drivers import BACKENDS as CAMERA_BACKENDS
from tests.support.stack import wait_alive


def test_unknown_driver_is_a_config_error():
    with pytest.raises(ConfigError, match="unknown driver 'd999'.*sim"):
        load_driver(ARM_BACKENDS, "d999", None)


async def test_a_driver_refuses_to_work_unconnected(bus):
    arm = load_driver(ARM_BACKENDS, "sim", bus)
    assert not arm.is_connected
    with pytest.raises(DriverError, match="not connected"):
        arm.send(JointSetpoint(stamp_ns=1, sequence=0, names=ROBOT.arm_joint_names, position=(0.0,) * 5))


@pytest.mark.slow
async def test_sim_drivers_against_the_twin(bus, procs):
    procs.start("-m", "services.sim", "--set", "seed=2", name="sim")
    await wait_alive(bus, "sim", timeout_s=30)
    async with load_driver(CAMERA_BACKENDS, "sim", bus) as camera:
        frame = await camera.next_frame(10.0)
        assert frame.color.shape == (ROBOT.camera.color.height_px, ROBOT.camera.color.width_px, 3)
    async with load_driver(LIDAR_BACKENDS, "sim", bus) as lidar:
        assert (await lidar.next_scan(5.0)).ranges_m.shape == (ROBOT.lidar.beams,)

    async with load_driver(ARM_BACKENDS, "sim", bus) as arm:
        wanted = (0.2, 0.3, 0.5, 9.0, 0.0)  # joint3 beyond its limit
        applied = arm.send(JointSetpoint(stamp_ns=now_ns(), sequence=1, names=ROBOT.arm_joint_names, position=wanted))
        assert applied.clamped and applied.position[3] == pytest.approx(ROBOT.joints[3].upper_rad)
        for _ in range(500):
            state = await arm.read_state(5.0)
            if np.allclose(state.position, applied.position, atol=0.02):
                break
        assert np.allclose(state.position, applied.position, atol=0.02)
        with pytest.raises(DriverError, match="not the arm's joints"):
            arm.send(JointSetpoint(stamp_ns=now_ns(), sequence=2, names=("a", "b"), position=(0.0, 0.0)))
    assert not arm.is_connected

    async with load_driver(BASE_BACKENDS, "sim", bus) as base:
        applied = base.send_velocity(VelocityCommand(stamp_ns=now_ns(), linear_m_s=-3.0, angular_rad_s=0.0))
        assert applied.linear_m_s == -ROBOT.base.max_linear_m_s
        for _ in range(30):
            base.send_velocity(VelocityCommand(stamp_ns=now_ns(), linear_m_s=-0.3, angular_rad_s=0.0))
            odom = await base.read_odometry(5.0)
        assert odom.pose.x_m < -0.02 and odom.linear_m_s < 0

    async with load_driver(MOTOR_BACKENDS, "sim", bus) as motor:
        applied = motor.send(GripperMotorCommand(stamp_ns=now_ns(), mode="position", width_m=0.3, force_limit_n=100.0))
        assert applied.width_m == ROBOT.gripper.max_width_m and applied.force_limit_n == ROBOT.gripper.max_force_n
        for _ in range(500):
            state = await motor.read_state(5.0)
            if state.width_m > ROBOT.gripper.max_width_m - 0.004:
                break
        assert state.width_m > ROBOT.gripper.max_width_m - 0.004
        close = GripperMotorCommand(stamp_ns=now_ns(), mode="velocity", velocity_m_s=-0.05, force_limit_n=10.0)
        for i in range(600):  # closes on nothing until the fingers meet: the current rises at the stall
            if i % 10 == 0:
                motor.send(close)  # commands keep coming, or the controller's watchdog holds
            state = await motor.read_state(5.0)
            if state.width_m < 0.002 and state.current_a > 0.4:
                break
        assert state.width_m < 0.002 and state.current_a == pytest.approx(10.0 / ROBOT.gripper.force_per_amp_n_a, abs=0.15)
        for _ in range(200):  # commands stop: after the watchdog the squeeze falls to a light hold
            state = await motor.read_state(5.0)
        assert abs(state.applied_force_n) <= 5.0 + 1e-6


def test_non_finite_setpoints_never_reach_a_driver():
    import msgpack

    from common.errors import DecodeError
    from common.schemas.codec import decode

    with pytest.raises(ValueError, match="finite"):
        JointSetpoint(stamp_ns=1, sequence=0, names=ROBOT.arm_joint_names, position=(0.0, float("nan"), 0.0, 0.0, 0.0))
    payload = msgpack.packb(["mg.JointSetpoint.v2", {"stamp_ns": 1, "sequence": 0, "names": list(ROBOT.arm_joint_names),
                                                      "position": [0.0, float("nan"), 0.0, 0.0, 0.0]}])
    with pytest.raises(DecodeError) as info:
        decode(payload, JointSetpoint, key="mg/x/sim/arm/command")
    assert info.value.field == "position.1"
    payload = msgpack.packb(["mg.JointSetpoint.v2", {"stamp_ns": 1, "sequence": 0, "names": list(ROBOT.arm_joint_names),
                                                      "position": [0.0] * 5, "effort_limit": [1.0, float("inf"), 1.0, 1.0, 1.0]}])
    with pytest.raises(DecodeError) as info:  # a torque cap must be finite too: the servos' limit is the empty tuple
        decode(payload, JointSetpoint, key="mg/x/sim/arm/command")
    assert info.value.field == "effort_limit.1"
