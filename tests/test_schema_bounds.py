"""Bounded input: every string of every bus message has a maximum length (schema walk), the decoder
refuses a longer one naming the field, and producers clip free text instead of crashing on it."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any, Literal

import msgpack
import pytest
from pydantic import Field

from common.bus import keys
from common.bus.action import ActionServer
from common.errors import DecodeError
from common.runtime.service import Service, _Heartbeat
from common.runtime.settings import ServiceSettings
from common.runtime.supervisor import SupervisorService
from common.schemas import REGISTRY, EStop, Heartbeat, MapRequest, ServiceEvent, Struct
from common.schemas.codec import decode, encode
from common.schemas.contract import current_schemas, unbounded
from common.schemas.types import ELLIPSIS, TEXT_MAX, ShortText, clip
from common.testing import sample_messages

SCHEMAS = current_schemas()
SAMPLES = sample_messages()
LONG = "x" * 5000


# ----------------------------------------------------------------------------- the schema walk


@pytest.mark.parametrize("schema_id", sorted(REGISTRY))
def test_every_string_of_every_message_is_bounded(schema_id: str) -> None:
    problems = unbounded(SCHEMAS[schema_id])
    assert problems == [], f"{schema_id}: bound these (see common/schemas/types.py: ShortText, Text, Address): {problems}"


class _Loose(Struct):
    """Each way text can be unbounded, next to its bounded twin."""

    name: str
    kind: Literal["a", "b"] = "a"
    note: ShortText | None = None
    names: tuple[ShortText, ...] = ()
    faults: tuple[ShortText, ...] = Field(default=(), max_length=8)
    rates: dict[str, float] = Field(default_factory=dict)
    payload: bytes = b""
    point: tuple[float, ...] = ()


def test_the_walk_names_each_unbounded_path() -> None:
    assert unbounded(_Loose.model_json_schema()) == [
        "_Loose.name: string without maxLength",
        "_Loose.names: array of text without maxItems",
        "_Loose.rates: map without maxProperties",
        "_Loose.rates: map keys without maxLength",
        "_Loose.payload: string without maxLength",
    ]


def _top_level_string_bounds(schema: dict[str, Any]) -> dict[str, int]:
    bounds = {}
    for name, node in schema.get("properties", {}).items():
        for alt in node.get("anyOf", [node]):
            if alt.get("type") == "string" and "maxLength" in alt and alt.get("format") != "binary":
                bounds[name] = alt["maxLength"]
    return bounds


CASES = [(sid, name, limit) for sid in sorted(REGISTRY) for name, limit in _top_level_string_bounds(SCHEMAS[sid]).items()]


@pytest.mark.parametrize(("schema_id", "name", "limit"), CASES, ids=[f"{s}.{n}" for s, n, _ in CASES])
def test_a_string_one_over_its_bound_is_refused_at_decode(schema_id: str, name: str, limit: int) -> None:
    sid, body = msgpack.unpackb(encode(SAMPLES[schema_id]))
    body[name] = "x" * (limit + 1)
    with pytest.raises(DecodeError) as caught:
        decode(msgpack.packb([sid, body]), REGISTRY[schema_id], key="mg/robot1/test")
    assert (caught.value.schema, caught.value.field) == (schema_id, name)


def test_an_estop_with_a_5000_character_source_is_refused_naming_key_schema_and_field() -> None:
    key = keys.ESTOP.key("robot1")
    body = {"stamp_ns": 1, "engaged": True, "source": LONG, "reason": "pressed"}
    with pytest.raises(DecodeError) as caught:
        decode(msgpack.packb([EStop.schema_id(), body]), EStop, key=key)
    assert (caught.value.key, caught.value.schema, caught.value.field) == (key, "mg.EStop.v1", "source")
    assert "64 characters" in caught.value.reason
    body["source"] = "s" * 64
    assert decode(msgpack.packb([EStop.schema_id(), body]), EStop, key=key).source == "s" * 64


# ----------------------------------------------------------------------------- producers clip


def test_clip() -> None:
    assert clip("short") == "short"
    assert clip("x" * TEXT_MAX) == "x" * TEXT_MAX
    cut = clip(LONG, 64)
    assert len(cut) == 64 and cut.endswith(ELLIPSIS) and cut.startswith("x" * 63)
    with pytest.raises(ValueError):
        clip(LONG, 0)


class _Publisher:
    key = "mg/robot1/test/out"

    def __init__(self) -> None:
        self.sent: list[Any] = []

    def put(self, message: Any) -> None:
        encode(message)  # what the real publisher does first
        self.sent.append(message)


class _Bus:
    """The few calls the heartbeat and the action server make, recorded."""

    def __init__(self) -> None:
        self.out = _Publisher()
        self.loop = None

    def publisher(self, topic: Any, **parts: str) -> _Publisher:
        return self.out

    def publish_counts(self) -> dict[str, int]:
        return {}

    async def publish(self, topic: Any, message: Any, **parts: str) -> None:
        self.out.put(message)

    def serve_wildcard(self, query: Any, handler: Any) -> SimpleNamespace:
        return SimpleNamespace(close=lambda: None)


class _Chatty(Service[ServiceSettings]):
    name = "chatty"


def test_a_service_with_a_5000_character_detail_still_sends_its_heartbeat() -> None:
    bus = _Bus()
    service = _Chatty(ServiceSettings(), bus, None, None)  # type: ignore[arg-type]  # run() is not called
    service.set_health("degraded", LONG)
    service.device_health("camera", False, LONG)  # a quiet device's text is joined in front
    _Heartbeat(service, "chatty-1").send()
    [beat] = bus.out.sent
    assert isinstance(beat, Heartbeat) and beat.state == "degraded"
    assert len(beat.detail) == TEXT_MAX and beat.detail.endswith(ELLIPSIS)


def test_a_service_event_with_a_5000_character_detail_is_clipped() -> None:
    events = _Publisher()
    SupervisorService._event(SimpleNamespace(_events=events), "gripper", "gave_up", 3, exit_code=2, detail=LONG)  # type: ignore[arg-type]
    [event] = events.sent
    assert isinstance(event, ServiceEvent) and len(event.detail) == TEXT_MAX


async def test_an_action_server_clips_long_reasons_and_details() -> None:
    bus = _Bus()
    server = ActionServer(bus, keys.GRASP, lambda ctx: None, check=lambda goal: LONG)  # type: ignore[arg-type,return-value]
    goal = MapRequest()  # any goal reaching check(): the server clips what check() says
    answer = await server._on_goal(goal, "mg/robot1/motion/grasp/goal/g1")  # type: ignore[arg-type]
    assert not answer.accepted and len(answer.reason) == TEXT_MAX
    await server._status("g1", "aborted", f"RuntimeError: {LONG}")  # an exception's text
    [status] = bus.out.sent
    assert status.state == "aborted" and len(status.detail) == TEXT_MAX
