"""Service settings: defaults, then a YAML file, then the environment, then the command line.

Every service declares a pydantic model derived from :class:`ServiceSettings`; each field has its
unit in its name or description. ``mobigrasp run <service> --print-settings`` shows them all with
their defaults. Environment variables are ``MOBIGRASP_<SERVICE>_<FIELD>`` (upper case), values in
JSON or plain strings; ``--set field=value`` does the same on the command line.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal, Self, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from common.errors import ConfigError
from common.runtime.driver import DriverChoice

S = TypeVar("S", bound="ServiceSettings")


class ServiceSettings(BaseModel):
    """Settings every service has."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    # 10 Hz: what depends on a service notices it frozen within heartbeat_timeout_s (0.5 s), far
    # sooner than zenoh's 10 s lease; a heartbeat is ~300 B, so 10 processes cost ~30 kB/s.
    heartbeat_period_s: float = Field(default=0.1, gt=0.0, le=60.0, description="period of the heartbeat message, s")
    heartbeat_timeout_s: float = Field(default=0.5, gt=0.0, le=60.0, description="a service it depends on silent this long (5 heartbeats) is frozen or gone, s")
    safety_timeout_s: float = Field(default=0.3, gt=0.0, le=5.0, description="actuators: no safety/state this long (6 missed at 20 Hz) means stopped, s")
    connect_retry_s: float = Field(default=30.0, ge=0.0, description="keep trying to reach the router this long at start, s")
    log_level: Literal["debug", "info", "warning", "error"] = Field(default="info", description="log threshold")
    log_format: Literal["json", "text"] = Field(default="json", description="json lines (machines) or text (humans)")
    instance: str | None = Field(default=None, description="instance id in keys; default <host>-<pid>")
    use_sim_time: bool = Field(default=False, description="take time from the twin's clock (sim deployments; env MOBIGRASP_USE_SIM_TIME=1)")


Positive = Annotated[float, Field(gt=0.0)]
NonNegative = Annotated[float, Field(ge=0.0)]


class Params(BaseModel):
    """The parameters of an algorithm (a controller, a detector), not a service's settings:
    frozen, checked when made (ranges as field constraints, relations as a model validator),
    a bad value a ``ConfigError`` naming the class and the field. ``replace`` makes a checked
    copy with some values changed. Attribute docstrings are the fields' descriptions."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False, use_attribute_docstrings=True)

    def __init__(self, **values: Any) -> None:
        try:
            super().__init__(**values)
        except ValidationError as exc:
            first = exc.errors(include_url=False)[0]
            where = ".".join(str(part) for part in first["loc"])
            got = f" (got {first['input']!r})" if where and "input" in first else ""
            raise ConfigError(f"{type(self).__name__}{'.' + where if where else ''}: {first['msg']}{got}") from None

    def replace(self, **changes: Any) -> Self:
        return type(self)(**{**dict(self), **changes})


def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def load_settings(
    cls: type[S],
    service: str,
    *,
    config_file: Path | None = None,
    env: Mapping[str, str] | None = None,
    overrides: Sequence[str] = (),
) -> S:
    """Build ``cls`` from the layers above. Raises :class:`ConfigError` naming the bad setting."""
    env = os.environ if env is None else env
    values: dict[str, Any] = {}
    if config_file is not None:
        try:
            loaded = yaml.safe_load(config_file.read_text()) or {}
        except (OSError, yaml.YAMLError) as exc:
            raise ConfigError(f"settings file {config_file}: {exc}") from exc
        if not isinstance(loaded, dict):
            raise ConfigError(f"settings file {config_file}: expected a mapping at the top")
        values.update(loaded)
    if env.get("MOBIGRASP_USE_SIM_TIME", "").lower() in ("1", "true", "yes") and "use_sim_time" in cls.model_fields:
        values.setdefault("use_sim_time", True)
    prefix = f"MOBIGRASP_{service.upper()}_"

    def parsed(path: list[str], text: str) -> Any:
        info = _field(cls, path)
        value = _parse_value(text)
        if info is not None and info.annotation in (str, str | None) and not isinstance(value, str) and value is not None:
            return text  # a text setting that happens to look like a number: keep the text
        return value

    def put(path: list[str], text: str) -> None:
        """``a`` or ``a.b`` (a nested driver setting) = the parsed text, merged into what is there."""
        target = values
        for part in path[:-1]:
            nested = target.get(part)
            if not isinstance(nested, dict):
                nested = dict(nested.model_dump()) if isinstance(nested, BaseModel) else {}
                target[part] = nested
            target = nested
        target[path[-1]] = parsed(path, text)

    for name, info in cls.model_fields.items():
        if (text := env.get(prefix + name.upper())) is not None:
            put([name], text)
        model = info.annotation if isinstance(info.annotation, type) and issubclass(info.annotation, BaseModel) else None
        for sub_name in model.model_fields if model is not None else ():
            if (text := env.get(f"{prefix}{name.upper()}__{sub_name.upper()}")) is not None:
                put([name, sub_name], text)
    for item in overrides:
        name, sep, text = item.partition("=")
        if not sep or not name.strip():
            raise ConfigError(f"--set {item!r}: expected field=value (or driver.field=value)")
        put([part.strip() for part in name.strip().split(".")], text)
    unknown = sorted(set(values) - set(cls.model_fields))
    if unknown:
        raise ConfigError(f"{service}: unknown setting(s) {', '.join(unknown)}; known: {', '.join(cls.model_fields)}")
    try:
        return cls.model_validate(values)
    except ValidationError as exc:
        first = exc.errors(include_url=False)[0]
        field = ".".join(str(p) for p in first["loc"])
        raise ConfigError(f"{service}: setting {field}: {first['msg']}") from exc


def _field(cls: type[BaseModel], path: list[str]) -> Any:
    """The field info at ``path`` (``["hokuyo", "port"]``), or None if there is none."""
    info = cls.model_fields.get(path[0])
    if info is None or len(path) == 1:
        return info
    model = info.annotation
    return _field(model, path[1:]) if isinstance(model, type) and issubclass(model, BaseModel) else None


def describe_settings(cls: type[ServiceSettings]) -> str:
    """One line per setting: name, type, default, description (for --print-settings)."""
    return "\n".join(_describe(cls, ""))


def _describe(cls: type[BaseModel], prefix: str) -> list[str]:
    lines = []
    for name, info in cls.model_fields.items():
        model = info.annotation
        if isinstance(model, type) and issubclass(model, BaseModel):  # a driver's own settings: one line each
            lines.extend(_describe(model, f"{prefix}{name}."))
            continue
        annotation = model.__name__ if isinstance(model, type) else str(model).replace("typing.", "")
        for meta in info.metadata:  # a driver choice: its names
            if isinstance(meta, DriverChoice):
                annotation = " | ".join(meta.names)
        lines.append(f"{prefix}{name}: {annotation} = {info.get_default(call_default_factory=True)!r}  # {info.description or ''}")
    return lines
