"""Test-only: OpenAI's CLIP modeling and tokenizer files, as packaged in ``clip-anytorch``
(installed ``--no-deps`` by ``deploy/setup``). The package's ``__init__`` imports its loader, which
needs torchvision and PIL; the two files we test against need neither, so they are loaded by
path, without the package. The merges file ships in the same package."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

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
