"""The benchmarks' independent judge of what can be picked (``bench/judge.py::pickable``): ground
truth and the robot description only, so the objects a benchmark counts are not chosen by the
planner it scores."""

from __future__ import annotations

import dataclasses

import pytest

from bench.judge import pickable
from common.robot.description import ROBOT
from services.sim.scene import make_scene
from tests.support.rooms import room_obstacles


@pytest.fixture(scope="module")
def room0():
    return room_obstacles(0)


def _moved(obj, **fields):
    return dataclasses.replace(obj, **fields)


def test_the_reasons_an_object_is_not_counted(room0):
    cube = make_scene(0).objects[0]
    assert pickable(0, cube, room0).pickable
    wide = _moved(cube, half_size_m=(0.05, 0.046, 0.03))  # 92 mm across its narrow side: wider than the open fingers
    verdict = pickable(0, wide, room0)
    assert not verdict.pickable and verdict.reason.startswith("too wide") and f"{ROBOT.gripper.max_width_m * 1000:.0f} mm" in verdict.reason
    flat = _moved(cube, half_size_m=(0.03, 0.03, 0.004))
    assert pickable(0, flat, room0).reason.startswith("too flat")
    high = _moved(cube, position_m=(0.6, 0.0, 1.6))
    assert pickable(0, high, room0).reason.startswith("out of the arm's reach")
    outside = _moved(cube, position_m=(6.5, 0.0, 0.03))  # behind the front wall: no base pose in the room reaches it
    assert pickable(0, outside, room0).reason == "no free base pose within the arm's reach (walls, furniture)"


def test_the_base_pose_it_finds_is_free_and_within_reach(room0):
    import math

    from bench.judge import _footprint_free

    g, occupied = room0
    for obj in make_scene(0).objects:
        verdict = pickable(0, obj, room0)
        assert verdict.pickable and verdict.base_pose is not None, verdict.reason
        x, y, yaw = verdict.base_pose
        assert _footprint_free(g, occupied, x, y, yaw, ROBOT.base.length_m / 2, ROBOT.base.width_m / 2)
        arm = (x + ROBOT.base.arm_mount_xyz_m[0] * math.cos(yaw), y + ROBOT.base.arm_mount_xyz_m[0] * math.sin(yaw))
        assert math.dist(arm, obj.position_m[:2]) < ROBOT.reach_m  # the arm's axis within reach of it, horizontally


def test_an_object_boxed_in_by_its_neighbours_is_not_counted_and_one_beside_a_single_neighbour_is(room0):
    """The fingers need room on both sides along some closing direction: a cube with blocks
    touching two opposite faces still closes across the other two; with all four faces touched,
    it is boxed in."""
    import math

    from bench.judge import closing_directions

    cube = _moved(make_scene(0).objects[0], position_m=(0.5, 0.0, 0.4), yaw_rad=0.0, half_size_m=(0.03, 0.03, 0.03))
    side = 0.03 + 0.002 + 0.02  # a 4 cm block 2 mm from each face

    def block(x: float, y: float):
        return _moved(cube, name=f"block_{x:.2f}_{y:.2f}", position_m=(0.5 + x, y, 0.4), half_size_m=(0.02, 0.02, 0.03))

    assert [round(math.degrees(a)) % 180 for a in closing_directions(cube)] == [0, 90]
    two = (block(side, 0.0), block(-side, 0.0))  # on the +x and -x faces
    assert [round(math.degrees(a)) % 180 for a in closing_directions(cube, two)] == [90]  # across y
    assert pickable(0, cube, room0, neighbours=two).pickable
    four = (*two, block(0.0, side), block(0.0, -side))
    assert closing_directions(cube, four) == []
    assert pickable(0, cube, room0, neighbours=four).reason.startswith("boxed in")


@pytest.mark.parametrize("layout", ["spread", "clutter"])
def test_fewer_than_a_tenth_of_the_objects_of_seeds_0_to_9_are_excluded(layout):
    """The issue's bound on the benchmark's denominator: what is left out must be the exception."""
    excluded, total = [], 0
    for seed in range(10):
        room = room_obstacles(seed)
        objects = make_scene(seed, layout=layout).objects
        for obj in objects:
            total += 1
            neighbours = tuple(o for o in objects if o is not obj) if layout == "clutter" else ()
            verdict = pickable(seed, obj, room, neighbours=neighbours)
            if not verdict.pickable:
                excluded.append((seed, obj.name, verdict.reason))
    assert total == {"spread": 38, "clutter": 75}[layout]
    assert len(excluded) < 0.1 * total, excluded
