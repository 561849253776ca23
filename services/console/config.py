"""Settings of the console service (units in the names; see `mobigrasp run console --print-settings`)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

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
    auth: Literal["pairing", "none"] = Field(default="pairing", description="pairing: log in with the operator or the viewer code; "
                                             "none: whoever reaches the page operates (a loopback http_host only)")
    operator_code: str = Field(default="", description="the operator's pairing code (empty: a new one each start, logged and "
                               "written to state_dir/<robot>.codes, mode 0600)")
    viewer_code: str = Field(default="", description="the viewers' pairing code (empty: a new one each start, as above)")
    state_dir: Path = Field(default=Path("run/console"), description="where the pairing codes are written")
    session_ttl_s: float = Field(default=12 * 3600.0, gt=0.0, description="a login lasts this long, s")
    allowed_origins: tuple[str, ...] = Field(default=(), description="origins besides the console's own (loopback and http_host) whose "
                                             "pages may open the WebSocket, e.g. https://robot.local:8080")
    max_viewers: int = Field(default=16, ge=1, le=256, description="connected pages at most; one more is refused (503)")
    prompt_rate_hz: float = Field(default=1.0, gt=0.0, le=20.0, description="prompts a login session (all its sockets) may send per second, sustained")
    prompt_burst: int = Field(default=3, ge=1, le=20, description="prompts a login session may send at once")
