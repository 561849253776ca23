"""Test-only: import Meta's ``segment_anything`` modeling code without torchvision. Its package
``__init__`` pulls in the predictor and the mask generator, which import a few torchvision
helpers; the stand-ins below satisfy those imports and fail loudly if ever called (the modeling
code itself uses none of them)."""

from __future__ import annotations

import sys
import types


def _refuse(*args, **kwargs):
    raise RuntimeError("torchvision stand-in: not available in tests")


def install_torchvision_stand_in() -> None:
    if "torchvision" in sys.modules:
        return
    tv = types.ModuleType("torchvision")
    transforms = types.ModuleType("torchvision.transforms")
    functional = types.ModuleType("torchvision.transforms.functional")
    functional.resize = functional.to_pil_image = _refuse
    ops = types.ModuleType("torchvision.ops")
    boxes = types.ModuleType("torchvision.ops.boxes")
    boxes.batched_nms = boxes.box_area = ops.batched_nms = _refuse
    tv.transforms, transforms.functional, tv.ops, ops.boxes = transforms, functional, ops, boxes
    sys.modules.update({"torchvision": tv, "torchvision.transforms": transforms, "torchvision.transforms.functional": functional,
                        "torchvision.ops": ops, "torchvision.ops.boxes": boxes})


install_torchvision_stand_in()
import segment_anything.modeling as reference  # noqa: E402

__all__ = ["reference"]
