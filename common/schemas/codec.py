"""The one codec of mobigrasp: messages <-> msgpack bytes, with arrays and images packed compactly.

Wire format: a msgpack array ``[schema_id, body]`` where ``body`` maps field names to values;
nested structs are maps, tuples are arrays, numpy arrays are msgpack extension types (raw arrays,
color JPEG/PNG, lossless depth, bit masks). The zenoh encoding of every sample repeats the schema
(``application/x-msgpack;mg.RGBDFrame.v1``) so generic tools can tell what a key carries.

Decoding treats the bytes as untrusted: total size, nesting, string/bin/array/map lengths and
image sizes are bounded, and every failure is one :class:`~common.errors.DecodeError` naming the
key, the schema and the field.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Any, TypeVar

import msgpack
import numpy as np
import pydantic

from common.errors import DecodeError, EncodeError
from common.schemas import images
from common.schemas.message import REGISTRY, ArraySpec, Message, Struct

M = TypeVar("M", bound=Message)

ENCODING_PREFIX = "application/x-msgpack"

EXT_ARRAY = 1
EXT_COLOR = 2
EXT_DEPTH = 3
EXT_MASK = 4


@dataclass(frozen=True)
class CodecOptions:
    """How a publisher packs images: ``color`` as ``jpeg`` (lossy, small) or ``png`` (lossless);
    ``depth`` as ``zstd`` (row-delta + zstd, fast) or ``png`` (16-bit, for other tools). Depth is
    lossless either way."""

    color: images.ColorFormat = "jpeg"
    jpeg_quality: int = 90
    depth: images.DepthFormat = "zstd"


@dataclass(frozen=True)
class DecodeLimits:
    """Bounds for untrusted bytes. The defaults fit a 1280x720 RGB-D frame with room to spare."""

    max_bytes: int = 32 * 1024 * 1024
    max_depth: int = 12
    max_str_len: int = 1024 * 1024
    max_bin_len: int = 32 * 1024 * 1024
    max_array_len: int = 200_000
    max_map_len: int = 1024
    max_image_pixels: int = 4096 * 4096
    max_array_elements: int = 16 * 1024 * 1024


DEFAULT_OPTIONS = CodecOptions()
DEFAULT_LIMITS = DecodeLimits()


def encoding_of(cls: type[Message]) -> str:
    """The zenoh encoding string for samples of ``cls``."""
    return f"{ENCODING_PREFIX};{cls.schema_id()}"


def schema_of_encoding(encoding: str) -> str | None:
    """The schema id named by a zenoh encoding string, or None if it is not ours."""
    prefix, _, schema = encoding.partition(";")
    return schema if prefix == ENCODING_PREFIX and schema else None


# ---------------------------------------------------------------------------------------- encode

_ARRAY_HEAD = struct.Struct("<B")
_MAX_NDIM = 32  # numpy refuses more than 64; no message field has more than 3


def _pack_array(array: np.ndarray) -> bytes:
    dtype = array.dtype.newbyteorder("<") if array.dtype.byteorder == ">" else array.dtype
    name = dtype.str.encode()
    head = _ARRAY_HEAD.pack(len(name)) + name + _ARRAY_HEAD.pack(array.ndim)
    head += struct.pack(f"<{array.ndim}I", *array.shape)
    return head + np.ascontiguousarray(array, dtype=dtype).tobytes()


def _unpack_array(data: bytes, limits: DecodeLimits) -> np.ndarray:
    try:
        (n,) = _ARRAY_HEAD.unpack_from(data, 0)
        dtype = np.dtype(data[1 : 1 + n].decode("ascii"))
        (ndim,) = _ARRAY_HEAD.unpack_from(data, 1 + n)
        shape = struct.unpack_from(f"<{ndim}I", data, 2 + n)
    except (struct.error, TypeError, ValueError, UnicodeDecodeError) as exc:
        raise images.ImageCodecError(f"corrupt array header: {exc}") from exc
    if dtype.hasobject or dtype.kind not in "biuf":
        raise images.ImageCodecError(f"array dtype {dtype} is not allowed")
    if ndim > _MAX_NDIM:
        raise images.ImageCodecError(f"array of {ndim} dimensions exceeds {_MAX_NDIM}")
    count = math.prod(shape)  # exact: np.prod in int64 wraps to 0 for shapes like 65536**4
    if count > limits.max_array_elements:
        raise images.ImageCodecError(f"array of {count} elements exceeds {limits.max_array_elements}")
    body = data[2 + n + 4 * ndim :]
    if len(body) != count * dtype.itemsize:
        raise images.ImageCodecError(f"array body has {len(body)} bytes, shape {shape} needs {count * dtype.itemsize}")
    array = np.frombuffer(body, dtype=dtype).reshape(shape)
    return array.astype(dtype.newbyteorder("="), copy=False)


def _array_to_wire(value: np.ndarray, spec: ArraySpec | None, options: CodecOptions) -> msgpack.ExtType:
    wire = spec.wire if spec is not None else "raw"
    if wire == "color":
        return msgpack.ExtType(EXT_COLOR, images.encode_color(value, options.color, options.jpeg_quality))
    if wire == "depth":
        return msgpack.ExtType(EXT_DEPTH, images.encode_depth(value, options.depth))
    if wire == "mask":
        return msgpack.ExtType(EXT_MASK, images.encode_mask(value))
    return msgpack.ExtType(EXT_ARRAY, _pack_array(value))


def _array_specs(cls: type[Struct]) -> dict[str, ArraySpec]:
    cached = cls.__dict__.get("_mg_array_specs")
    if cached is not None:
        return cached
    specs: dict[str, ArraySpec] = {}
    for name, info in cls.model_fields.items():
        spec = _find_spec(info.annotation, info.metadata)
        if spec is not None:
            specs[name] = spec
    type.__setattr__(cls, "_mg_array_specs", specs)
    return specs


def _find_spec(annotation: Any, metadata: list[Any]) -> ArraySpec | None:
    for item in metadata:
        if isinstance(item, ArraySpec):
            return item
    for item in getattr(annotation, "__metadata__", ()):
        if isinstance(item, ArraySpec):
            return item
    for arg in getattr(annotation, "__args__", ()) or ():
        found = _find_spec(arg, [])
        if found is not None:
            return found
    return None


def _to_wire(value: Any, options: CodecOptions, spec: ArraySpec | None = None) -> Any:
    if isinstance(value, Struct):
        specs = _array_specs(type(value))
        return {
            name: _to_wire(getattr(value, name), options, specs.get(name))
            for name in type(value).model_fields
        }
    if isinstance(value, np.ndarray):
        return _array_to_wire(value, spec, options)
    if isinstance(value, (tuple, list)):
        return [_to_wire(v, options) for v in value]
    if isinstance(value, dict):
        return {k: _to_wire(v, options) for k, v in value.items()}
    return value


def encode(message: Message, options: CodecOptions = DEFAULT_OPTIONS, *, key: str | None = None) -> bytes:
    """Pack ``message`` to bytes; raises :class:`EncodeError` naming the field that failed."""
    if not isinstance(message, Message):
        raise EncodeError(f"expected a Message, got {type(message).__name__}", key=key)
    try:
        body = _to_wire(message, options)
        return msgpack.packb([message.schema_id(), body], use_bin_type=True)
    except (images.ImageCodecError, cv2_error(), TypeError, ValueError, OverflowError) as exc:
        raise EncodeError(str(exc), key=key, schema=message.schema_id()) from exc


def cv2_error() -> type[Exception]:
    import cv2

    return cv2.error


# ---------------------------------------------------------------------------------------- decode


class _Ext:
    __slots__ = ("code", "data")

    def __init__(self, code: int, data: bytes) -> None:
        self.code = code
        self.data = data


def _from_wire(value: Any, path: str, depth: int, limits: DecodeLimits) -> Any:
    if depth > limits.max_depth:
        raise DecodeError(f"nesting deeper than {limits.max_depth}", field=path or None)
    if isinstance(value, _Ext):
        try:
            if value.code == EXT_ARRAY:
                return _readonly(_unpack_array(value.data, limits))
            if value.code == EXT_COLOR:
                return _readonly(images.decode_color(value.data, limits.max_image_pixels))
            if value.code == EXT_DEPTH:
                return _readonly(images.decode_depth(value.data, limits.max_image_pixels))
            if value.code == EXT_MASK:
                return _readonly(images.decode_mask(value.data, limits.max_image_pixels))
        except (images.ImageCodecError, cv2_error()) as exc:
            raise DecodeError(str(exc), field=path or None) from exc
        raise DecodeError(f"unknown extension type {value.code}", field=path or None)
    if isinstance(value, dict):
        return {k: _from_wire(v, f"{path}.{k}" if path else str(k), depth + 1, limits) for k, v in value.items()}
    if isinstance(value, tuple):
        return tuple(_from_wire(v, f"{path}[{i}]", depth + 1, limits) for i, v in enumerate(value))
    return value


def _readonly(array: np.ndarray) -> np.ndarray:
    array.flags.writeable = False
    return array


def _validation_error(exc: pydantic.ValidationError, key: str | None, schema: str) -> DecodeError:
    errors = exc.errors(include_url=False)
    first = errors[0]
    field = ".".join(str(p) for p in first["loc"]) or None
    more = f" (+{len(errors) - 1} more)" if len(errors) > 1 else ""
    return DecodeError(f"{first['msg']}{more}", key=key, schema=schema, field=field)


def peek_schema(data: bytes, limits: DecodeLimits = DEFAULT_LIMITS) -> str:
    """The schema id a payload claims, without decoding the body (for tools)."""
    return _unpack(data, None, None, limits)[0]


def _unpack(data: bytes, key: str | None, expected: str | None, limits: DecodeLimits) -> tuple[str, Any]:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise DecodeError(f"expected bytes, got {type(data).__name__}", key=key, schema=expected)
    if len(data) > limits.max_bytes:
        raise DecodeError(f"payload of {len(data)} bytes exceeds {limits.max_bytes}", key=key, schema=expected)
    try:
        top = msgpack.unpackb(
            data,
            use_list=False,
            raw=False,
            strict_map_key=True,
            ext_hook=_Ext,
            max_str_len=limits.max_str_len,
            max_bin_len=limits.max_bin_len,
            max_array_len=limits.max_array_len,
            max_map_len=limits.max_map_len,
            max_ext_len=limits.max_bin_len,
        )
    except (msgpack.UnpackException, ValueError, TypeError, OverflowError, RecursionError) as exc:
        raise DecodeError(f"not valid msgpack: {exc}", key=key, schema=expected) from exc
    if not (isinstance(top, tuple) and len(top) == 2 and isinstance(top[0], str) and isinstance(top[1], dict)):
        raise DecodeError("expected [schema_id, body]", key=key, schema=expected)
    return top


def decode(
    data: bytes,
    cls: type[M] | None = None,
    *,
    key: str | None = None,
    limits: DecodeLimits = DEFAULT_LIMITS,
) -> M:
    """Unpack bytes into a message of type ``cls`` (or of the schema the payload names, when
    ``cls`` is None). Raises :class:`DecodeError` for anything wrong, never another exception."""
    expected = cls.schema_id() if cls is not None else None
    schema, body = _unpack(data, key, expected, limits)
    if cls is None:
        found = REGISTRY.get(schema)
        if found is None:
            raise DecodeError(f"unknown schema {schema!r}", key=key, schema=schema)
        cls = found  # type: ignore[assignment]
    elif schema != expected:
        raise DecodeError(f"payload is {schema!r}, expected {expected!r}", key=key, schema=expected)
    try:
        fields = _from_wire(body, "", 1, limits)
        return cls.model_validate(fields, strict=True)  # type: ignore[union-attr,return-value]
    except DecodeError as exc:
        raise exc.with_context(key=key, schema=schema) from exc.__cause__
    except pydantic.ValidationError as exc:
        raise _validation_error(exc, key, schema) from exc
    except RecursionError as exc:
        raise DecodeError("nesting too deep", key=key, schema=schema) from exc
