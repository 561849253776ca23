"""``mobigrasp segment``: point at an object in the live wrist camera and see what vision makes of
it: the mask (saved as an overlay PNG), its score, and its 3D point with the localization quality
(or the reason there is none)."""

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
from common.bus.errors import BusError
from common.bus.options import bus_config, bus_options
from common.prompts import add_prompt_options, overlay, prompt_from
from common.schemas import SegmentationPrompt, SegmentationRequest
from services.vision.localization import LocalizationError, localize


async def segment(config: BusConfig, prompt: SegmentationPrompt, out: Path, timeout_s: float) -> dict:
    async with await Bus.open(config) as bus:
        frames = bus.subscribe(keys.CAMERA_RGBD, camera="wrist")
        frame = await frames.recv(timeout_s=timeout_s)
        request = SegmentationRequest(request_id=uuid.uuid4().hex[:12], prompt=prompt,
                                      frame_ref=frame.ref())
        t0 = time.perf_counter()
        result = await bus.query(keys.SEGMENT, request, timeout_s=timeout_s)
        round_trip_ms = (time.perf_counter() - t0) * 1e3
    best = result.masks[0]
    report: dict = {"frame": frame.sequence, "backend": result.backend, "score": round(best.score, 3), "area_px": best.area_px,
                    "box": best.box.model_dump(), "encoder_ms": round(result.encoder_ms, 1), "decoder_ms": round(result.decoder_ms, 1),
                    "round_trip_ms": round(round_trip_ms, 1)}
    try:
        loc = localize(frame, best.mask)
        report.update(point_camera_m=[round(v, 4) for v in loc.point_camera_m],
                      point_base_m=[round(v, 4) for v in loc.point_base_m] if loc.point_base_m else None,
                      quality=round(loc.quality, 3), width_m=round(loc.width_m, 4))
    except LocalizationError as exc:
        report.update(point_base_m=None, quality=0.0, refused=str(exc))
    cv2.imwrite(str(out), overlay(frame.color, best.mask, prompt))
    report["overlay"] = str(out)
    return report


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="mobigrasp segment", description=__doc__)
    add_prompt_options(parser)
    parser.add_argument("--out", type=Path, default=Path("segment.png"), help="overlay PNG")
    parser.add_argument("--timeout", type=float, default=10.0, help="for the frame and for the answer, s")
    bus_options(parser)
    args = parser.parse_args(argv)
    try:
        prompt = prompt_from(args)
    except ValueError as exc:
        print(f"mobigrasp segment: {exc}", file=sys.stderr)
        return 2
    config = bus_config(args)
    try:
        report = asyncio.run(segment(config, prompt, args.out, args.timeout))
    except (RemoteError, BusError, TimeoutError) as exc:
        print(f"mobigrasp segment: {type(exc).__name__}: {exc or 'no frame or no answer in time'}", file=sys.stderr)
        return 1
    print(json.dumps(report))
    return 0
