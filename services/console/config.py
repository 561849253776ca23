"""Settings of the console service (units in the names; see `mobigrasp run console --print-settings`)."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field

from common.runtime.settings import ServiceSettings


class ConsoleSettings(ServiceSettings):
    """Operator console: the web page and its bridge to the bus."""

    http_host: str = Field(default="127.0.0.1", description="address the web server listens on (0.0.0.0: every interface of the robot computer)")
    http_port: int = Field(default=8080, ge=0, le=65535, description="its port (0: any free one, logged)")
    tls_cert: Path | None = Field(default=None, description="a certificate (PEM) to serve https: browsers give a page its microphone only on https or localhost")
    tls_key: Path | None = Field(default=None, description="the certificate's key (PEM)")
    camera: str = Field(default="wrist", description="the camera shown")
    video_fps: float = Field(default=15.0, gt=0.0, le=60.0, description="frames sent to each viewer at most, per second")
    jpeg_quality: int = Field(default=75, ge=20, le=100, description="JPEG quality of the frames sent")
    map_period_s: float = Field(default=2.0, gt=0.0, description="how often the base's map is fetched while a viewer is connected, s")
    viewer_queue: int = Field(default=64, ge=8, le=1024, description="messages waiting for a slow viewer before the oldest non-frame ones are dropped")
