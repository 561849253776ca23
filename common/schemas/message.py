"""The base classes every bus message derives from, and the numpy-array field type.

A ``Struct`` is a frozen, closed pydantic model used inside messages; a ``Message`` is a ``Struct``
that travels on its own, so it carries a schema name and version (``mg.RGBDFrame.v1``) and is
registered for decoding by name.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict
from pydantic_core import core_schema

WireKind = Literal["raw", "color", "depth", "mask"]


@dataclass(frozen=True)
class ArraySpec:
    """Metadata for an ``Annotated[np.ndarray, ArraySpec(...)]`` field.

    ``dtype`` and ``ndim`` are enforced; ``channels`` (last axis size) too when given. ``wire``
    tells the codec how to pack it: ``raw`` bytes, a ``color`` image (JPEG/PNG), a lossless 16-bit
    ``depth`` image, or a bit-packed boolean ``mask``. Arrays are made read-only, so a frozen message
    really is immutable.
    """

    dtype: str
    ndim: int
    channels: int | None = None
    wire: WireKind = "raw"

    def validate(self, value: Any) -> np.ndarray:
        if not isinstance(value, np.ndarray):
            try:
                value = np.asarray(value, dtype=self.dtype)
            except (TypeError, ValueError, OverflowError) as exc:
                # OverflowError: an int out of the dtype's range (-1 or 2**64-1 into uint16)
                raise ValueError(f"expected an array of {self.dtype}: {exc}") from exc
        if value.dtype != np.dtype(self.dtype):
            raise ValueError(f"expected dtype {self.dtype}, got {value.dtype}")
        if value.ndim != self.ndim:
            raise ValueError(f"expected {self.ndim} dimensions, got shape {value.shape}")
        if self.channels is not None and value.shape[-1] != self.channels:
            raise ValueError(f"expected {self.channels} channels, got shape {value.shape}")
        if value.flags.writeable:
            value = np.array(value, copy=True, order="C")
            value.flags.writeable = False
        elif not value.flags.c_contiguous:
            value = np.ascontiguousarray(value)
            value.flags.writeable = False
        return value

    def __get_pydantic_core_schema__(self, source: Any, handler: Any) -> core_schema.CoreSchema:
        return core_schema.no_info_plain_validator_function(
            self.validate,
            serialization=core_schema.plain_serializer_function_ser_schema(
                lambda a: {"dtype": str(a.dtype), "shape": list(a.shape)}
            ),
        )

    def __get_pydantic_json_schema__(self, schema: Any, handler: Any) -> dict[str, Any]:
        return {
            "type": "object",
            "title": "NDArray",
            "x-mobigrasp-array": {
                "dtype": self.dtype,
                "ndim": self.ndim,
                "channels": self.channels,
                "wire": self.wire,
            },
        }


def _values_equal(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (
            isinstance(a, np.ndarray)
            and isinstance(b, np.ndarray)
            and a.dtype == b.dtype
            and a.shape == b.shape
            and bool(np.array_equal(a, b, equal_nan=a.dtype.kind in "fc"))
        )
    if isinstance(a, float) and isinstance(b, float) and a != a and b != b:
        return True  # NaN is a value here (no lidar return): equality must stay reflexive
    if isinstance(a, (tuple, list)) and isinstance(b, (tuple, list)):
        return len(a) == len(b) and all(_values_equal(x, y) for x, y in zip(a, b))
    return bool(a == b)


class Struct(BaseModel):
    """A frozen, closed value type used as a field of messages."""

    model_config = ConfigDict(
        frozen=True,
        extra="forbid",
        arbitrary_types_allowed=True,
        validate_default=True,
        allow_inf_nan=False,  # a NaN setpoint would reach the motors: float fields must be finite
        ser_json_inf_nan="strings",
    )

    def __eq__(self, other: object) -> bool:
        if type(self) is not type(other):
            return NotImplemented
        return all(
            _values_equal(getattr(self, name), getattr(other, name))
            for name in type(self).model_fields
        )

    __hash__ = None  # type: ignore[assignment]  # arrays are not hashable


REGISTRY: dict[str, type["Message"]] = {}


class Message(Struct):
    """A top-level bus message with a schema name and a version.

    Subclasses set ``SCHEMA`` (a short CamelCase name, unique in the system) and ``VERSION`` (bump it
    on any incompatible change; the contract test enforces that).
    """

    SCHEMA: ClassVar[str]
    VERSION: ClassVar[int]

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)

    @classmethod
    def __pydantic_init_subclass__(cls, **kwargs: Any) -> None:
        super().__pydantic_init_subclass__(**kwargs)
        if "SCHEMA" not in cls.__dict__:
            return
        sid = cls.schema_id()
        if sid in REGISTRY and REGISTRY[sid] is not cls:
            raise TypeError(f"schema {sid} declared twice: {REGISTRY[sid]} and {cls}")
        REGISTRY[sid] = cls

    @classmethod
    def schema_id(cls) -> str:
        """``mg.<SCHEMA>.v<VERSION>``: the name used in zenoh encodings and contract files."""
        return f"mg.{cls.SCHEMA}.v{cls.VERSION}"


def message_type(schema_id: str) -> type[Message] | None:
    """The registered message class for ``mg.<Name>.v<N>``, or None."""
    return REGISTRY.get(schema_id)
