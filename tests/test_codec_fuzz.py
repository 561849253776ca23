"""The decoder treats bus bytes as hostile: whatever arrives, it returns a valid message or raises
one DecodeError (with the schema, the key, and the field where known), never another exception."""

from __future__ import annotations

import struct
import zlib

import msgpack
import pytest
import zstandard
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.errors import DecodeError
from common.schemas import REGISTRY, Message, TrackUpdate
from common.schemas.codec import (
    DEFAULT_LIMITS,
    EXT_ARRAY,
    EXT_COLOR,
    EXT_DEPTH,
    EXT_MASK,
    CodecOptions,
    DecodeLimits,
    decode,
    encode,
)
from common.testing import sample_messages

SAMPLES = sample_messages()
PAYLOADS = {sid: encode(m, CodecOptions(color="png")) for sid, m in SAMPLES.items()}
SCHEMA_IDS = sorted(REGISTRY)
FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _decode_or_reject(data: bytes, schema_id: str) -> None:
    """The property under test: a message of the right class, or a DecodeError naming the schema."""
    cls = REGISTRY[schema_id]
    try:
        message = decode(data, cls, key="mg/fuzz")
    except DecodeError as exc:
        assert exc.key == "mg/fuzz"
        assert exc.schema is not None
        return
    assert type(message) is cls


def _header(schema_id: str) -> bytes:
    return b"\x92" + msgpack.packb(schema_id)


def _payload(schema_id: str, body: object) -> bytes:
    return msgpack.packb([schema_id, body], use_bin_type=True)


def _rejected(data: bytes, schema_id: str, **kwargs: object) -> DecodeError:
    with pytest.raises(DecodeError) as info:
        decode(data, REGISTRY[schema_id], **kwargs)  # type: ignore[arg-type]
    assert info.value.schema == schema_id
    return info.value


# ---------------------------------------------------------------------------------- hypothesis

schema_ids = st.sampled_from(SCHEMA_IDS)

wire_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=20)
    | st.binary(max_size=40)
    | st.builds(msgpack.ExtType, st.integers(0, 127), st.binary(max_size=40)),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=12), inner, max_size=5),
    max_leaves=20,
)


@FUZZ
@given(schema_ids, st.binary(max_size=256), st.booleans())
def test_random_bytes(schema_id: str, junk: bytes, with_header: bool) -> None:
    _decode_or_reject((_header(schema_id) if with_header else b"") + junk, schema_id)


@FUZZ
@given(schema_ids, st.data())
def test_random_bodies(schema_id: str, data: st.DataObject) -> None:
    fields = sorted(REGISTRY[schema_id].model_fields)
    keys = st.sampled_from(fields) | st.text(max_size=8)
    body = data.draw(st.dictionaries(keys, wire_values, max_size=len(fields) + 1))
    _decode_or_reject(_payload(schema_id, body), schema_id)


@FUZZ
@given(schema_ids, st.data())
def test_a_valid_body_with_one_field_replaced(schema_id: str, data: st.DataObject) -> None:
    body = msgpack.unpackb(PAYLOADS[schema_id], raw=False)[1]
    name = data.draw(st.sampled_from(sorted(body)))
    body[name] = data.draw(wire_values)
    _decode_or_reject(_payload(schema_id, body), schema_id)


mutations = st.one_of(
    st.tuples(st.just("truncate"), st.floats(0, 1), st.just(0)),
    st.tuples(st.just("flip"), st.floats(0, 1), st.integers(1, 255)),
    st.tuples(st.just("splice"), st.floats(0, 1), st.sampled_from(SCHEMA_IDS)),
    st.tuples(st.just("insert"), st.floats(0, 1), st.binary(min_size=1, max_size=16)),
)


@FUZZ
@given(schema_ids, st.lists(mutations, min_size=1, max_size=4))
def test_mutated_payloads(schema_id: str, steps: list[tuple[str, float, object]]) -> None:
    data = bytearray(PAYLOADS[schema_id])
    for op, where, arg in steps:
        i = min(int(where * len(data)), max(len(data) - 1, 0))
        if op == "truncate":
            del data[i:]
        elif op == "flip" and data:
            data[i] ^= arg  # type: ignore[operator]
        elif op == "splice":
            other = PAYLOADS[arg]  # type: ignore[index]
            data[i:] = other[min(i, len(other)) :]
        elif op == "insert":
            data[i:i] = arg  # type: ignore[assignment]
    _decode_or_reject(bytes(data), schema_id)


