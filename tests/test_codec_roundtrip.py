"""The codec's contract table: every registered message -> bytes -> back, equal; image packing
fidelity; and the rules every message class follows (frozen, closed, named and versioned)."""

from __future__ import annotations

import re

import numpy as np
import pydantic
import pytest

from common.errors import DecodeError, EncodeError
from common.schemas import REGISTRY, Message, PixelBox, Struct
from common.schemas.codec import CodecOptions, decode, encode, encoding_of, schema_of_encoding
from common.testing import sample_messages, sample_rgbd_frame

LOSSLESS = CodecOptions(color="png")
SAMPLES = sample_messages()
SCHEMA_IDS = sorted(REGISTRY)


def _sample(schema_id: str) -> Message:
    if schema_id not in SAMPLES:
        pytest.fail(f"{schema_id} has no sample in common.testing.sample_messages()")
    return SAMPLES[schema_id]


def _arrays(value: object, path: str = "") -> list[tuple[str, np.ndarray]]:
    """Every numpy array inside a message, with its field path."""
    if isinstance(value, np.ndarray):
        return [(path, value)]
    if isinstance(value, Struct):
        return [a for name in type(value).model_fields for a in _arrays(getattr(value, name), f"{path}.{name}")]
    if isinstance(value, (tuple, list)):
        return [a for i, v in enumerate(value) for a in _arrays(v, f"{path}[{i}]")]
    return []


def test_every_registered_message_has_a_sample() -> None:
    assert sorted(SAMPLES) == SCHEMA_IDS


@pytest.mark.parametrize("schema_id", SCHEMA_IDS)
def test_roundtrip_is_equal(schema_id: str) -> None:
    sample = _sample(schema_id)
    cls = REGISTRY[schema_id]
    decoded = decode(encode(sample, LOSSLESS), cls)
    assert type(decoded) is cls
    assert decoded == sample


@pytest.mark.parametrize("schema_id", SCHEMA_IDS)
def test_decode_finds_the_class_by_schema(schema_id: str) -> None:
    sample = _sample(schema_id)
    decoded = decode(encode(sample, LOSSLESS))
    assert type(decoded) is REGISTRY[schema_id]
    assert decoded == sample


@pytest.mark.parametrize("schema_id", SCHEMA_IDS)
def test_decoded_arrays_are_read_only(schema_id: str) -> None:
    decoded = decode(encode(_sample(schema_id), LOSSLESS))
    for path, array in _arrays(decoded):
        assert not array.flags.writeable, path
        with pytest.raises(ValueError):
            array.flat[0] = array.flat[0]


def test_jpeg_color_is_close() -> None:
    frame = sample_rgbd_frame()
    decoded = decode(encode(frame, CodecOptions(color="jpeg", jpeg_quality=90)), type(frame))
    assert decoded.color.shape == frame.color.shape and decoded.color.dtype == np.uint8
    mse = np.mean((decoded.color.astype(np.float64) - frame.color.astype(np.float64)) ** 2)
    psnr_db = 10.0 * np.log10(255.0**2 / mse)
    assert psnr_db > 35.0
    assert np.array_equal(decoded.depth, frame.depth)  # depth stays lossless next to a lossy color


@pytest.mark.parametrize("depth_format", ["zstd", "png"])
def test_depth_is_bit_exact(depth_format: str) -> None:
    frame = sample_rgbd_frame(seed=3)
    assert 0.01 < np.mean(frame.depth == 0) < 0.05  # the sample has holes, as real depth does
    decoded = decode(encode(frame, CodecOptions(color="png", depth=depth_format)), type(frame))
    assert decoded.depth.dtype == np.uint16
    assert np.array_equal(decoded.depth, frame.depth)
    assert decoded == frame


def test_sample_frame_looks_like_a_d415() -> None:
    frame = sample_rgbd_frame()
    assert frame.color.shape == (480, 640, 3) and frame.depth.shape == (480, 640)
    assert frame.depth_scale_m == 0.001
    assert 600 < frame.intrinsics.fx_px < 630
    valid_m = frame.depth[frame.depth > 0] * frame.depth_scale_m
    assert 0.3 < valid_m.min() and valid_m.max() < 1.5
    assert sample_rgbd_frame(seed=5) == sample_rgbd_frame(seed=5)  # deterministic


@pytest.mark.parametrize("not_a_message", [object(), {"stamp_ns": 1}, PixelBox(x0_px=0, y0_px=0, x1_px=1, y1_px=1)])
def test_encode_rejects_what_is_not_a_message(not_a_message: object) -> None:
    with pytest.raises(EncodeError) as info:
        encode(not_a_message, key="mg/x/y")  # type: ignore[arg-type]
    assert info.value.key == "mg/x/y"


def test_decoding_another_schema_names_the_expected_one() -> None:
    data = encode(SAMPLES["mg.EStop.v1"])
    with pytest.raises(DecodeError) as info:
        decode(data, REGISTRY["mg.Heartbeat.v1"], key="mg/health/vision")
    assert info.value.schema == "mg.Heartbeat.v1"
    assert "mg.Heartbeat.v1" in str(info.value) and "mg.EStop.v1" in str(info.value)
    assert info.value.key == "mg/health/vision"


@pytest.mark.parametrize("schema_id", SCHEMA_IDS)
def test_message_class_is_frozen_and_closed(schema_id: str) -> None:
    cls = REGISTRY[schema_id]
    sample = _sample(schema_id)
    first = next(iter(cls.model_fields))
    with pytest.raises(pydantic.ValidationError):
        setattr(sample, first, getattr(sample, first))
    fields = {name: getattr(sample, name) for name in cls.model_fields}
    assert cls.model_validate(fields) == sample
    with pytest.raises(pydantic.ValidationError, match="bogus"):
        cls.model_validate({**fields, "bogus": 1})


@pytest.mark.parametrize("schema_id", SCHEMA_IDS)
def test_message_class_is_named_and_versioned(schema_id: str) -> None:
    cls = REGISTRY[schema_id]
    assert "SCHEMA" in cls.__dict__ and "VERSION" in cls.__dict__
    assert re.fullmatch(r"[A-Z][A-Za-z0-9]*", cls.SCHEMA)
    assert isinstance(cls.VERSION, int) and cls.VERSION >= 1
    assert cls.schema_id() == schema_id == f"mg.{cls.SCHEMA}.v{cls.VERSION}"
    assert schema_of_encoding(encoding_of(cls)) == schema_id
