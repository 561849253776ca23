"""Test-only: OpenAI's CLIP modeling and tokenizer files, as packaged in ``clip-anytorch``
(installed ``--no-deps`` by ``deploy/setup``). The package's ``__init__`` imports its loader, which
needs torchvision and PIL; the two files we test against need neither, so they are loaded by
path, without the package. The merges file ships in the same package."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import torch

_PACKAGE = Path(importlib.util.find_spec("clip").submodule_search_locations[0])
MERGES_FILE = _PACKAGE / "bpe_simple_vocab_16e6.txt.gz"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"clip_reference_{name}", _PACKAGE / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


model = _load("model")
simple_tokenizer = _load("simple_tokenizer")


def tiny_reference(seed: int = 0):
    """OpenAI's CLIP class at a small size (the full vocabulary), random weights."""
    ref = model.CLIP(embed_dim=32, image_resolution=32, vision_layers=2, vision_width=128, vision_patch_size=8, context_length=16,
                     vocab_size=49408, transformer_width=128, transformer_heads=2, transformer_layers=2).eval()
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in ref.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.1)
    return ref
