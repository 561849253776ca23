"""The grasp action end to end in the twin, through the bus: sim, vision, gripper and motion as
separate processes. A prompted object is picked up (held, lifted, not crushed); a prompt that
matches nothing and a target out of reach end cleanly with the reason (and the standoff pose);
a cancel and a killed vision service stop the arm in a controlled way, and it stays stopped."""

from __future__ import annotations

import asyncio
import os
import signal

import numpy as np
import pytest

from common.bus import keys
from common.bus.action import ActionClient
from common.robot import ROBOT
from common.runtime.clock import bus_clock
from common.schemas import GraspGoal, SegmentationPrompt
from tests.support.stack import grasp_stack, object_truth, wait_alive

pytestmark = pytest.mark.slow
PHASES = ["locate", "ik", "plan", "precheck", "execute", "pregrasp", "approach", "grasp", "verify", "lift", "done"]


async def _feedback_until(handle, phase: str, timeout_s: float = 30.0) -> None:
    async with asyncio.timeout(timeout_s):
        async for f in handle.feedback():
            if f.phase == phase:
                return
    raise AssertionError(f"the goal ended before {phase}")


async def test_a_prompted_object_is_picked_up(bus, procs):
    await grasp_stack(bus, procs, seed=3)
    before = await object_truth(bus, "obj1_block")  # the purple block, in reach
    handle = await ActionClient(bus, keys.GRASP).send_goal(GraspGoal(prompt=SegmentationPrompt(text="the purple block"), profile="normal"))
    phases = []

    details = []
    states = bus.subscribe(keys.JOINT_STATE, policy="latest")
    closing_at = []  # the arm's fastest joint when the fingers start to close

    async def follow() -> None:
        async for f in handle.feedback():
            if not phases or phases[-1] != f.phase:
                phases.append(f.phase)
                if f.phase == "grasp":
                    closing_at.append(max(map(abs, (await states.recv(timeout_s=2)).velocity[:5])))
            details.append((f.phase, f.detail))
    follower = asyncio.create_task(follow())
    result = await handle.result(timeout_s=90)
    await asyncio.sleep(0.3)
    follower.cancel()
    assert result.outcome == "succeeded" and result.held, (result.phase, result.reason, result.attempts)
    assert phases == PHASES, details  # each phase once, in order; locate may report twice:
    locates = [detail for phase, detail in details if phase == "locate"]
    assert len(locates) == 1 or (len(locates) == 2 and "looking at it" in locates[1]), locates  # the camera turned to a target at the view's edge
    assert closing_at and closing_at[0] < 0.1, closing_at  # the fingers close on an arm at rest (it trailed the approach at 0.2-0.4 rad/s)
    await asyncio.sleep(1.0)
    after = await object_truth(bus, "obj1_block")
    assert after.position_m[2] - before.position_m[2] > 0.07  # lifted 10 cm with the arm
    assert not after.crushed
    state = await bus.subscribe(keys.GRIPPER_STATE).recv(timeout_s=2)
    assert state.holding and state.width_m > 0.02


async def test_what_cannot_be_grasped_ends_with_the_reason_and_a_cancel_stops_the_arm(bus, procs):
    await grasp_stack(bus, procs, seed=2)
    client = ActionClient(bus, keys.GRASP)
    nothing = await (await client.send_goal(GraspGoal(prompt=SegmentationPrompt(text="the green ball")))).result(timeout_s=30)
    assert nothing.outcome == "lost_target" and nothing.phase == "locate" and "vision could not segment" in nothing.reason
    # top-down only: tilted, the arm reaches it (no base here to bring it into the top-down reach)
    far = await (await client.send_goal(GraspGoal(prompt=SegmentationPrompt(text="the white block"), approach="top"))).result(timeout_s=30)
    assert far.outcome == "out_of_reach" and far.standoff is not None and not far.held, far.reason
    assert far.standoff.x_m > 0.0  # the base should come closer

    states = bus.subscribe(keys.JOINT_STATE, policy="latest")
    handle = await client.send_goal(GraspGoal(prompt=SegmentationPrompt(text="the blue cube")))
    await _feedback_until(handle, "execute")
    await asyncio.sleep(0.3)  # under way
    assert (await handle.cancel("test")).accepted
    result = await handle.result(timeout_s=10)
    assert result.outcome == "canceled" and result.phase == "execute"
    await _assert_stopped_and_stays(states)


