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
import threading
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
    """Bounds for untrusted bytes. The defaults fit a 1280x720 RGB-D frame with room to spare.
    Nesting is bounded by msgpack's own stack (1024 levels, then a DecodeError) and then by the
    schema: no message field admits more than a few levels."""

    max_bytes: int = 32 * 1024 * 1024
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
    except (struct.error, TypeError, ValueError, UnicodeDecodeError, SyntaxError) as exc:  # numpy parses some dtype strings as Python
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


def _plan(cls: type[Struct]) -> tuple[tuple[str, ArraySpec | None], ...]:
    """The fields of ``cls`` in order, with their array spec (computed once per class)."""
    cached = cls.__dict__.get("_mg_plan")
    if cached is None:
        specs = _array_specs(cls)
        cached = tuple((name, specs.get(name)) for name in cls.model_fields)
        type.__setattr__(cls, "_mg_plan", cached)
    return cached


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


_NESTED = (Struct, np.ndarray, tuple, list, dict)


def _struct_to_wire(value: Struct, options: CodecOptions) -> dict[str, Any]:
    fields = value.__dict__
    out = {}
    for name, spec in _plan(type(value)):
        v = fields[name]
        if isinstance(v, np.ndarray):
            v = _array_to_wire(v, spec, options)
        elif isinstance(v, Struct):
            v = _struct_to_wire(v, options)
        elif type(v) is tuple and v and isinstance(v[0], _NESTED):
            v = [_to_wire(x, options) for x in v]
        elif type(v) is dict and any(isinstance(x, _NESTED) for x in v.values()):
            v = {k: _to_wire(x, options) for k, x in v.items()}
        out[name] = v  # scalars and tuples of scalars: msgpack packs them as they are
    return out


def _to_wire(value: Any, options: CodecOptions) -> Any:
    if isinstance(value, Struct):
        return _struct_to_wire(value, options)
    if isinstance(value, np.ndarray):
        return _array_to_wire(value, None, options)
    if isinstance(value, (tuple, list)):
        return [_to_wire(v, options) for v in value]
    if isinstance(value, dict):
        return {k: _to_wire(v, options) for k, v in value.items()}
    return value


_local = threading.local()


def _packer() -> msgpack.Packer:
    """One Packer per thread (a Packer is not thread-safe; building one per call costs more than
    packing a small message)."""
    packer = getattr(_local, "packer", None)
    if packer is None:
        packer = _local.packer = msgpack.Packer(use_bin_type=True)
    return packer


def encode(message: Message, options: CodecOptions = DEFAULT_OPTIONS, *, key: str | None = None) -> bytes:
    """Pack ``message`` to bytes; raises :class:`EncodeError` naming the field that failed."""
    if not isinstance(message, Message):
        raise EncodeError(f"expected a Message, got {type(message).__name__}", key=key)
    try:
        body = _struct_to_wire(message, options)
        return _packer().pack((message.schema_id(), body))
    except (images.ImageCodecError, cv2_error(), TypeError, ValueError, OverflowError) as exc:
        raise EncodeError(str(exc), key=key, schema=message.schema_id()) from exc


def cv2_error() -> type[Exception]:
    import cv2

    return cv2.error


# ---------------------------------------------------------------------------------------- decode


def _decode_ext(code: int, data: bytes, limits: DecodeLimits) -> np.ndarray:
    if code == EXT_ARRAY:
        array = _unpack_array(data, limits)
    elif code == EXT_COLOR:
        array = images.decode_color(data, limits.max_image_pixels)
    elif code == EXT_DEPTH:
        array = images.decode_depth(data, limits.max_image_pixels)
    elif code == EXT_MASK:
        array = images.decode_mask(data, limits.max_image_pixels)
    else:
        raise images.ImageCodecError(f"unknown extension type {code}")
    return _readonly(array)


class _ExtHook:
    """msgpack's ext_hook: decodes arrays and images while unpacking (no second pass)."""

    __slots__ = ("limits",)

    def __init__(self, limits: DecodeLimits) -> None:
        self.limits = limits

    def __call__(self, code: int, data: bytes) -> np.ndarray:
        return _decode_ext(code, data, self.limits)


_DEFAULT_HOOK = _ExtHook(DEFAULT_LIMITS)


class _Ext:
    """An undecoded extension, for the slow pass that finds which field a bad one is in."""

    __slots__ = ("code", "data")

    def __init__(self, code: int, data: bytes) -> None:
        self.code = code
        self.data = data


def _locate_bad_ext(value: Any, path: str, limits: DecodeLimits) -> DecodeError | None:
    """The error of the first extension in ``value`` that fails to decode, naming its field."""
    if isinstance(value, _Ext):
        try:
            _decode_ext(value.code, value.data, limits)
        except (images.ImageCodecError, cv2_error()) as exc:
            return DecodeError(str(exc), field=path or None)
        return None
    children: Any = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, tuple) else ()
    for k, v in children:
        found = _locate_bad_ext(v, f"{path}.{k}" if path and isinstance(k, str) else f"{path}[{k}]" if path else str(k), limits)
        if found is not None:
            return found
    return None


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


def _unpack(data: bytes, key: str | None, expected: str | None, limits: DecodeLimits, hook: Any = None) -> tuple[str, Any]:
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
            ext_hook=hook or _Ext,
            max_str_len=limits.max_str_len,
            max_bin_len=limits.max_bin_len,
            max_array_len=limits.max_array_len,
            max_map_len=limits.max_map_len,
            max_ext_len=limits.max_bin_len,
        )
    except (images.ImageCodecError, cv2_error()):
        raise  # a bad image or array: decode() finds its field
    except (msgpack.UnpackException, ValueError, TypeError, OverflowError, RecursionError) as exc:
        raise DecodeError(f"not valid msgpack: {exc or type(exc).__name__}", key=key, schema=expected) from exc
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
    hook = _DEFAULT_HOOK if limits is DEFAULT_LIMITS else _ExtHook(limits)
    try:
        schema, fields = _unpack(data, key, expected, limits, hook)
    except (images.ImageCodecError, cv2_error()) as exc:
        # Slow path, only for bad bytes: unpack again without decoding to name the field.
        schema, raw_body = _unpack(data, key, expected, limits)
        located = _locate_bad_ext(raw_body, "", limits) or DecodeError(str(exc))
        raise located.with_context(key=key, schema=schema) from exc
    if cls is None:
        found = REGISTRY.get(schema)
        if found is None:
            raise DecodeError(f"unknown schema {schema!r}", key=key, schema=schema)
        cls = found  # type: ignore[assignment]
    elif schema != expected:
        raise DecodeError(f"payload is {schema!r}, expected {expected!r}", key=key, schema=expected)
    try:
        return cls.__pydantic_validator__.validate_python(fields, strict=True)  # type: ignore[union-attr]
    except pydantic.ValidationError as exc:
        raise _validation_error(exc, key, schema) from exc
    except RecursionError as exc:
        raise DecodeError("nesting too deep", key=key, schema=schema) from exc
