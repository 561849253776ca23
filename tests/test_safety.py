"""The safety layer: the latch owned by the safety service (engaged by anyone, released only on a
request that is refused while anything moves, kept across its restart, fail-safe on bad input),
and the actuator services obeying it (a stale latch stops them, nothing resumes after a release,
only fresh and unique commands)."""

from __future__ import annotations

import asyncio
import os
import signal
import time

import msgpack
import numpy as np
import pytest

from common.bus import keys, now_ns
from common.runtime.freshness import DuplicateCommand, RecentIds, StaleCommand, check_fresh
from common.runtime.safety import request_release
from common.schemas import ArmCommand, EStop, GripperCommand, JointState, Odometry, SafetyState, VelocityCommand
from common.schemas.types import Pose2D
from services.safety.latch import Latch, LatchFile, Limits, start_latch, what_moves
from tests.support.stack import recv_until, wait_alive

ARM = ("joint0", "joint1", "joint2", "joint3", "joint4")


# ------------------------------------------------------------------------------------ pure logic
def test_stamps_too_old_or_from_the_future_are_refused_naming_both_limits():
    now = 10_000_000_000
    check_fresh(now - 100_000_000, now, 0.5)
    with pytest.raises(StaleCommand, match=r"0\.600 s old \(max age 0\.5 s, at most 0\.1 s in the future\)"):
        check_fresh(now - 600_000_000, now, 0.5)
    with pytest.raises(StaleCommand, match=r"10\.000 s ahead .*max age 0\.5 s, at most 0\.1 s in the future"):
        check_fresh(now + 10_000_000_000, now, 0.5)


def test_command_ids_are_unique_per_sender_and_the_memory_is_bounded():
    ids = RecentIds(per_sender=3, senders=2)
    ids.check("console", "a")
    ids.check("voice", "a")  # another sender may use the same id
    with pytest.raises(DuplicateCommand, match="'a' from 'console'"):
        ids.check("console", "a")
    for i in range(10):
        ids.check("console", f"x{i}")
    ids.check("console", "a")  # forgotten: bounded (its stamp refuses it by then)
    ids.check("cli", "z")
    assert len(ids._seen) == 2


def test_the_latch_starts_engaged_and_an_engaged_one_survives_a_restart(tmp_path):
    f = LatchFile(tmp_path / "r.json")
    assert f.load() is None
    latch = start_latch(None, 5)
    assert latch.engaged and latch.by == "safety"
    latch.release("cli", "go", 6)
    f.save(latch)
    again = start_latch(f.load(), 7)  # released when it stopped: a restart engages
    assert again.engaged and again.since_ns == 7 and again.latch_sequence == 2
    again.release("cli", "go", 8)
    assert again.engage("console:v1", "STOP pressed", 9) and not again.engage("voice", "heard stop", 10)
    f.save(again)
    kept = start_latch(f.load(), 11)
    assert (kept.engaged, kept.by, kept.reason, kept.since_ns) == (True, "console:v1", "STOP pressed", 9)
    (tmp_path / "r.json").write_text("{not json")
    assert start_latch(f.load(), 12).engaged  # unreadable: engaged


def test_what_moves_names_each_actuator_and_teleop():
    limits = Limits(0.02, 0.01, 0.03, 0.002)
    arm = JointState(stamp_ns=1, names=ARM, position=(0.0,) * 5, velocity=(0.0, 0.3, 0.0, 0.0, 0.0))
    base = Odometry(stamp_ns=1, pose=Pose2D(x_m=0, y_m=0, yaw_rad=0), linear_m_s=0.0, angular_rad_s=0.0)
    teleop = VelocityCommand(stamp_ns=1, linear_m_s=0.2, angular_rad_s=0.0, source="joystick")
    moving = what_moves(limits, arm, base, None, teleop)
    assert len(moving) == 2 and "the arm" in moving[0] and "joystick" in moving[1]
    assert what_moves(limits, None, base, None, None) == []


def test_a_latch_dataclass_clips_what_it_keeps():
    latch = Latch()
    latch.release("x", "y", 1)
    latch.engage("s" * 500, "r" * 5000, 2)
    assert len(latch.by) <= 64 and len(latch.reason) <= 1024


# ------------------------------------------------------------------------------------ the service
async def _state(bus, predicate, timeout_s: float = 10.0) -> SafetyState:
    return await recv_until(bus.subscribe(keys.SAFETY_STATE, policy="latest"), predicate, timeout_s=timeout_s)


