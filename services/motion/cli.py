"""``mobigrasp grasp``: the main job. Point out an object (``--text``, ``--click``, ``--box``), see
vision's outline of it (saved as ``00_selected.png``), then the grasp goal runs on the motion
service: each phase is printed with how long the one before took, and a wrist snapshot is saved
at each. Exit status 0 only when the object is held; the result is the last line (JSON). The
same on the robot as in the twin (``mobigrasp sim --reset SEED`` picks the twin's world)."""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
import uuid
from pathlib import Path

import cv2

from common.bus import Bus, BusConfig, RemoteError, keys
from common.bus.action import ActionClient, GoalFailed
from common.bus.errors import BusError, GoalRejected
from common.bus.options import bus_config, bus_options
from common.prompts import add_prompt_options, overlay, prompt_from
from common.runtime.clock import bus_clock
from common.schemas import GraspGoal, SegmentationRequest


async def grasp(config: BusConfig, goal: GraspGoal, out: Path, timeout_s: float) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    async with await Bus.open(config, retry_until_s=10.0) as bus:
        frames = bus.subscribe(keys.CAMERA_RGBD, camera="wrist", policy="latest")
        frame = await frames.recv(timeout_s=10.0)
        assert goal.prompt is not None
        request = SegmentationRequest(request_id=uuid.uuid4().hex[:12], prompt=goal.prompt,
                                      frame_ref=frame.ref())
        selected = await bus.query(keys.SEGMENT, request)
        cv2.imwrite(str(out / "00_selected.png"), overlay(frame.color, selected.masks[0].mask, goal.prompt))
        print(f"selected: {selected.masks[0].area_px} px, score {selected.masks[0].score:.2f} ({selected.backend}); "
              f"outline in {out / '00_selected.png'}", flush=True)

        clock = await bus_clock(bus)
        handle = await ActionClient(bus, keys.GRASP, clock_ns=clock.now_ns).send_goal(goal)
        t0 = last = time.monotonic()
        n = 0

        async def follow() -> None:
            nonlocal last, n
            async for f in handle.feedback():
                now = time.monotonic()
                n += 1
                distance = f" ({1000 * f.distance_to_target_m:.0f} mm to go)" if f.distance_to_target_m is not None else ""
                print(f"[{now - t0:6.2f} s] {f.phase:<9} +{now - last:5.2f} s  {f.detail}{distance}", flush=True)
                last = now
                try:
                    snap = await frames.recv(timeout_s=0.5)
                    cv2.imwrite(str(out / f"{n:02d}_{f.phase}.png"), cv2.cvtColor(snap.color, cv2.COLOR_RGB2BGR))
                except TimeoutError:
                    pass
        follower = asyncio.create_task(follow())
        try:
            result = await handle.result(timeout_s=timeout_s)
        finally:
            await asyncio.sleep(0.2)
            follower.cancel()
        return {"outcome": result.outcome, "held": result.held, "phase": result.phase, "reason": result.reason,
                "standoff": result.standoff.model_dump() if result.standoff else None, "seconds": round(time.monotonic() - t0, 1),
                "snapshots": str(out)}


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="mobigrasp grasp", description=__doc__)
    add_prompt_options(parser)
    parser.add_argument("--profile", choices=("fragile", "normal", "firm"), default="normal", help="the gripper's force profile")
    parser.add_argument("--approach", choices=("auto", "top", "front"), default="auto")
    parser.add_argument("--speed", type=float, default=1.0, help="speed scale, (0, 1]")
    parser.add_argument("--snapshots", type=Path, default=Path("run/grasp"), help="folder for the outline and wrist snapshots")
    parser.add_argument("--timeout", type=float, default=120.0, help="for the whole grasp, s")
    bus_options(parser)
    args = parser.parse_args(argv)
    try:
        goal = GraspGoal(prompt=prompt_from(args), profile=args.profile, approach=args.approach, speed_scale=args.speed)
    except ValueError as exc:
        print(f"mobigrasp grasp: {exc}", file=sys.stderr)
        return 2
    config = bus_config(args)
    try:
        report = asyncio.run(grasp(config, goal, args.snapshots, args.timeout))
    except (RemoteError, BusError, GoalRejected, GoalFailed, TimeoutError) as exc:
        print(f"mobigrasp grasp: {type(exc).__name__}: {exc or 'no frame or no answer in time'}", file=sys.stderr)
        return 1
    print(json.dumps(report))
    return 0 if report["held"] else 1
