"""A grasp that misses tries again, end to end in the twin (sim, vision, gripper and motion as
processes): the object moved after the final estimate (the fingers close on nothing), moved under
a finger (the finger lands on it: contact sensed from the joint torques, the arm stops pressing),
and pushed while the arm reaches for it (tracked). Each time it is held in the end, and the
result says how each attempt ended. The twin's truth judges: lifted, not crushed, the press on it
bounded."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from common.bus import keys
from common.bus.action import ActionClient
from common.robot.kinematics import T_base_arm, fk
from common.runtime.clock import bus_clock
from common.schemas import GraspGoal, SegmentationPrompt, SimObjectMotion, SimReset
from tests.support.stack import grasp_stack, object_truth

pytestmark = pytest.mark.slow
SEED, OBJECT, PROMPT = 3, "obj1_block", "the purple block"  # in reach from the start pose


async def _grasp_with(bus, client, on_phase: str, move, profile: str = "normal") -> tuple:
    """A grasp of the block; when the goal reports ``on_phase``, ``move(bus)`` runs once."""
    await bus.query(keys.SIM_RESET, SimReset(seed=SEED))
    await asyncio.sleep(1.5)
    before = await object_truth(bus, OBJECT)
    handle = await client.send_goal(GraspGoal(prompt=SegmentationPrompt(text=PROMPT), profile=profile))
    phases: list[str] = []

    async def follow() -> None:
        async for f in handle.feedback():
            phases.append(f.phase)
            if f.phase == on_phase and phases.count(on_phase) == 1:
                await move(bus)
    follower = asyncio.create_task(follow())
    result = await handle.result(timeout_s=150)
    await asyncio.sleep(0.5)
    follower.cancel()
    return result, before, await object_truth(bus, OBJECT), phases


async def _closing_axis_world(bus) -> np.ndarray:
    """The direction the fingers close along now, horizontal unit (the base stands at the
    world's origin, facing +x: its frame is the world's)."""
    state = await bus.subscribe(keys.JOINT_STATE).recv(timeout_s=2)
    axis = (T_base_arm() @ fk(state.position[:5], "tcp"))[:3, 0]
    return axis / np.linalg.norm(axis[:2])


def _held(result, before, after) -> None:
    assert result.outcome == "succeeded" and result.held, (result.reason, result.attempts)
    assert after.position_m[2] - before.position_m[2] > 0.05 and not after.crushed, after
    assert result.attempts[-1].outcome == "succeeded"


async def test_a_missed_grip_a_finger_on_the_object_and_a_push_are_each_recovered(bus, procs):
    await grasp_stack(bus, procs, seed=SEED, sim_time=True)  # as deployed: a loaded machine's slower twin sets the pace
    client = ActionClient(bus, keys.GRASP, clock_ns=(await bus_clock(bus)).now_ns)

    # 1. moved 5 cm (towards the robot: nothing stands there) as the estimate becomes final: the
    #    fingers close on nothing, verify says so, the arm backs off, the track finds the block
    #    where it is now, and the second attempt holds it
    async def nudge(bus) -> None:
        await bus.query(keys.SIM_OBJECT_MOTION, SimObjectMotion(name=OBJECT, velocity_m_s=(-0.1, 0.0), duration_s=0.5))
    result, before, after, _ = await _grasp_with(bus, client, "pregrasp", nudge)
    _held(result, before, after)
    assert len(result.attempts) >= 2 and result.attempts[0].phase in ("verify", "approach"), result.attempts
    assert after.moved_m > 0.04  # it was moved, and picked where it went

    # 2. moved under a finger as the approach starts: the finger lands on it, the joint torques
    #    say so within a joint-state period or two, the arm holds where it is measured (it stops
    #    pressing) and backs off; with the fragile profile the fingers go down past its top slowly
    async def under_a_finger(bus) -> None:
        axis = await _closing_axis_world(bus)
        axis = axis if axis[1] < 0 else -axis  # to the right: the black block stands 2.5 cm to its left
        await bus.query(keys.SIM_OBJECT_MOTION, SimObjectMotion(name=OBJECT, velocity_m_s=tuple((0.1 * axis[:2]).tolist()), duration_s=0.4))
    result, before, after, _ = await _grasp_with(bus, client, "pregrasp", under_a_finger, profile="fragile")
    _held(result, before, after)
    assert any("contact on the way down" in a.reason for a in result.attempts[:-1]), result.attempts
    # compliant (torque caps) while sensing, and slow (the fragile profile's fragile_approach_scale):
    # 10-12 N at the impact (the 10 ms mean), against 29-32 N at the approach's full speed and
    # ~52 N from the stiff servos before; what is held after it is the caps' few newtons
    assert after.peak_press_n < 20.0, after.peak_press_n

    # 3. pushed 4 cm at 4 cm/s while the arm reaches the pre-grasp pose: tracked, and held
    async def push(bus) -> None:
        await bus.query(keys.SIM_OBJECT_MOTION, SimObjectMotion(name=OBJECT, velocity_m_s=(-0.04, 0.0), duration_s=1.0))
    result, before, after, phases = await _grasp_with(bus, client, "execute", push)
    _held(result, before, after)
    assert after.moved_m > 0.03



async def test_a_target_the_tracker_loses_while_the_arm_reaches_is_looked_for_again_and_held(bus, procs):
    """The tracker reports the target lost as the arm sets off (here the test speaks for it, on
    vision's key, beside vision's own updates: the twin cannot move an object faster than the
    tracker follows): the arm stops, goes back to the look pose, sees the block afresh and holds
    it on the next attempt. Lost is a miss to retry, also while the arm is still stopping."""
    await grasp_stack(bus, procs, seed=SEED, sim_time=True)  # as deployed: a loaded machine's slower twin sets the pace
    client = ActionClient(bus, keys.GRASP, clock_ns=(await bus_clock(bus)).now_ns)
    tracks = bus.subscribe(keys.TRACK, policy="latest")

    async def lose(bus) -> None:
        real = await tracks.recv(timeout_s=2)
        lost = real.model_copy(update={"lost": True, "mask": None, "box": None, "age_ms": 200.0, "confidence": 0.1})
        publisher = bus.publisher(keys.TRACK)
        for _ in range(80):  # 0.4 s at 200 Hz, against vision's 30 Hz of fresh updates
            publisher.put(lost.model_copy(update={"stamp_ns": real.stamp_ns + 1}))
            await asyncio.sleep(0.005)
    result, before, after, _ = await _grasp_with(bus, client, "execute", lose)
    _held(result, before, after)
    assert result.attempts[0].outcome == "lost_target" and result.attempts[0].phase == "execute", result.attempts
    assert "the tracker lost" in result.attempts[0].reason
