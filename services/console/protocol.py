"""The console's browser protocol: one model per message type, both ways, over the page's
WebSocket (JSON text; each ``frame`` message is followed by one binary JPEG, and while the talk
button is down the page sends binary 16 kHz int16 audio).

``ViewerMessage`` is what a page may send; ``parse_viewer_message`` turns a decoded JSON object
into one or raises ``ProtocolError`` naming what was wrong (the type, the field). ``ConsoleMessage``
is what the console sends; the bridge builds these models, never free dicts. The JSON Schema of
both (``protocol_schema``) is exported to ``static/protocol.schema.json`` for ``console.js``
(``python -m services.console.protocol`` writes it; a test fails when it is stale), as the bus
messages' contract is.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

from common.errors import MobigraspError
from common.schemas.types import GripProfile

SCHEMA_FILE = Path(__file__).resolve().parent / "static" / "protocol.schema.json"

Finite = Annotated[float, Field(allow_inf_nan=False)]
Pixel = Annotated[float, Field(ge=-1e5, le=1e5, allow_inf_nan=False)]


class ProtocolError(MobigraspError, ValueError):
    """A page's message that is not one of the protocol's: the text names the type or field."""


class _Message(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


# --------------------------------------------------------------------------------- page -> console
class FrameShown(_Message):
    """A frame by camera, sequence and stamp: the one a page shows (from the ``frame`` message
    before its JPEG), and the one an outline was made on."""

    camera_id: str = Field(min_length=1, max_length=64)
    sequence: int = Field(ge=0)
    stamp_ns: int = Field(ge=0)


class PointIn(_Message):
    x: Pixel
    y: Pixel
    positive: bool = True


class StrokeIn(_Message):
    kind: Literal["scribble", "lasso"] = "scribble"
    points: list[tuple[Pixel, Pixel]] = Field(min_length=1, max_length=4096)
    positive: bool = True


class Stop(_Message):
    """The e-stop, from anyone, watcher or operator."""

    type: Literal["stop"]


class Ping(_Message):
    type: Literal["ping"]
    t: Finite | None = None


class TakeControl(_Message):
    """Take control when nobody holds it; ``force``: take it over from the operator who does
    (operators only; logged with both names)."""

    type: Literal["take_control"]
    force: bool = False


class ReleaseControl(_Message):
    type: Literal["release_control"]


class Prompt(_Message):
    """Point out an object on the frame shown: clicks, a box, strokes and/or text."""

    type: Literal["prompt"]
    frame: FrameShown
    points: list[PointIn] = Field(default_factory=list, max_length=64)
    box: tuple[Pixel, Pixel, Pixel, Pixel] | None = None
    strokes: list[StrokeIn] = Field(default_factory=list, max_length=16)
    text: str | None = Field(default=None, max_length=200)


class Confirm(_Message):
    """Grasp the outlined object with ``profile``; with ``prompt_id``, answer voice's question."""

    type: Literal["confirm"]
    profile: GripProfile = "normal"
    prompt_id: str | None = Field(default=None, max_length=64)


class Cancel(_Message):
    type: Literal["cancel"]


class PushToTalk(_Message):
    """The talk button: down starts the audio, up ends the utterance."""

    type: Literal["ptt"]
    down: bool


ViewerMessage = Annotated[Stop | Ping | TakeControl | ReleaseControl | Prompt | Confirm | Cancel | PushToTalk, Field(discriminator="type")]
_VIEWER = TypeAdapter(ViewerMessage)


def parse_viewer_message(data: Any) -> Stop | Ping | TakeControl | ReleaseControl | Prompt | Confirm | Cancel | PushToTalk:
    """The page's message as its model; ``ProtocolError`` naming the type or field that is wrong."""
    if not isinstance(data, dict):
        raise ProtocolError(f"a message is a JSON object, got {type(data).__name__}")
    try:
        return _VIEWER.validate_python(data)
    except ValidationError as exc:
        first = exc.errors(include_url=False)[0]
        if first["type"] in ("union_tag_invalid", "union_tag_not_found"):
            raise ProtocolError(f"unknown message type {data.get('type')!r}") from None
        where = ".".join(str(p) for p in first["loc"][1:])  # the tag first, then the field
        raise ProtocolError(f"bad {data.get('type')} message: {first['msg']}{f' ({where})' if where else ''}") from None


