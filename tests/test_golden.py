"""Golden payloads: bytes of every message as an earlier codec wrote them must still decode to the
same value, so a wire-format change is caught. Files of retired versions stay in the tree.

Regenerate (after a deliberate change, with a VERSION bump where the contract demands it):
``python -m tests.test_golden --regenerate``. Existing files of other schema ids are kept.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from common.errors import DecodeError
from common.schemas import REGISTRY, Message, Struct
from common.schemas.codec import CodecOptions, _array_specs, decode, encode, peek_schema
from common.testing import sample_messages

GOLDEN_DIR = Path(__file__).resolve().parent / "golden"
GOLDEN_OPTIONS = CodecOptions(color="png")
SUFFIX = ".msgpack"

KNOWN_RETIRED: frozenset[str] = frozenset({
    "mg.TrackUpdate.v1", "mg.NavigationGoal.v1", "mg.SimReset.v1", "mg.SimReset.v2", "mg.TrackUpdate.v2", "mg.SimGroundTruth.v1", "mg.SimGroundTruth.v2", "mg.GraspResult.v1",
    "mg.JointSetpoint.v1", "mg.VoiceTranscript.v1", "mg.ArmCommand.v1", "mg.GripperCommand.v1", "mg.GraspGoal.v1", "mg.NavigationGoal.v2", "mg.TrackUpdate.v3", "mg.TrackUpdate.v4",
    "mg.NavigationGoal.v3"})
"""Schema ids whose golden files stay as history although no class decodes them anymore."""

SAMPLES = sample_messages()


def golden_path(schema_id: str, directory: Path = GOLDEN_DIR) -> Path:
    return directory / f"{schema_id}{SUFFIX}"


def regenerate(directory: Path = GOLDEN_DIR) -> list[Path]:
    """Write the golden file of every current message from ``sample_messages()``."""
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for schema_id, sample in sorted(sample_messages().items()):
        path = golden_path(schema_id, directory)
        path.write_bytes(encode(sample, GOLDEN_OPTIONS))
        paths.append(path)
    return paths


def _golden_ids() -> list[str]:
    return sorted(p.name[: -len(SUFFIX)] for p in GOLDEN_DIR.glob(f"*{SUFFIX}"))


def _has_images(value: object) -> bool:
    """Whether a message carries image-packed arrays, whose bytes depend on libpng/zstd builds."""
    if isinstance(value, Struct):
        specs = _array_specs(type(value))
        return any(
            (name in specs and specs[name].wire != "raw" and getattr(value, name) is not None)
            or _has_images(getattr(value, name))
            for name in type(value).model_fields
        )
    if isinstance(value, (tuple, list)):
        return any(_has_images(v) for v in value)
    return False


@pytest.mark.parametrize("schema_id", sorted(REGISTRY))
def test_every_message_has_a_golden_file(schema_id: str) -> None:
    assert golden_path(schema_id).exists(), f"run `python -m tests.test_golden --regenerate` for {schema_id}"


@pytest.mark.parametrize("schema_id", [s for s in _golden_ids() if s in REGISTRY])
def test_golden_file_decodes_to_the_sample(schema_id: str) -> None:
    data = golden_path(schema_id).read_bytes()
    assert peek_schema(data) == schema_id
    decoded = decode(data, REGISTRY[schema_id])
    assert decoded == SAMPLES[schema_id]


@pytest.mark.parametrize(
    "schema_id", [s for s in _golden_ids() if s in REGISTRY and not _has_images(SAMPLES.get(s))]
)
def test_encoding_the_sample_gives_the_golden_bytes(schema_id: str) -> None:
    # Catches encoder-side changes an old decoder could not read. Image-carrying messages are
    # left out: PNG/zstd bytes may differ between library builds while decoding the same.
    sample: Message = SAMPLES[schema_id]
    assert encode(sample, GOLDEN_OPTIONS) == golden_path(schema_id).read_bytes()


def test_retired_golden_files_are_known_and_rejected_cleanly() -> None:
    unknown = [s for s in _golden_ids() if s not in REGISTRY and s not in KNOWN_RETIRED]
    assert not unknown, f"golden files of unregistered schemas {unknown}: add them to KNOWN_RETIRED"
    stale = sorted(KNOWN_RETIRED & set(REGISTRY))
    assert not stale, f"{stale} are registered again: remove them from KNOWN_RETIRED"
    for schema_id in sorted(KNOWN_RETIRED):
        data = golden_path(schema_id).read_bytes()
        assert peek_schema(data) == schema_id
        with pytest.raises(DecodeError, match="unknown schema"):
            decode(data)


if __name__ == "__main__":
    if sys.argv[1:] != ["--regenerate"]:
        print("usage: python -m tests.test_golden --regenerate", file=sys.stderr)
        raise SystemExit(2)
    for written in regenerate():
        print(written)
