"""What makes two camera frames the same, for the frozen-camera check (``common/frozen.py``):
the device stamp and a digest of the color and depth content, from a decoded frame (the D415's)
or from one still encoded by the one codec (the twin's, relayed without decoding).
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

from common.bus.channel import RawSample
from common.frozen import Signature, digest
from common.schemas import RGBDFrame

DIGEST_STRIDE_PX = 4
"""Decoded frames are digested on every 4th pixel of every 4th row: 0.2 ms for 640x480 RGB-D on
the development VM (the whole 1.5 MB: 1.7 ms, at 30 Hz). A live sensor's noise changes every
pixel; a frozen one changes none."""


def frame_signature(frame: RGBDFrame) -> Signature:
    """The frame's stamp and a digest of a strided subsample of its color and depth."""
    k = DIGEST_STRIDE_PX
    return frame.stamp_ns, digest(np.ascontiguousarray(frame.color[::k, ::k]), np.ascontiguousarray(frame.depth[::k, ::k]))


class _Ext:
    __slots__ = ("data",)

    def __init__(self, code: int, data: bytes) -> None:
        self.data = data


def encoded_frame_signature(sample: RawSample) -> Signature | None:
    """The stamp and a digest of the encoded color and depth (JPEG/PNG and compressed depth,
    0.27 ms for a 640x480 twin frame): the codec's images are deterministic, so the same image
    encodes to the same bytes. Reads the codec's wire form (``[schema_id, {field: value}]``,
    images as extension types) without decoding the images; None for a payload it cannot read
    (the codec's decoder downstream is the one that rejects it)."""
    try:
        top = msgpack.unpackb(sample.payload, use_list=False, raw=False, ext_hook=_Ext)
    except (msgpack.UnpackException, ValueError, TypeError, OverflowError, RecursionError):
        return None
    body: Any = top[1] if isinstance(top, tuple) and len(top) == 2 and isinstance(top[1], dict) else {}
    stamp, color, depth = body.get("stamp_ns"), body.get("color"), body.get("depth")
    if not (isinstance(stamp, int) and isinstance(color, _Ext) and isinstance(depth, _Ext)):
        return None
    return stamp, digest(color.data, depth.data)
