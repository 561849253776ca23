"""Pointing out an object from the command line, for every tool that takes a prompt
(``mobigrasp segment``, ``mobigrasp grasp``): the options (``--click``, ``--negative``,
``--box``, ``--text``), the :class:`SegmentationPrompt` they make, and the picture of a mask
with its prompt drawn on the frame."""

from __future__ import annotations

import argparse

import cv2
import numpy as np

from common.schemas import PixelBox, PromptPoint, SegmentationPrompt


def _pair(text: str) -> tuple[float, float]:
    x, y = (float(v) for v in text.split(","))
    return x, y


def add_prompt_options(parser: argparse.ArgumentParser) -> None:
    """The ways to point out an object."""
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

