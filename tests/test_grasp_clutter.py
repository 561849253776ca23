"""A pick from a cluttered table, end to end in the twin (sim, vision, gripper and motion as
processes): the clutter layout of a seed (6-10 objects, pairs of them in contact), the object
pointed out by a click where a person would click it in the wrist view. The grasp measures the
room beside the object for the fingers (the track's ``clear_m``) and says in its plan how it set
the fingers. The twin's truth judges: the object is up and not crushed, and no neighbour moved
more than 2 cm."""

from __future__ import annotations

import asyncio
import math

import pytest

from common.bus import keys
from common.bus.action import ActionClient
from common.schemas import GraspGoal, PromptPoint, SegmentationPrompt, SimReset
from services.sim.truth import view, visible_objects
from tests.support.stack import grasp_stack

pytestmark = pytest.mark.slow
SEED, OBJECT = 0, "obj0_cube"
"""An orange cube with a green egg 2.2 mm beside it, in reach from the start pose. (The white can
of this scene, 1.4 mm from a block, is held too, but the block moves 1.8-2.3 cm with it.)"""


async def test_a_pick_from_a_cluttered_table_leaves_its_neighbours_in_place(bus, procs):
    await grasp_stack(bus, procs, seed=SEED)
    await bus.query(keys.SIM_RESET, SimReset(seed=SEED, layout="clutter"))
    await asyncio.sleep(1.5)
    _, _, geoms, twin = view(SEED, layout="clutter")
    x, y = {obj.name: click for obj, _, click in visible_objects(twin, geoms)}[OBJECT]
    before = {o.name: o for o in (await bus.subscribe(keys.SIM_TRUTH).recv(timeout_s=5)).objects}
    assert len(before) >= 6
    client = ActionClient(bus, keys.GRASP)
    handle = await client.send_goal(GraspGoal(prompt=SegmentationPrompt(points=(PromptPoint(x_px=x, y_px=y),)), profile="normal"))
    plans: list[str] = []

    async def follow() -> None:
        async for f in handle.feedback():
            if f.phase == "plan":
                plans.append(f.detail)
    follower = asyncio.create_task(follow())
    result = await handle.result(timeout_s=150)
    await asyncio.sleep(0.5)
    follower.cancel()
    assert result.outcome == "succeeded" and result.held, (result.reason, result.attempts, plans)
    after = {o.name: o for o in (await bus.subscribe(keys.SIM_TRUTH).recv(timeout_s=5)).objects}
    assert after[OBJECT].position_m[2] - before[OBJECT].position_m[2] > 0.05 and not after[OBJECT].crushed
    moved = {n: math.dist(after[n].position_m[:2], o.position_m[:2]) for n, o in before.items() if n != OBJECT}
    assert max(moved.values()) < 0.02, moved  # the neighbours stay in place
    assert plans and all("across the" in p for p in plans), plans  # the plan says how the fingers were set