# --------------------------------------------------------------------------------- console -> page
class Hello(_Message):
    type: Literal["hello"] = "hello"
    viewer: str
    operator: str | None
    camera: str
    role: Literal["viewer", "operator"] = "operator"
    """What this page's login allows: a viewer watches and may press STOP, an operator commands."""


class ServiceHealth(_Message):
    state: str
    detail: str
    instance: str
    t: float


class Health(_Message):
    type: Literal["health"] = "health"
    services: dict[str, ServiceHealth]


class Ask(_Message):
    """Voice wants a confirmation (``prompt_id`` None: the question is gone)."""

    type: Literal["ask"] = "ask"
    prompt_id: str | None
    intent: str | None = None
    text: str | None = None


class Control(_Message):
    type: Literal["control"] = "control"
    operator: str | None


class EStopNotice(_Message):
    type: Literal["estop"] = "estop"
    engaged: bool
    by: str


class Pong(_Message):
    type: Literal["pong"] = "pong"
    t: float | None


class Error(_Message):
    type: Literal["error"] = "error"
    message: str


class Outline(_Message):
    """A prompt's segmentation (an empty polygon clears it)."""

    type: Literal["outline"] = "outline"
    polygon: list[list[float]]
    score: float | None
    area_px: int | None = None
    frame: FrameShown | None = None
    backend: str | None = None
    click_to_outline_ms: float | None = None


class Phase(_Message):
    type: Literal["phase"] = "phase"
    phase: str
    detail: str
    goal_id: str
    distance_mm: int | None = None


class Result(_Message):
    type: Literal["result"] = "result"
    goal_id: str
    outcome: str
    held: bool
    reason: str
    phase: str | None = None


class Frame(_Message):
    """Sent before each JPEG: which frame it is, and its age when sent (None: another clock)."""

    type: Literal["frame"] = "frame"
    camera_id: str
    sequence: int
    stamp_ns: int
    age_ms: float | None
    width: int
    height: int


class Track(_Message):
    type: Literal["track"] = "track"
    track_id: str
    lost: bool
    polygon: list[list[float]]
    point_base_m: tuple[float, float, float] | None
    frame_sequence: int


class Transcript(_Message):
    type: Literal["transcript"] = "transcript"
    text: str
    confidence: float
    intent: dict[str, Any] | None
    needs_confirmation: bool


class Pose(_Message):
    x_m: float
    y_m: float
    yaw_rad: float


class Map(_Message):
    """The base's map as a PNG data URL, with the pose, the path and the tracked target on it."""

    type: Literal["map"] = "map"
    png: str | None
    resolution_m: float
    origin: tuple[float, float]
    height: int
    pose: Pose | None
    path: list[list[float]]
    target: tuple[float, float] | None


ConsoleMessage = Annotated[Hello | Health | Ask | Control | EStopNotice | Pong | Error | Outline | Phase | Result | Frame | Track | Transcript
                           | Map, Field(discriminator="type")]


ConsoleModel = Hello | Health | Ask | Control | EStopNotice | Pong | Error | Outline | Phase | Result | Frame | Track | Transcript | Map


def wire(message: ConsoleModel) -> dict[str, Any]:
    """A console message as the JSON object the page gets (every field, None included)."""
    return message.model_dump(mode="json")


def protocol_schema() -> dict[str, Any]:
    """The JSON Schema of both directions, as ``static/protocol.schema.json`` holds it."""
    return {"title": "mobigrasp console protocol",
            "viewer_to_console": TypeAdapter(ViewerMessage).json_schema(),
            "console_to_viewer": TypeAdapter(ConsoleMessage).json_schema()}


def render_schema() -> str:
    return json.dumps(protocol_schema(), sort_keys=True, indent=2) + "\n"


if __name__ == "__main__":
    SCHEMA_FILE.write_text(render_schema())
    print(SCHEMA_FILE, file=sys.stderr)
