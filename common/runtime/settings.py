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
from typing import Any, Literal, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from common.errors import ConfigError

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
    def parsed(name: str, text: str) -> Any:
        info = cls.model_fields.get(name)
        value = _parse_value(text)
        if info is not None and info.annotation in (str, str | None) and not isinstance(value, str) and value is not None:
            return text  # a text setting that happens to look like a number: keep the text
        return value

    for name in cls.model_fields:
        if (text := env.get(prefix + name.upper())) is not None:
            values[name] = parsed(name, text)
    for item in overrides:
        name, sep, text = item.partition("=")
        if not sep or not name:
            raise ConfigError(f"--set {item!r}: expected field=value")
        values[name.strip()] = parsed(name.strip(), text)
    unknown = sorted(set(values) - set(cls.model_fields))
    if unknown:
        raise ConfigError(f"{service}: unknown setting(s) {', '.join(unknown)}; known: {', '.join(cls.model_fields)}")
    try:
        return cls.model_validate(values)
    except ValidationError as exc:
        first = exc.errors(include_url=False)[0]
        field = ".".join(str(p) for p in first["loc"])
        raise ConfigError(f"{service}: setting {field}: {first['msg']}") from exc


def describe_settings(cls: type[ServiceSettings]) -> str:
    """One line per setting: name, type, default, description (for --print-settings)."""
    lines = []
    for name, info in cls.model_fields.items():
        annotation = info.annotation.__name__ if isinstance(info.annotation, type) else str(info.annotation).replace("typing.", "")
        lines.append(f"{name}: {annotation} = {info.default!r}  # {info.description or ''}")
    return "\n".join(lines)
