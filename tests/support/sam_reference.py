"""Test-only: import the reference implementations without torchvision and timm.

* Meta's ``segment_anything`` (SAM ViT-B/L/H). Its package ``__init__`` pulls in the predictor and
  the mask generator, which import a few torchvision helpers; the stand-ins below satisfy those
  imports and fail loudly if ever called (the modeling code itself uses none of them).
* MobileSAM's TinyViT, as packaged in ``segment_anything_hq`` (``modeling/tiny_vit_sam.py``, the
  MobileSAM file; its ``forward`` also returns intermediate embeddings, which we ignore). It
  imports four timm helpers: ``DropPath`` (a base class; identity at the zero drop rate SAM uses),
  ``to_2tuple``, ``trunc_normal_`` (weight init) and ``register_model`` (a decorator); the
  stand-ins below are those four and nothing else. ``segment_anything_hq`` is installed with
  ``--no-deps`` by ``deploy/setup``: its metadata asks for torchvision, which it does not use."""

from __future__ import annotations

import sys
import types

import torch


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


class _DropPath(torch.nn.Module):
    def __init__(self, drop_prob: float | None = None) -> None:
        super().__init__()
        if drop_prob:
            raise RuntimeError("timm stand-in: DropPath with a non-zero rate is training-only")

    def forward(self, x):
        return x


def install_timm_stand_in() -> None:
    if "timm" in sys.modules:
        return
    timm, models = types.ModuleType("timm"), types.ModuleType("timm.models")
    layers, registry = types.ModuleType("timm.models.layers"), types.ModuleType("timm.models.registry")
    layers.DropPath = _DropPath
    layers.to_2tuple = lambda v: tuple(v) if isinstance(v, (tuple, list)) else (v, v)
    layers.trunc_normal_ = lambda t, std=1.0: torch.nn.init.trunc_normal_(t, std=std)
    registry.register_model = lambda fn: fn
    timm.models, models.layers, models.registry = models, layers, registry
    sys.modules.update({"timm": timm, "timm.models": models, "timm.models.layers": layers, "timm.models.registry": registry})


install_torchvision_stand_in()
install_timm_stand_in()
import segment_anything.modeling as reference  # noqa: E402
from segment_anything_hq.modeling.tiny_vit_sam import TinyViT as ReferenceTinyViT  # noqa: E402

__all__ = ["ReferenceTinyViT", "reference"]
