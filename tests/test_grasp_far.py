"""A far target out of view, end to end in the twin (sim with its lidar, base, vision, gripper and
motion as processes, on the twin's clock): the robot starts 1.2 m from the red cube, turned away
from it so that the wrist camera does not see it. The text prompt matches nothing in view, so the
grasp searches (arm look poses to each side, then base turns), finds the cube, turns the base to
it, drives up guided by the track and picks it up. The twin's truth judges."""

from __future__ import annotations

import asyncio
import math

import pytest

from common.bus import keys
from common.bus.action import ActionClient
from common.runtime.clock import bus_clock
from common.schemas import GraspGoal, LocalizeRequest, Pose2D, SegmentationPrompt, SimReset
from tests.support.stack import grasp_stack, object_truth, wait_alive

pytestmark = pytest.mark.slow
START = Pose2D(x_m=-0.7, y_m=-0.1, yaw_rad=1.2)  # the cube 1.2 m ahead-right, 69 degrees off the camera's axis


async def test_a_far_target_out_of_view_is_searched_for_driven_to_and_picked_up(bus, procs):
    from services.sim.truth import view, visible_objects

    _, _, geoms, twin = view(0, settle_steps=300, base_pose=(START.x_m, START.y_m, START.yaw_rad))
    assert "obj3_cube" not in {obj.name for obj, _, _ in visible_objects(twin, geoms, min_px=1)}  # out of view, as meant
    await grasp_stack(bus, procs, seed=0, lidar=True, sim_time=True, motion=("--set", "search=true"))
    procs.start("-m", "services.base", "--set", "use_sim_time=true", name="base")
    await wait_alive(bus, "base", timeout_s=40)
    await bus.query(keys.SIM_RESET, SimReset(seed=0, base_pose=START))
    assert (await bus.query(keys.BASE_LOCALIZE, LocalizeRequest(pose=START, reset_map=True))).accepted
    await asyncio.sleep(2.0)
    before = await object_truth(bus, "obj3_cube")
    start = await bus.subscribe(keys.SIM_TRUTH).recv(timeout_s=5)
    handle = await ActionClient(bus, keys.GRASP, clock_ns=(await bus_clock(bus)).now_ns).send_goal(
        GraspGoal(prompt=SegmentationPrompt(text="the red cube")))
    details: list[tuple[str, str]] = []

    async def follow() -> None:
        async for f in handle.feedback():
            details.append((f.phase, f.detail))
    follower = asyncio.create_task(follow())
    result = await handle.result(timeout_s=240)
    await asyncio.sleep(0.5)
    follower.cancel()
    assert result.outcome == "succeeded" and result.held, (result.phase, result.reason, result.attempts, details[-5:])
    assert any(phase == "locate" and "searching for the prompt" in detail for phase, detail in details)  # the operator sees the search
    assert "approach_base" in [phase for phase, _ in details]
    end = await bus.subscribe(keys.SIM_TRUTH).recv(timeout_s=5)
    assert math.dist(end.base_position_m[:2], start.base_position_m[:2]) > 0.3  # the base drove to it
    after = await object_truth(bus, "obj3_cube")
    assert after.position_m[2] - before.position_m[2] > 0.05 and not after.crushed
