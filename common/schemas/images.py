"""Compact, bounded packing of image arrays: color JPEG/PNG, depth lossless 16-bit, bit masks.

Every decoder checks the declared size against limits *before* allocating, so a small hostile
payload cannot make us allocate gigabytes (a "decompression bomb").
"""

from __future__ import annotations

import struct
from typing import Literal

import cv2
import numpy as np
import zstandard

ColorFormat = Literal["jpeg", "png"]
DepthFormat = Literal["zstd", "png"]

_COLOR_TAGS = {b"J": "jpeg", b"P": "png"}
_DEPTH_TAGS = {b"Z": "zstd", b"P": "png"}
_SIZE = struct.Struct("<II")  # height, width
_ZSTD_LEVEL = 1  # measured: level 1 packs a 640x480 depth image to PNG's size at ~1/6 of its cost


class ImageCodecError(ValueError):
    """Raised for image bytes that cannot be packed or unpacked; the codec adds key and field."""


def _compressor() -> zstandard.ZstdCompressor:
    # Compressor objects are not thread-safe; one per call costs ~2 us.
    return zstandard.ZstdCompressor(level=_ZSTD_LEVEL, write_content_size=True)


def _check_pixels(height: int, width: int, max_pixels: int) -> None:
    if height <= 0 or width <= 0 or height * width > max_pixels:
        raise ImageCodecError(f"image of {width}x{height} px is outside the limit of {max_pixels} px")


def _png_size(data: bytes) -> tuple[int, int]:
    if len(data) < 24 or data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
        raise ImageCodecError("not a PNG stream")
    width, height = struct.unpack(">II", data[16:24])
    return height, width


def _jpeg_size(data: bytes) -> tuple[int, int]:
    if data[:2] != b"\xff\xd8":
        raise ImageCodecError("not a JPEG stream")
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            raise ImageCodecError("corrupt JPEG marker sequence")
        marker = data[i + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        (length,) = struct.unpack(">H", data[i + 2 : i + 4])
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            if i + 9 > len(data):
                break
            height, width = struct.unpack(">HH", data[i + 5 : i + 9])
            return height, width
        i += 2 + length
    raise ImageCodecError("JPEG stream has no frame header")


def encode_color(rgb: np.ndarray, fmt: ColorFormat, jpeg_quality: int) -> bytes:
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    if fmt == "jpeg":
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
        tag = b"J"
    else:
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        tag = b"P"
    if not ok:
        raise ImageCodecError(f"OpenCV could not encode a {rgb.shape} image as {fmt}")
    return tag + buf.tobytes()


def decode_color(data: bytes, max_pixels: int) -> np.ndarray:
    fmt = _COLOR_TAGS.get(data[:1])
    if fmt is None:
        raise ImageCodecError(f"unknown color format tag {data[:1]!r}")
    body = data[1:]
    height, width = _jpeg_size(body) if fmt == "jpeg" else _png_size(body)
    _check_pixels(height, width, max_pixels)
    bgr = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None or bgr.shape[:2] != (height, width):
        raise ImageCodecError(f"corrupt {fmt} color image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def encode_depth(depth: np.ndarray, fmt: DepthFormat) -> bytes:
    height, width = depth.shape
    if fmt == "png":
        ok, buf = cv2.imencode(".png", depth, [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, 2])
        if not ok:
            raise ImageCodecError("OpenCV could not encode the depth image as PNG")
        return b"P" + _SIZE.pack(height, width) + buf.tobytes()
    # Row deltas (mod 2^16, lossless) make smooth depth small; splitting low and high bytes into
    # two planes lets zstd see the long runs of near-zero high bytes.
    delta = np.diff(depth, axis=1, prepend=np.uint16(0))
    planes = np.ascontiguousarray(delta.view(np.uint8).reshape(-1, 2).T)
    return b"Z" + _SIZE.pack(height, width) + _compressor().compress(planes.tobytes())


def decode_depth(data: bytes, max_pixels: int) -> np.ndarray:
    fmt = _DEPTH_TAGS.get(data[:1])
    if fmt is None or len(data) < 1 + _SIZE.size:
        raise ImageCodecError(f"unknown depth format tag {data[:1]!r}")
    height, width = _SIZE.unpack_from(data, 1)
    _check_pixels(height, width, max_pixels)
    body = data[1 + _SIZE.size :]
    if fmt == "png":
        if _png_size(body) != (height, width):
            raise ImageCodecError("depth PNG size differs from its header")
        depth = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_UNCHANGED)
        if depth is None or depth.dtype != np.uint16 or depth.shape != (height, width):
            raise ImageCodecError("corrupt depth PNG (expected 16-bit single channel)")
        return depth
    raw = _decompress_exact(body, 2 * height * width)
    planes = np.frombuffer(raw, np.uint8).reshape(2, -1)
    delta = np.ascontiguousarray(planes.T).view(np.uint16).reshape(height, width)
    return np.cumsum(delta, axis=1, dtype=np.uint16)


def encode_mask(mask: np.ndarray) -> bytes:
    height, width = mask.shape
    return _SIZE.pack(height, width) + _compressor().compress(np.packbits(mask, axis=None).tobytes())


def decode_mask(data: bytes, max_pixels: int) -> np.ndarray:
    if len(data) < _SIZE.size:
        raise ImageCodecError("truncated mask header")
    height, width = _SIZE.unpack_from(data, 0)
    _check_pixels(height, width, max_pixels)
    raw = _decompress_exact(data[_SIZE.size :], (height * width + 7) // 8)
    bits = np.unpackbits(np.frombuffer(raw, np.uint8), count=height * width)
    return bits.reshape(height, width).astype(bool)


def _decompress_exact(body: bytes, expected: int) -> bytes:
    try:
        raw = zstandard.ZstdDecompressor().decompress(body, max_output_size=expected)
    except zstandard.ZstdError as exc:
        raise ImageCodecError(f"corrupt zstd stream: {exc}") from exc
    if len(raw) != expected:
        raise ImageCodecError(f"decompressed {len(raw)} bytes, expected {expected}")
    return raw
