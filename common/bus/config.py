"""Zenoh configuration: from a file or the environment, loopback and no multicast by default.

Services run in ``client`` mode and reach one router (hosted from Python, see ``common.bus.router``):
since zenoh 1.9 a router no longer brokers between peers, and a single rendezvous address is what a
robot computer + GPU box deployment wants anyway. ``peer`` mode (peers learn of each other through
the router's gossip and connect directly) is kept for measurements; see docs/architecture.md.

Environment (each overrides the file):
  MOBIGRASP_ROBOT           robot name, the second part of every key (default ``mg1``)
  MOBIGRASP_ZENOH_CONFIG    path of a zenoh JSON5 configuration file
  MOBIGRASP_ZENOH_MODE      ``client`` (default) or ``peer``; ``router`` for the router itself
  MOBIGRASP_ZENOH_CONNECT   comma-separated endpoints to connect to (default tcp/127.0.0.1:7447)
  MOBIGRASP_ZENOH_LISTEN    comma-separated endpoints to listen on (router; default tcp/127.0.0.1:7447)
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from common.bus.keys import check_part
from common.errors import ConfigError

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
ENV_PREFIX = "MOBIGRASP_"


class BusConfig(BaseModel):
    """How a process joins the bus."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    robot: str = Field(default="mg1", description="robot name: keys are mg/<robot>/...")
    mode: Literal["client", "peer", "router"] = "client"
    connect: tuple[str, ...] = Field(default=(DEFAULT_ENDPOINT,), description="endpoints to connect to")
    listen: tuple[str, ...] = Field(default=(), description="endpoints to listen on")
    zenoh_config: Path | None = Field(default=None, description="zenoh JSON5 file applied first")
    connect_timeout_s: float = Field(default=2.0, gt=0, description="per attempt to reach the router, s")

    @field_validator("robot")
    @classmethod
    def _robot(cls, value: str) -> str:
        check_part("robot", value)
        return value

    @field_validator("connect", "listen")
    @classmethod
    def _endpoints(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        for endpoint in value:
            proto, _, addr = endpoint.partition("/")
            if proto not in ("tcp", "udp", "tls", "quic", "unixsock-stream") or not addr:
                raise ValueError(f"endpoint {endpoint!r} is not <proto>/<address>")
        return value

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None, **overrides: object) -> "BusConfig":
        """Defaults, then the environment, then ``overrides`` (non-None values)."""
        env = os.environ if env is None else env
        values: dict[str, object] = {}
        if v := env.get(f"{ENV_PREFIX}ROBOT"):
            values["robot"] = v
        if v := env.get(f"{ENV_PREFIX}ZENOH_MODE"):
            values["mode"] = v
        if v := env.get(f"{ENV_PREFIX}ZENOH_CONNECT"):
            values["connect"] = tuple(e.strip() for e in v.split(",") if e.strip())
        if v := env.get(f"{ENV_PREFIX}ZENOH_LISTEN"):
            values["listen"] = tuple(e.strip() for e in v.split(",") if e.strip())
        if v := env.get(f"{ENV_PREFIX}ZENOH_CONFIG"):
            values["zenoh_config"] = Path(v)
        values.update({k: v for k, v in overrides.items() if v is not None})
        try:
            return cls.model_validate(values)
        except ValueError as exc:
            raise ConfigError(f"bus configuration: {exc}") from exc

    def to_zenoh(self):  # -> zenoh.Config; zenoh imported lazily (nothing heavy at import time)
        """The zenoh configuration. With ``zenoh_config`` the file is the base and only settings
        given explicitly (environment, command line) override it; otherwise loopback defaults."""
        import zenoh

        explicit = self.model_fields_set
        if self.zenoh_config is not None:
            if not self.zenoh_config.is_file():
                raise ConfigError(f"zenoh_config: no such file {self.zenoh_config}")
            try:
                conf = zenoh.Config.from_file(str(self.zenoh_config))
            except zenoh.ZError as exc:
                raise ConfigError(f"zenoh_config {self.zenoh_config}: {exc}") from exc
        else:
            conf = zenoh.Config()
            # Loopback only, no multicast: never announce ourselves on a network we were not told of.
            conf.insert_json5("scouting/multicast/enabled", "false")
            explicit = set(type(self).model_fields)

        def put(path: str, value: object) -> None:
            conf.insert_json5(path, json.dumps(value))

        if "mode" in explicit:
            put("mode", self.mode)
        if self.mode == "router":
            if "listen" in explicit or self.zenoh_config is None:
                put("listen/endpoints", list(self.listen or (DEFAULT_ENDPOINT,)))
            if "connect" in self.model_fields_set:
                put("connect/endpoints", list(self.connect))
            return conf
        if "connect" in explicit:
            put("connect/endpoints", list(self.connect))
        if "connect_timeout_s" in explicit:
            put("connect/timeout_ms", int(self.connect_timeout_s * 1000))
        if self.listen and "listen" in explicit:
            put("listen/endpoints", list(self.listen))
        elif self.mode == "peer" and self.zenoh_config is None:
            put("listen/endpoints", ["tcp/127.0.0.1:0"])
        return conf
