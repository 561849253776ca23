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
  MOBIGRASP_IDENTITY        who this process is on the bus (``common/bus/access.py``): its
                            declarations are checked against the access table
  MOBIGRASP_SECURITY_DIR    a folder of ``mobigrasp security init``: mutual TLS with this identity's
                            certificate (default endpoint tls/127.0.0.1:7447); the router adds its
                            deny-by-default ACL
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from common.bus.keys import check_part
from common.errors import ConfigError

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
SECURE_ENDPOINT = "tls/127.0.0.1:7447"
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
    identity: str | None = Field(default=None, description="who this process is on the bus (common/bus/access.py)")
    security_dir: Path | None = Field(default=None, description="certificates (mobigrasp security init): mutual TLS")
    zenoh_overrides: dict[str, Any] = Field(default_factory=dict, description="zenoh config paths and values applied last "
                                            "(e.g. {'transport/link/tls': {...}}): for measurements and tools")

    @field_validator("identity")
    @classmethod
    def _identity(cls, value: str | None) -> str | None:
        from common.bus.access import IDENTITIES

        if value is not None and value not in IDENTITIES:
            raise ValueError(f"identity {value!r} is not one of {', '.join(IDENTITIES)}")
        return value

    @property
    def secure(self) -> bool:
        return self.security_dir is not None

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
        if v := env.get(f"{ENV_PREFIX}IDENTITY"):
            values["identity"] = v
        if v := env.get(f"{ENV_PREFIX}SECURITY_DIR"):
            values["security_dir"] = Path(v)
        values.update({k: v for k, v in overrides.items() if v is not None})
        if values.get("security_dir") is not None:
            if "connect" not in values:
                values["connect"] = (SECURE_ENDPOINT,)
            if "listen" not in values and values.get("mode") == "router":
                values["listen"] = (SECURE_ENDPOINT,)
        try:
            config = cls.model_validate(values)
        except ValueError as exc:
            raise ConfigError(f"bus configuration: {exc}") from exc
        config.check_secure()
        return config

    def check_secure(self) -> None:
        """A secure bus speaks TLS only, and a client on it has an identity with a certificate."""
        if self.security_dir is None:
            return
        from common import security

        plain = [e for e in (*self.connect, *self.listen) if not e.startswith("tls/")]
        if plain:
            raise ConfigError(f"a secure bus ({self.security_dir}) speaks TLS only: {', '.join(plain)} is not a tls/ endpoint")
        if not security.ca_path(self.security_dir).is_file():
            raise ConfigError(f"{self.security_dir} has no ca.pem: run mobigrasp security init")
        who = security.ROUTER if self.mode == "router" else self.identity
        if who is None:
            raise ConfigError("a secure bus needs this process's identity (MOBIGRASP_IDENTITY or --identity)")
        if not security.key_path(self.security_dir, who).is_file():
            raise ConfigError(f"{self.security_dir} has no certificate and key for {who!r} (identities/{who}/)")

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
        if self.security_dir is not None:  # mutual TLS with this process's own certificate
            from common import security

            self.check_secure()
            tls = security.router_tls(self.security_dir) if self.mode == "router" else security.client_tls(self.security_dir, self.identity or "")
            put("transport/link/tls", tls)
            if self.mode == "router":
                from common.bus.access import router_acl

                put("access_control", router_acl(self.robot))
        if self.mode == "router":
            if "listen" in explicit or self.zenoh_config is None:
                put("listen/endpoints", list(self.listen or (DEFAULT_ENDPOINT,)))
            if "connect" in self.model_fields_set:
                put("connect/endpoints", list(self.connect))
            for path, value in self.zenoh_overrides.items():
                put(path, value)
            return conf
        if "connect" in explicit:
            put("connect/endpoints", list(self.connect))
        if "connect_timeout_s" in explicit:
            put("connect/timeout_ms", int(self.connect_timeout_s * 1000))
        if self.listen and "listen" in explicit:
            put("listen/endpoints", list(self.listen))
        elif self.mode == "peer" and self.zenoh_config is None:
            put("listen/endpoints", ["tcp/127.0.0.1:0"])
        for path, value in self.zenoh_overrides.items():
            put(path, value)
        return conf