async def test_the_safety_service_latches_refuses_releases_that_are_unsafe_and_keeps_the_latch(bus, procs):
    procs.start_safety(release=False)
    await wait_alive(bus, "safety")
    state = await _state(bus, lambda s: True)
    assert state.engaged and state.by == "safety"  # a deployment starts engaged
    released = await request_release(bus, "test", "go")
    assert released.released and not released.state.engaged
    await _state(bus, lambda s: not s.engaged and s.by == "test")

    # an EStop with engaged=False releases nothing; one that engages does
    estop = bus.publisher(keys.ESTOP)
    estop.put(EStop(stamp_ns=now_ns(), engaged=True, source="console:v1", reason="STOP pressed"))
    state = await _state(bus, lambda s: s.engaged)
    assert state.by == "console:v1" and state.reason == "STOP pressed"
    estop.put(EStop(stamp_ns=now_ns(), engaged=False, source="intruder"))
    await asyncio.sleep(0.3)
    assert (await _state(bus, lambda s: True)).engaged

    # a release while teleop says move is refused, naming it; stale requests too
    teleop = bus.publisher(keys.CMD_VEL)
    teleop.put(VelocityCommand(stamp_ns=now_ns(), linear_m_s=0.3, angular_rad_s=0.0, source="joystick"))
    await asyncio.sleep(0.1)
    refused = await request_release(bus, "test", "go")
    assert not refused.released and "teleop" in refused.reason and "joystick" in refused.reason
    teleop.put(VelocityCommand(stamp_ns=now_ns(), linear_m_s=0.0, angular_rad_s=0.0, source="joystick"))
    await asyncio.sleep(0.1)

    # the latch survives a SIGKILL of the safety service: it comes back engaged, by whom it was
    os.kill(procs.safety.pid, signal.SIGKILL)
    procs.start("-m", "services.safety", "--set", f"state_dir={procs.log_dir / 'safety'}", name="safety2")
    state = await _state(bus, lambda s: s.sequence < 5, timeout_s=20)
    assert state.engaged and state.by == "console:v1"

    # an e-stop sample that does not decode engages (after a release), and nothing crashes on a 5,000-character source
    assert (await request_release(bus, "test", "go")).released
    await _state(bus, lambda s: not s.engaged)
    bus.session.put(keys.ESTOP.key(bus.robot), EStop(stamp_ns=now_ns(), engaged=False, source="x").model_dump_json().encode())
    state = await _state(bus, lambda s: s.engaged)
    assert "undecodable" in state.reason
    assert (await request_release(bus, "test", "go")).released
    huge = msgpack.packb(["mg.EStop.v1", {"stamp_ns": now_ns(), "engaged": True, "source": "s" * 5000, "reason": ""}])
    bus.session.put(keys.ESTOP.key(bus.robot), huge)
    state = await _state(bus, lambda s: s.engaged)
    assert "undecodable" in state.reason and "source" in state.reason
    await asyncio.sleep(0.5)
    assert (await _state(bus, lambda s: True)).engaged and not any(p.poll() for p in procs._procs[1:])  # nothing restarted


async def test_motion_obeys_the_latch_and_refuses_stale_future_and_repeated_commands(bus, procs):
    procs.start("-m", "services.sim", "--set", "seed=1", "--set", "lidar_hz=0", name="sim")
    procs.start_safety(release=False)
    motion = procs.start("-m", "services.motion", name="motion")
    await wait_alive(bus, "motion", timeout_s=40)
    states = bus.subscribe(keys.JOINT_STATE, policy="latest")
    first = await states.recv(timeout_s=10)
    start = np.array(first.position[:5])
    commands = bus.publisher(keys.ARM_COMMAND)
    target = tuple(float(x) for x in start + np.array([0.3, 0.0, 0.0, 0.0, 0.0]))

    def command(cid: str, stamp_ns: int | None = None) -> None:
        commands.put(ArmCommand(stamp_ns=stamp_ns if stamp_ns is not None else now_ns(), command_id=cid, mode="joints",
                                joint_target=target, source="test"))

    async def moved(timeout_s: float = 2.0) -> float:
        await asyncio.sleep(timeout_s)
        now = await states.recv(timeout_s=2)
        return float(np.abs(np.array(now.position[:5]) - start).max())

    command("while-engaged")  # engaged at start: refused
    assert await moved(1.5) < 0.01
    assert (await request_release(bus, "test", "go")).released
    command("future", now_ns() + 10_000_000_000)  # stamped 10 s ahead
    command("stale", now_ns() - 5_000_000_000)
    assert await moved(1.5) < 0.01

    # engage, SIGKILL motion, command after its restart: refused (the latch holds)
    bus.publisher(keys.ESTOP).put(EStop(stamp_ns=now_ns(), engaged=True, source="test", reason="drill"))
    await _state(bus, lambda s: s.engaged)
    os.kill(motion.pid, signal.SIGKILL)
    procs.start("-m", "services.motion", name="motion2")
    await asyncio.sleep(1.0)
    await wait_alive(bus, "motion", timeout_s=40)
    command("after-restart")
    assert await moved(1.5) < 0.01

    # released: a fresh command moves; the same id again does not
    assert (await request_release(bus, "test", "go")).released
    await asyncio.sleep(0.3)
    command("go-1")
    assert await moved(3.0) > 0.2
    start = np.array((await states.recv(timeout_s=2)).position[:5])
    target = tuple(float(x) for x in start - np.array([0.3, 0.0, 0.0, 0.0, 0.0]))
    command("go-1")  # a repeated id
    assert await moved(1.5) < 0.01