async def test_a_killed_vision_service_stops_the_arm_and_it_does_not_resume(bus, procs):
    running = await grasp_stack(bus, procs, seed=3)
    states = bus.subscribe(keys.JOINT_STATE, policy="latest")
    handle = await ActionClient(bus, keys.GRASP).send_goal(GraspGoal(prompt=SegmentationPrompt(text="the purple block")))
    await _feedback_until(handle, "execute")
    await asyncio.sleep(0.3)
    os.kill(running["vision"].pid, signal.SIGKILL)
    result = await handle.result(timeout_s=10)
    assert result.outcome == "failed" and "vision service is gone" in result.reason
    await _assert_stopped_and_stays(states)


async def _assert_stopped_and_stays(states) -> None:
    """Within 1.5 s of the stop the arm is at rest, and it does not move again by itself."""
    # The arm's time is the twin's (its states' stamps): on a loaded machine the twin runs behind
    # the wall clock and plays the halt's setpoints late. At rest: still for 0.3 s running (a
    # state taken as the arm gets under way, its velocity still near zero, is not a rest).
    state = await states.recv(timeout_s=2)
    deadline_ns, still_since_ns = state.stamp_ns + int(1.5e9), None
    while True:
        if np.abs(state.velocity[: len(ROBOT.joints)]).max() < 0.01:  # at rest (the servos settle within 0.6 deg/s)
            still_since_ns = state.stamp_ns if still_since_ns is None else still_since_ns
            if state.stamp_ns - still_since_ns >= int(0.3e9):
                break
        else:
            still_since_ns = None
        assert state.stamp_ns < deadline_ns, f"still moving 1.5 s after the stop: {state.velocity}"
        state = await states.recv(timeout_s=2)
    rest = np.array(state.position[: len(ROBOT.joints)])
    await asyncio.sleep(1.5)
    later = await states.recv(timeout_s=2)
    assert np.abs(np.array(later.position[: len(ROBOT.joints)]) - rest).max() < 2e-3


async def test_an_object_out_of_reach_is_picked_up_after_the_base_brings_it_close(bus, procs):
    """The robot stands 0.3 m back from where it could reach; the grasp asks the base to approach
    the tracked object (the paper's tracking-guided navigation), then picks it up."""
    from common.schemas import LocalizeRequest, Pose2D, PromptPoint, SimReset
    from services.sim.truth import view, visible_objects

    await grasp_stack(bus, procs, seed=0, lidar=True, sim_time=True)  # the base checks the twin's stamps: all on its clock
    procs.start("-m", "services.base", "--set", "use_sim_time=true", name="base")
    await wait_alive(bus, "base", timeout_s=40)
    back = Pose2D(x_m=-0.3, y_m=0.0, yaw_rad=0.0)
    await bus.query(keys.SIM_RESET, SimReset(seed=0, base_pose=back))
    assert (await bus.query(keys.BASE_LOCALIZE, LocalizeRequest(pose=back, reset_map=True))).accepted
    await asyncio.sleep(2.0)
    _, _, geoms, twin = view(0, settle_steps=300, base_pose=(back.x_m, back.y_m, back.yaw_rad))
    x, y = next(click for obj, _, click in visible_objects(twin, geoms) if obj.name == "obj2_cube")
    before = await object_truth(bus, "obj2_cube")
    start = await bus.subscribe(keys.SIM_TRUTH).recv(timeout_s=5)
    handle = await ActionClient(bus, keys.GRASP, clock_ns=(await bus_clock(bus)).now_ns).send_goal(GraspGoal(prompt=SegmentationPrompt(points=(PromptPoint(x_px=x, y_px=y),))))
    phases = []

    async def follow() -> None:
        async for f in handle.feedback():
            if not phases or phases[-1] != f.phase:  # a phase reported again (the camera turned to the target) counts once
                phases.append(f.phase)
    follower = asyncio.create_task(follow())
    result = await handle.result(timeout_s=150)
    await asyncio.sleep(0.5)
    follower.cancel()
    assert result.outcome == "succeeded" and result.held, (result.phase, result.reason, result.attempts)
    assert phases[:3] == ["locate", "ik", "approach_base"] and phases[-1] == "done"
    end = await bus.subscribe(keys.SIM_TRUTH).recv(timeout_s=5)
    assert end.base_position_m[0] - start.base_position_m[0] > 0.15  # the base drove closer
    after = await object_truth(bus, "obj2_cube")
    assert after.position_m[2] - before.position_m[2] > 0.05 and not after.crushed