image_blobs = st.one_of(
    st.tuples(st.just(EXT_COLOR), st.sampled_from([b"P\x89PNG\r\n\x1a\n", b"J\xff\xd8", b"X"])),
    st.tuples(st.just(EXT_DEPTH), st.sampled_from([b"Z", b"P"]).map(lambda t: t + struct.pack("<II", 48, 64))),
    st.tuples(st.just(EXT_MASK), st.just(struct.pack("<II", 48, 64))),
    st.tuples(st.just(EXT_ARRAY), st.just(b"\x03<f4\x01")),
)


@FUZZ
@given(image_blobs, st.binary(max_size=300))
def test_random_image_streams(blob: tuple[int, bytes], junk: bytes) -> None:
    code, head = blob
    field = {EXT_COLOR: "color", EXT_DEPTH: "depth", EXT_MASK: "depth", EXT_ARRAY: "color"}[code]
    body = msgpack.unpackb(PAYLOADS["mg.RGBDFrame.v1"], raw=False)[1]
    body[field] = msgpack.ExtType(code, head + junk)
    _decode_or_reject(_payload("mg.RGBDFrame.v1", body), "mg.RGBDFrame.v1")


# ------------------------------------------------------------------------- hostile structures

FRAME = "mg.RGBDFrame.v1"
SCAN = "mg.LidarScan.v1"


def _with_field(schema_id: str, name: str, value: object) -> bytes:
    body = msgpack.unpackb(PAYLOADS[schema_id], raw=False)[1]
    body[name] = value
    return _payload(schema_id, body)


def _png_header(width: int, height: int) -> bytes:
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunk = struct.pack(">I", len(ihdr)) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    return b"\x89PNG\r\n\x1a\n" + chunk + b"\x00\x00\x00\x00IDAT\x00\x00\x00\x00"


def _jpeg_header(width: int, height: int) -> bytes:
    sof = struct.pack(">BHHB", 8, height, width, 3) + b"\x01\x11\x00\x02\x11\x00\x03\x11\x00"
    return b"\xff\xd8\xff\xc0" + struct.pack(">H", len(sof) + 2) + sof + b"\xff\xd9"


def _array_ext(dtype: str, shape: tuple[int, ...], body: bytes = b"") -> msgpack.ExtType:
    name = dtype.encode()
    head = bytes([len(name)]) + name + bytes([len(shape)]) + struct.pack(f"<{len(shape)}I", *shape)
    return msgpack.ExtType(EXT_ARRAY, head + body)


def test_deeply_nested_arrays() -> None:
    _rejected(_header(FRAME) + b"\x91" * 10_000 + b"\xc0", FRAME)
    error = _rejected(_with_field(SCAN, "ranges_m", [[[[[[[[[[[[[[[1.0]]]]]]]]]]]]]]]), SCAN)
    assert error.field is not None and error.field.startswith("ranges_m")


@pytest.mark.parametrize("head", [b"\xdd", b"\xdf", b"\xdb", b"\xc6", b"\xc9"])  # array, map, str, bin, ext
def test_huge_declared_lengths(head: bytes) -> None:
    _rejected(_header(FRAME) + head + b"\xff\xff\xff\xf0" + b"\x00" * 16, FRAME)
    _rejected(_header(FRAME) + b"\x81\xa5color" + head + b"\x7f\xff\xff\xff" + b"\x01" * 16, FRAME)


@pytest.mark.parametrize(
    "field, ext",
    [
        ("color", msgpack.ExtType(EXT_COLOR, b"P" + _png_header(100_000, 100_000))),
        ("color", msgpack.ExtType(EXT_COLOR, b"J" + _jpeg_header(65_000, 65_000))),
        ("depth", msgpack.ExtType(EXT_DEPTH, b"P" + struct.pack("<II", 100_000, 100_000) + _png_header(100_000, 100_000))),
        ("depth", msgpack.ExtType(EXT_DEPTH, b"Z" + struct.pack("<II", 100_000, 100_000) + zstandard.compress(b"\0" * 1000))),
        ("depth", msgpack.ExtType(EXT_MASK, struct.pack("<II", 100_000, 100_000) + zstandard.compress(b"\0" * 1000))),
        # Within the pixel limit, but the zstd stream expands far beyond the declared size.
        ("depth", msgpack.ExtType(EXT_DEPTH, b"Z" + struct.pack("<II", 48, 64) + zstandard.compress(b"\0" * 5_000_000))),
    ],
    ids=["png", "jpeg", "depth-png", "depth-zstd", "mask", "zstd-overrun"],
)
def test_decompression_bombs(field: str, ext: msgpack.ExtType) -> None:
    error = _rejected(_with_field(FRAME, field, ext), FRAME)
    assert error.field == field


