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
import numpy as np

from common.bus import Bus, BusConfig, RemoteError, keys
from common.cli import bus_config, bus_options
from common.bus.errors import BusError
from common.schemas import FrameRef, PixelBox, PromptPoint, SegmentationPrompt, SegmentationRequest
from services.vision.localization import LocalizationError, localize


def _pair(text: str) -> tuple[float, float]:
    x, y = (float(v) for v in text.split(","))
    return x, y


def add_prompt_options(parser: argparse.ArgumentParser) -> None:
    """The ways to point out an object, for every tool that takes a prompt."""
    parser.add_argument("--click", action="append", metavar="X,Y", help="a positive click (repeatable)")
    parser.add_argument("--negative", action="append", metavar="X,Y", help="a negative click (repeatable)")
    parser.add_argument("--box", metavar="X0,Y0,X1,Y1")
    parser.add_argument("--text", help='a description: "the red cup", "the biggest box on the left"')


def prompt_from(args: argparse.Namespace) -> SegmentationPrompt:
    """The prompt of ``add_prompt_options``' arguments; ValueError names what is wrong."""
    points = [PromptPoint(x_px=x, y_px=y) for x, y in map(_pair, args.click or [])]
    points += [PromptPoint(x_px=x, y_px=y, positive=False) for x, y in map(_pair, args.negative or [])]
    box = None
    if args.box:
        x0, y0, x1, y1 = (float(v) for v in args.box.split(","))
        box = PixelBox(x0_px=x0, y0_px=y0, x1_px=x1, y1_px=y1)
    return SegmentationPrompt(points=tuple(points), box=box, text=args.text)


def overlay(color: np.ndarray, mask: np.ndarray, prompt: SegmentationPrompt) -> np.ndarray:
    """The frame with the mask tinted and outlined, and the prompt drawn on it (BGR, for PNG)."""
    out = cv2.cvtColor(color, cv2.COLOR_RGB2BGR)
    tint = out.copy()
    tint[mask] = (0.7 * tint[mask] + 0.3 * np.array([0, 255, 0])).astype(np.uint8)
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(tint, contours, -1, (0, 255, 0), 2)
    for p in prompt.points:
        cv2.drawMarker(tint, (int(p.x_px), int(p.y_px)), (0, 255, 0) if p.positive else (0, 0, 255), cv2.MARKER_CROSS, 14, 2)
    if prompt.box is not None:
        b = prompt.box
        cv2.rectangle(tint, (int(b.x0_px), int(b.y0_px)), (int(b.x1_px), int(b.y1_px)), (255, 200, 0), 2)
    return tint


async def segment(config: BusConfig, prompt: SegmentationPrompt, out: Path, timeout_s: float) -> dict:
    async with await Bus.open(config) as bus:
        frames = bus.subscribe(keys.CAMERA_RGBD, camera="wrist")
        frame = await frames.recv(timeout_s=timeout_s)
        request = SegmentationRequest(request_id=uuid.uuid4().hex[:12], prompt=prompt,
                                      frame_ref=FrameRef(camera_id=frame.camera_id, sequence=frame.sequence, stamp_ns=frame.stamp_ns))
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
