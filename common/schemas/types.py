"""Field types shared by the messages: arrays with their wire packing, small geometric structs."""

from __future__ import annotations

from typing import Annotated, Literal

import numpy as np
from pydantic import Field

from common.schemas.message import ArraySpec, Struct

ColorImage = Annotated[np.ndarray, ArraySpec("uint8", 3, channels=3, wire="color")]
"""H x W x 3 uint8, RGB channel order. Packed as JPEG (default) or PNG on the wire."""

DepthImage = Annotated[np.ndarray, ArraySpec("uint16", 2, wire="depth")]
"""H x W uint16 depth in device units (multiply by the frame's ``depth_scale_m``); 0 = no data.
Always packed losslessly."""

MaskImage = Annotated[np.ndarray, ArraySpec("bool", 2, wire="mask")]
"""H x W boolean mask, bit-packed and compressed on the wire."""

Float32Vector = Annotated[np.ndarray, ArraySpec("float32", 1)]
"""A 1-D float32 array, sent as raw little-endian bytes."""

PcmSamples = Annotated[np.ndarray, ArraySpec("int16", 1)]
"""Mono 16-bit PCM audio samples, sent as raw little-endian bytes."""

HeightCells = Annotated[np.ndarray, ArraySpec("int16", 2)]
"""H x W int16 heights, mm; ``HEIGHT_UNSEEN`` where nothing was seen over the cell."""
HEIGHT_UNSEEN = -32768

OccupancyCells = Annotated[np.ndarray, ArraySpec("int8", 2)]
"""H x W int8 occupancy (ROS ``OccupancyGrid.data``): -1 unknown, 0 free .. 100 occupied; row 0
is the smallest y."""

Vec3 = tuple[float, float, float]
"""x, y, z; the unit and frame are in the field name (``point_base_m``)."""

Quaternion = tuple[float, float, float, float]
"""w, x, y, z, unit norm."""

Stamp = Annotated[int, Field(ge=0, description="nanoseconds on the robot clock (the twin's sim time in simulation)")]
Sequence = Annotated[int, Field(ge=0, description="monotonic counter of the producer, +1 per message")]
Fraction = Annotated[float, Field(ge=0.0, le=1.0)]

Identifier = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.:@-]+$")]
"""A short id: service names, goal ids, track ids. Safe to embed in a key expression."""

# Every str of a message is bounded (tests/test_schema_bounds.py fails on one that is not), so a
# hostile or buggy peer cannot make a service hold, log or forward megabytes of text.
SHORT_TEXT_MAX = 64
TEXT_MAX = 1024
ADDRESS_MAX = 255

ShortText = Annotated[str, Field(max_length=SHORT_TEXT_MAX)]
"""A short free-form name that need not be key-safe: who sent it (``source``, ``operator_id``), a
backend, a frame, joint, fault or object kind name."""

Text = Annotated[str, Field(max_length=TEXT_MAX)]
"""A sentence for people: a ``reason``, a ``detail``, a transcript (1024 characters: about a minute
of speech). A producer that builds one from other input (an exception, another message) passes it
through :func:`clip`, so a long input is cut, not a crash."""

Address = Annotated[str, Field(max_length=ADDRESS_MAX)]
"""A host name (DNS allows 253 characters) or a key expression (a few 64-character parts)."""

ELLIPSIS = "\u2026"


def clip(text: str, limit: int = TEXT_MAX) -> str:
    """``text`` cut to at most ``limit`` characters (a field's ``max_length``), ending in an
    ellipsis when it was cut: for free text put into a message, which would refuse it whole."""
    if limit < len(ELLIPSIS):
        raise ValueError(f"limit {limit} leaves no room for the ellipsis")
    if len(text) <= limit:
        return text
    return text[: limit - len(ELLIPSIS)] + ELLIPSIS


GripProfile = Literal["fragile", "normal", "firm"]
"""Force class of the object: picks the gripper's current target."""


class Pose2D(Struct):
    """A planar pose of the base: position in metres, heading in radians (counter-clockwise)."""

    x_m: float
    y_m: float
    yaw_rad: float


class Pose3D(Struct):
    """A rigid pose: translation in metres and orientation as a unit quaternion (w, x, y, z)."""

    position_m: Vec3
    orientation_wxyz: Quaternion = (1.0, 0.0, 0.0, 0.0)


BORDER_PX = 2
"""A mask or box this near an image's border is cut off by it: the object goes on beyond it (its
point is the visible part's, its outline there is the border's)."""


class PixelBox(Struct):
    """An axis-aligned box in image pixels, (x0, y0) top-left inclusive, (x1, y1) exclusive."""

    x0_px: float
    y0_px: float
    x1_px: float
    y1_px: float

    def at_border(self, width_px: int, height_px: int) -> bool:
        """Whether the box reaches within ``BORDER_PX`` of the border of a ``width_px`` x ``height_px`` image."""
        return (self.x0_px <= BORDER_PX or self.y0_px <= BORDER_PX or self.x1_px >= width_px - BORDER_PX
                or self.y1_px >= height_px - BORDER_PX)


