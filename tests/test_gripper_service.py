"""The gripper service as deployed in the twin: sim and gripper processes, commands and state on
the bus, the emulated ODrive inside the gripper process; a stale command refused; the twin going
away is a fault named in the heartbeat, and only a new command re-arms the gripper."""

from __future__ import annotations

import asyncio
import os
import signal
import time

import pytest

from common.bus import keys, now_ns
from common.schemas import GripperCommand
from tests.support.stack import recv_until, wait_alive

pytestmark = pytest.mark.slow


async def _health(bus, predicate, timeout_s: float = 5.0):
    beats = bus.subscribe(keys.HEARTBEAT, service="gripper", instance="*", policy="fifo")
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        beat = await beats.recv(timeout_s=timeout_s)
        if predicate(beat):
            return beat
    raise TimeoutError("no such gripper heartbeat")


async def test_gripper_service_in_the_twin(bus, procs):
    states = bus.subscribe(keys.GRIPPER_STATE, policy="fifo", depth=1024)
    commands = bus.publisher(keys.GRIPPER_COMMAND)
    sim = procs.start("-m", "services.sim", "--set", "seed=3", "--set", "camera_hz=0", name="sim")
    procs.start("-m", "services.gripper", "--set", "heartbeat_period_s=0.2", name="gripper")
    await wait_alive(bus, "sim", timeout_s=30)
    await wait_alive(bus, "gripper", timeout_s=30)

    def send(mode: str, n: int, **fields) -> None:
        commands.put(GripperCommand(stamp_ns=now_ns(), command_id=f"c{n}", mode=mode, **fields))

    await recv_until(states, lambda s: not s.faults, timeout_s=10)
    send("position", 1, width_m=0.05)
    await recv_until(states, lambda s: s.phase == "idle" and abs(s.width_m - 0.05) < 0.002)
    t0, n = time.monotonic(), 0
    while time.monotonic() - t0 < 1.0:  # a steady stream (its rate is measured in bench/gripper.py)
        await states.recv(timeout_s=1)
        n += 1
    assert n > 50
    commands.put(GripperCommand(stamp_ns=now_ns() - 5_000_000_000, command_id="old", mode="open"))
    beat = await _health(bus, lambda b: "commands refused" in b.detail)
    assert "stale" in beat.detail

    os.kill(sim.pid, signal.SIGKILL)  # the twin (the motor's encoder) goes away
    beat = await _health(bus, lambda b: b.state == "fault")
    assert "axis_encoder_failed" in beat.detail
    fault = await recv_until(states, lambda s: s.phase == "fault")
    assert "axis_encoder_failed" in fault.faults

    procs.start("-m", "services.sim", "--set", "seed=3", "--set", "camera_hz=0", name="sim2")
    await wait_alive(bus, "sim", timeout_s=30)
    await asyncio.sleep(1.0)
    still = await states.recv(timeout_s=2)
    assert still.phase == "fault"  # the encoder is back; the latched error waits for a command
    send("open", 2)
    opened = await recv_until(states, lambda s: s.phase == "idle" and s.width_m > 0.08 and not s.faults, timeout_s=6)
    assert opened.current_setpoint_a == 0.0
    await _health(bus, lambda b: b.state == "ready")
