"""The root of mobigrasp's exception tree and the message-layer errors.

Each layer adds its own subclasses (the bus in ``common.bus.errors``); every class mixes in the
standard type a caller would catch anyway (``ValueError``, ``TimeoutError``...), python-can style.
"""

from __future__ import annotations


class MobigraspError(Exception):
    """Base class of every error raised on purpose by mobigrasp."""


class ConfigError(MobigraspError, ValueError):
    """A setting or configuration file is invalid; the message names the setting."""


class CodecError(MobigraspError, ValueError):
    """A message could not be encoded or decoded.

    ``key`` is the bus key the bytes came from (or were meant for), ``schema`` the message schema
    (``mg.RGBDFrame.v1``), ``field`` the dotted path of the offending field, ``reason`` what was wrong.
    Any of the first three may be ``None`` when unknown.
    """

    def __init__(
        self,
        reason: str,
        *,
        key: str | None = None,
        schema: str | None = None,
        field: str | None = None,
    ) -> None:
        self.reason = reason
        self.key = key
        self.schema = schema
        self.field = field
        super().__init__(self._render())

    def _render(self) -> str:
        where = []
        if self.key is not None:
            where.append(f"key={self.key}")
        if self.schema is not None:
            where.append(f"schema={self.schema}")
        if self.field is not None:
            where.append(f"field={self.field}")
        prefix = f"[{' '.join(where)}] " if where else ""
        return f"{prefix}{self.reason}"

    def with_context(self, *, key: str | None = None, schema: str | None = None) -> "CodecError":
        """The same error with the key (and schema, if not yet known) filled in."""
        return type(self)(
            self.reason,
            key=key if key is not None else self.key,
            schema=self.schema if self.schema is not None else schema,
            field=self.field,
        )


class DecodeError(CodecError):
    """Bytes from the bus (untrusted) are not a valid message of the expected schema."""


class EncodeError(CodecError):
    """A message could not be turned into bytes (for example an image codec failed)."""