async def test_a_frozen_safety_service_stops_the_arm_and_nothing_resumes(bus, procs):
    procs.start("-m", "services.sim", "--set", "seed=1", "--set", "lidar_hz=0", name="sim")
    safety = procs.start_safety()
    procs.start("-m", "services.motion", name="motion")
    await wait_alive(bus, "motion", timeout_s=40)
    states = bus.subscribe(keys.JOINT_STATE, policy="latest")
    start = np.array((await states.recv(timeout_s=10)).position[:5])
    target = tuple(float(x) for x in start + np.array([1.2, 0.0, 0.0, 0.0, 0.0]))
    await asyncio.sleep(0.5)
    bus.publisher(keys.ARM_COMMAND).put(ArmCommand(stamp_ns=now_ns(), command_id="long", mode="joints", joint_target=target,
                                                   speed_scale=0.3, source="test"))
    await recv_until(states, lambda s: abs(s.velocity[0]) > 0.05, timeout_s=5)
    os.kill(safety.pid, signal.SIGSTOP)
    try:
        t0 = time.monotonic()
        await recv_until(states, lambda s: abs(s.velocity[0]) < 0.01, timeout_s=5)
        stopped_in = time.monotonic() - t0
        rest = np.array((await states.recv(timeout_s=2)).position[:5])
        assert np.abs(rest - np.array(target)).max() > 0.1, "it finished the move instead of stopping"
    finally:
        os.kill(safety.pid, signal.SIGCONT)
    await _state(bus, lambda s: True)  # the latch is back (released, as it was)
    await asyncio.sleep(1.5)
    later = np.array((await states.recv(timeout_s=2)).position[:5])
    assert np.abs(later - rest).max() < 2e-3, "the arm resumed by itself after the safety service came back"
    assert stopped_in < 5


async def test_the_gripper_refuses_finger_moves_while_stopped(bus, procs):
    procs.start("-m", "services.sim", "--set", "seed=1", "--set", "lidar_hz=0", name="sim")
    procs.start_safety(release=False)
    procs.start("-m", "services.gripper", name="gripper")
    await wait_alive(bus, "gripper", timeout_s=40)
    gripper = bus.subscribe(keys.GRIPPER_STATE, policy="latest")
    await recv_until(gripper, lambda s: not s.faults, timeout_s=15)
    # at rest first: just up, the drive takes the fingers into closed loop where they are, and they
    # settle (the first fault-free state once came while they still moved)
    before = await recv_until(gripper, lambda s: not s.faults and abs(s.velocity_m_s) < 1e-4, timeout_s=10)
    await asyncio.sleep(0.3)
    before = await recv_until(gripper, lambda s: not s.faults and abs(s.velocity_m_s) < 1e-4, timeout_s=10)
    bus.publisher(keys.GRIPPER_COMMAND).put(GripperCommand(stamp_ns=now_ns(), command_id="open-1", mode="position", width_m=0.02, source="test"))
    await asyncio.sleep(1.5)
    after = await gripper.recv(timeout_s=2)
    assert abs(after.width_m - before.width_m) < 0.002, "the fingers moved while the e-stop was engaged"
    assert (await request_release(bus, "test", "go")).released
    await asyncio.sleep(0.3)
    bus.publisher(keys.GRIPPER_COMMAND).put(GripperCommand(stamp_ns=now_ns(), command_id="open-2", mode="position", width_m=0.02, source="test"))
    await recv_until(gripper, lambda s: abs(s.width_m - 0.02) < 0.003, timeout_s=5)