@pytest.mark.parametrize(
    "ext",
    [
        _array_ext("|O", (1081,), b"\0" * 8 * 1081),
        _array_ext("<U4", (1081,), b"\0" * 16 * 1081),
        _array_ext("<f4", (100_000, 100_000)),
        _array_ext("<f4", (65_536,) * 4),  # 2**64 elements: an int64 product wraps to 0
        _array_ext("<f4", (1,) * 100, b"\0" * 4),  # more dimensions than numpy allows
        _array_ext("<f4", (1081,), b"\0" * 7),
        msgpack.ExtType(EXT_ARRAY, b"\xff<f4"),
        msgpack.ExtType(99, b"\0" * 8),
        msgpack.ExtType(EXT_COLOR, b""),
        msgpack.ExtType(EXT_ARRAY, b"\x020)"),  # a dtype string numpy parses as Python: a SyntaxError (found by the fuzzer in CI)
    ],
    ids=["object", "unicode", "huge", "wrapping", "ndim", "short", "header", "ext99", "empty", "dtype-syntax"],
)
def test_hostile_arrays(ext: object) -> None:
    try:
        decode(_with_field(SCAN, "ranges_m", ext), REGISTRY[SCAN])
    except DecodeError as exc:
        assert exc.schema == SCAN and exc.field == "ranges_m"


@pytest.mark.parametrize("value", [[[[2**64 - 1, 0, 0]]], [[[-1, 0, 0]]], [[[1e300, 0, 0]]]])
def test_out_of_range_numbers_into_an_image(value: object) -> None:
    error = _rejected(_with_field(FRAME, "color", value), FRAME)
    assert error.field == "color"


def test_wrong_ext_kind_for_the_field() -> None:
    mask = msgpack.unpackb(PAYLOADS[TrackUpdate.schema_id()], raw=False, ext_hook=msgpack.ExtType)[1]["mask"]
    assert _rejected(_with_field(FRAME, "color", mask), FRAME).field == "color"
    assert _rejected(_with_field(FRAME, "stamp_ns", msgpack.ExtType(EXT_ARRAY, b"")), FRAME).field == "stamp_ns"


@pytest.mark.parametrize("body", [{1: 2}, {b"stamp_ns": 1}, {(1, 2): 3}, {None: 1}])
def test_non_str_map_keys(body: dict) -> None:
    data = msgpack.packb([FRAME, body], use_bin_type=True)
    _rejected(data, FRAME)
    rates = msgpack.packb(["mg.Heartbeat.v1", {"rates_hz": body}], use_bin_type=True)
    _rejected(rates, "mg.Heartbeat.v1")


def test_oversize_payload() -> None:
    data = PAYLOADS[FRAME]
    error = _rejected(data, FRAME, limits=DecodeLimits(max_bytes=len(data) - 1))
    assert "exceeds" in str(error)
    _rejected(b"\x00" * (DEFAULT_LIMITS.max_bytes + 1), FRAME)


@pytest.mark.parametrize("data", [b"", b"\xc1", msgpack.packb({"a": 1}), msgpack.packb([FRAME]), msgpack.packb([1, {}])])
def test_not_a_message(data: bytes) -> None:
    _rejected(data, FRAME)


def test_unknown_schema_without_a_class() -> None:
    with pytest.raises(DecodeError, match="unknown schema") as info:
        decode(_payload("mg.Nothing.v9", {}))
    assert info.value.schema == "mg.Nothing.v9"


@pytest.mark.parametrize(
    "data", [b"\xc1junk", _header(FRAME) + b"\x91\xc0", _with_field(FRAME, "depth_scale_m", "x")],
    ids=["msgpack", "shape", "field"],
)
def test_error_names_the_key(data: bytes) -> None:
    error = _rejected(data, FRAME, key="mg/x/y")
    assert error.key == "mg/x/y"
    assert "mg/x/y" in str(error) and FRAME in str(error)


def test_samples_decode_as_the_fuzzers_assume() -> None:
    # The fuzzers start from these payloads; a failure here would make them test nothing.
    for schema_id, data in PAYLOADS.items():
        assert isinstance(decode(data, REGISTRY[schema_id]), Message)
