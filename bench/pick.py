"""Pick up whatever is pointed at: every object of every scene of ``--seeds``, one at a time.

For each object the twin's world is rebuilt (the robot at its start pose) and the object is
pointed out as a person would: a click on its most interior pixel in the wrist view where it is
visible (the twin's truth), else by text (its colour and kind: "the orange cube"), searched for
where nothing in view matches (the motion service runs with ``search=true`` in every mode). One
grasp goal, base motion allowed, the force profile by kind (``bench/gripper.py``'s). The twin's ground truth
decides: held, 5 cm up or more after the lift, not crushed, not dropped.

What counts: every object, unless the independent judge (``bench/judge.py::pickable``: ground
truth and the robot description, not the code under test) shows this gripper cannot pick it from
any base pose in its room; those are listed in ``excluded`` with the reason.

Last line, one JSON object: ``pick_success_rate`` over the counted objects (target >= 0.9), and by
category: ``in_reach_success_rate`` (in the arm's reach band from the start pose, by the judge's
geometry; target >= 0.97), ``needs_base``, ``dark`` (black), ``small`` (narrow side under 45 mm),
``fragile`` (the fragile profile), ``clicked`` and ``text`` (how it was pointed out); ``excluded``
with ``excluded_count``, ``crushed`` (targets and the neighbours a pick crushed: each trial's
``neighbours_crushed``), ``dropped``, ``seconds_per_pick`` p50, ``attempts_mean``
(a miss is retried by the motion service), ``neighbours_moved`` (the share of picks that moved
another object more than 2 cm), ``wrong_object_lifted`` (picks that brought up another object
than the one pointed at: the twin's truth, each trial's ``lifted_object``), ``peak_press_n_max``
(the hardest the robot pressed on a target), ``peak_squeeze_n_max`` (the hardest one pad squeezed one), and every trial. ``--moving``: each object is
pushed 3-10 cm at 2-5 cm/s in a random direction, starting at a random phase between locate and
approach (``push_for``: reproducible per object);
then ``moving_success_rate`` (target >= 0.85). ``--clutter``: the scenes' cluttered layout (6-10
objects on the table's near part, about half set 0.5-4 mm beside another: ``make_scene``'s
``layout="clutter"``); an object that no closing direction leaves both fingers room beside is
excluded as boxed in (the judge's ``closing_directions``, true outlines); then
``clutter_success_rate`` (target >= 0.85) with ``neighbours_moved`` (target <= 0.05). ``--far``:
each pick starts 0.8-1.5 m from the object, turned up to 90 degrees from facing it, where the
base can stand and turn (``bench.judge.far_start``, drawn reproducibly per object); the object is
clicked if the wrist view from there shows it, else named by text and searched for; then ``far_success_rate`` (target >= 0.9), also split by
``far_in_view`` and ``far_out_of_view``.
Usage: ``.venv/bin/python bench/pick.py [--seeds 0-9] [--moving] [--clutter] [--far] [--max-picks N] [--objects NAME,...]``
(``--objects``: only those objects of each scene, to rerun a failed pick; not a measure).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from tests.support.stack import wait_alive  # noqa: E402

SMALL_M = 0.045
DARK = {"black"}


def in_reach_at_start(obj, start: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> bool:
    """The object within the arm's reach (top-down or tilted) from the start pose (x, y, yaw;
    world: the origin, facing +x, unless ``--far``), by the judge's geometry
    (``bench.judge.grasp_reach_m``): no base motion needed."""
    from bench.judge import grasp_reach_m
    from common.robot.description import ROBOT

    far = grasp_reach_m(obj.position_m[2] + obj.half_size_m[2])
    x, y, yaw = start
    mount = ROBOT.base.arm_mount_xyz_m[0]
    return far is not None and math.dist((x + mount * math.cos(yaw), y + mount * math.sin(yaw)), obj.position_m[:2]) <= far


def parse_seeds(text: str) -> list[int]:
    a, _, b = text.partition("-")
    return list(range(int(a), int(b or a) + 1))


PUSH_PHASES = ("ik", "execute", "pregrasp")
"""A moving target starts moving when the goal reports one of these (between locate and approach)."""


def push_for(seed: int, index: int) -> dict:
    """The push of object ``index`` of scene ``seed`` in a ``--moving`` run, drawn reproducibly:
    3-10 cm at 2-5 cm/s in any direction, starting at a random phase and delay."""
    rng = np.random.default_rng(1000 * seed + index)
    distance, speed, angle = rng.uniform(0.03, 0.10), rng.uniform(0.02, 0.05), rng.uniform(-math.pi, math.pi)
    return {"phase": str(rng.choice(PUSH_PHASES)), "delay_s": float(rng.uniform(0.0, 0.8)), "distance_m": float(distance),
            "velocity_m_s": (float(speed * math.cos(angle)), float(speed * math.sin(angle))), "duration_s": float(distance / speed)}


def far_start_for(seed: int, index: int, obj, room) -> tuple[float, float, float] | None:
    """The start of object ``index`` of scene ``seed`` in a ``--far`` run, drawn reproducibly
    (``bench.judge.far_start``: 0.8-1.5 m from it, turned up to 90 degrees from facing it)."""
    from bench.judge import far_start

    return far_start(seed, obj, np.random.default_rng(2000 * seed + index), room)


async def picks(seeds: list[int], max_picks: int | None, moving: bool = False, clutter: bool = False,
                far: bool = False, only: set[str] | None = None) -> tuple[list[dict], list[dict]]:
    from bench.gripper import PROFILE
    from bench.judge import pickable
    from bench.stack import pick_once, router_and
    from common.bus import Bus, BusConfig, keys
    from common.bus.action import ActionClient
    from common.runtime.clock import bus_clock
    from common.schemas import PromptPoint, SegmentationPrompt, SimObjectMotion
    from services.sim.truth import view, visible_objects
    from tests.support.rooms import room_obstacles

    trials: list[dict] = []
    excluded: list[dict] = []
    layout = "clutter" if clutter else "spread"
    services = [["services.sim", "--set", f"seed={seeds[0]}", "--set", f"layout={layout}"], ["services.base"], ["services.vision"], ["services.gripper"],
                ["services.motion", "--set", "search=true"]]  # a target out of view is searched for (in clutter, one hidden behind others)
    with router_and(*services, sim_time=True) as (port, _):  # as a sim deployment: a loaded machine's slower twin sets the pace
        async with await Bus.open(BusConfig(robot="bench", connect=(f"tcp/127.0.0.1:{port}",)), retry_until_s=10) as bus:
            for name in ("sim", "base", "vision", "gripper", "motion"):
                await wait_alive(bus, name, timeout_s=60)
            client = ActionClient(bus, keys.GRASP, clock_ns=(await bus_clock(bus)).now_ns)
            truth = bus.subscribe(keys.SIM_TRUTH, policy="latest")
            for seed in seeds:
                _, _, geoms, twin = view(seed, layout=layout)
                clicks = {obj.name: click for obj, _, click in visible_objects(twin, geoms)}
                room = room_obstacles(seed)
                for index, obj in enumerate(twin.spec.objects):
                    if only is not None and obj.name not in only:
                        continue
                    neighbours = tuple(o for o in twin.spec.objects if o is not obj) if clutter else ()
                    verdict = pickable(seed, obj, room, neighbours=neighbours)
                    if not verdict.pickable:
                        excluded.append({"seed": seed, "object": obj.name, "reason": verdict.reason})
                        print(f"bench/pick: excluded {seed} {obj.name}: {verdict.reason}", file=sys.stderr, flush=True)
                        continue
                    if max_picks is not None and len(trials) >= max_picks:
                        break
                    start = (0.0, 0.0, 0.0)
                    in_view = clicks
                    if far:
                        drawn = far_start_for(seed, index, obj, room)
                        if drawn is None:
                            excluded.append({"seed": seed, "object": obj.name, "reason": "no free far start pose in the room"})
                            continue
                        start = drawn
                        _, _, far_geoms, far_twin = view(seed, layout=layout, base_pose=start)
                        in_view = {o.name: click for o, _, click in visible_objects(far_twin, far_geoms)}
                    if obj.name in in_view:
                        x, y = in_view[obj.name]
                        prompt, how = SegmentationPrompt(points=(PromptPoint(x_px=x, y_px=y),)), "clicked"
                    else:
                        prompt, how = SegmentationPrompt(text=f"the {obj.color} {obj.kind}"), "text"
                    push, on_feedback = None, None
                    if moving:
                        push = push_for(seed, index)
                        started: list[bool] = []

                        async def on_feedback(feedback, push=push, name=obj.name, started=started) -> None:
                            if feedback.phase == push["phase"] and not started:
                                started.append(True)
                                await asyncio.sleep(push["delay_s"])
                                await bus.query(keys.SIM_OBJECT_MOTION, SimObjectMotion(
                                    name=name, velocity_m_s=push["velocity_m_s"], duration_s=push["duration_s"]))
                    try:
                        pick = await pick_once(bus, client, truth, seed, obj.name, prompt, PROFILE[obj.kind], on_feedback=on_feedback,
                                               base=True, layout=layout, base_pose=start)
                    except Exception as exc:  # the twin did not rebuild, or gave no truth: a failed pick, recorded, and on to the next
                        pick = {"success": False, "outcome": "error", "phase": "", "reason": f"{type(exc).__name__}: {exc}"[:160],
                                "held": False, "lifted_m": 0.0, "crushed": False, "seconds": 0.0, "attempts": 1, "attempt_ends": [],
                                "peak_press_n": 0.0, "peak_squeeze_n": 0.0, "moved_m": 0.0, "neighbours_moved_m": 0.0, "neighbours_crushed": [],
                                "lifted_object": None}
                    hx, hy, _ = obj.half_size_m
                    trials.append({
                        "seed": seed, "object": obj.name, "what": f"{obj.color} {obj.kind}", "how": how,
                        "in_reach": in_reach_at_start(obj, start), "start": [round(v, 3) for v in start], "dark": obj.color in DARK, "small": 2 * min(hx, hy) < SMALL_M,
                        "fragile": PROFILE[obj.kind] == "fragile", **pick,
                        # held, and the target not up: dropped, unless another object was what came up
                        "dropped": pick["held"] and pick["lifted_m"] < 0.02 and pick["lifted_object"] in (None, obj.name),
                        "push": push})
                    print(f"bench/pick: {json.dumps(trials[-1])}", file=sys.stderr, flush=True)
    return trials, excluded


def rate(trials: list[dict], key: str | None = None, value: object = True) -> float | None:
    chosen = [t for t in trials if key is None or t[key] == value]
    return round(sum(t["success"] for t in chosen) / len(chosen), 3) if chosen else None


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", default="0-9", help="scenes, A-B")
    parser.add_argument("--max-picks", type=int, default=None, help="stop after this many picks (a smoke run)")
    parser.add_argument("--moving", action="store_true", help="every object is pushed 3-10 cm at 2-5 cm/s during its grasp")
    parser.add_argument("--clutter", action="store_true", help="cluttered tables: 6-10 objects, some in contact")
    parser.add_argument("--far", action="store_true", help="each pick starts 0.8-1.5 m from the object, turned up to 90 degrees from it")
    parser.add_argument("--objects", default=None, help="only these objects of each scene, by name (obj0_cube,obj2_ball): a rerun of some picks, not a measure")
    args = parser.parse_args()
    seeds = parse_seeds(args.seeds)
    only = set(args.objects.split(",")) if args.objects else None
    trials, excluded = asyncio.run(picks(seeds, args.max_picks, args.moving, args.clutter, args.far, only))
    counted = len(trials) + len(excluded)
    report = {
        "pick_success_rate": rate(trials), "picks": len(trials),
        "in_reach_success_rate": rate(trials, "in_reach"), "needs_base_success_rate": rate(trials, "in_reach", False),
        "dark_success_rate": rate(trials, "dark"), "small_success_rate": rate(trials, "small"), "fragile_success_rate": rate(trials, "fragile"),
        "clicked_success_rate": rate(trials, "how", "clicked"), "text_success_rate": rate(trials, "how", "text"),
        "excluded": excluded, "excluded_count": len(excluded), "excluded_fraction": round(len(excluded) / counted, 3) if counted else None,
        "moving_success_rate": rate(trials) if args.moving else None,
        "clutter_success_rate": rate(trials) if args.clutter else None,
        "far_success_rate": rate(trials) if args.far else None,
        "far_in_view_success_rate": rate(trials, "how", "clicked") if args.far else None,
        "far_out_of_view_success_rate": rate(trials, "how", "text") if args.far else None,
        "crushed": sum(t["crushed"] + len(t["neighbours_crushed"]) for t in trials), "dropped": sum(t["dropped"] for t in trials),
        "attempts_mean": round(float(np.mean([t["attempts"] for t in trials])), 2) if trials else None,
        "retried_successes": sum(t["success"] and t["attempts"] > 1 for t in trials),
        "neighbours_moved": round(sum(t["neighbours_moved_m"] > 0.02 for t in trials) / len(trials), 3) if trials else None,
        "wrong_object_lifted": sum(t["lifted_object"] not in (None, t["object"]) for t in trials),
        "peak_press_n_max": max((t["peak_press_n"] for t in trials), default=None),
        "peak_squeeze_n_max": max((t["peak_squeeze_n"] for t in trials), default=None),
        "seconds_per_pick_p50": float(np.median([t["seconds"] for t in trials])) if trials else None,
        "seeds": args.seeds, "objects": args.objects, "trials": trials,
        "targets": {"pick_success_rate": 0.9, "in_reach_success_rate": 0.97, "moving_success_rate": 0.85, "clutter_success_rate": 0.85, "far_success_rate": 0.9, "crushed": 0, "dropped": 0,
                    "excluded_fraction": 0.1, "neighbours_moved": 0.05},
    }
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
