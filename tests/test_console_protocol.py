"""The console's browser protocol: every page message parses to its model or is refused naming the
type or field; the JSON Schema console.js reads is the models' (exported, not stale); what the
bridge sends is one of the console messages, as the page gets it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from services.console import protocol as p
from services.console.render import map_message


def test_the_exported_schema_is_the_models():
    assert p.SCHEMA_FILE.read_text() == p.render_schema(), "stale: run `python -m services.console.protocol`"
    schema = json.loads(p.SCHEMA_FILE.read_text())
    to_console = {m["properties"]["type"]["const"] for m in schema["viewer_to_console"]["$defs"].values() if "type" in m.get("properties", {})}
    assert to_console == {"stop", "ping", "take_control", "release_control", "prompt", "confirm", "cancel", "ptt"}


def test_the_pages_messages_parse_to_their_models():
    assert isinstance(p.parse_viewer_message({"type": "stop"}), p.Stop)
    assert p.parse_viewer_message({"type": "ping", "t": 12.5}).t == 12.5
    confirm = p.parse_viewer_message({"type": "confirm", "profile": "fragile"})
    assert isinstance(confirm, p.Confirm) and confirm.profile == "fragile" and confirm.prompt_id is None
    prompt = p.parse_viewer_message({"type": "prompt", "frame": {"camera_id": "wrist", "sequence": 3, "stamp_ns": 9},
                                     "strokes": [{"kind": "lasso", "points": [[1, 2], [3, 4]]}]})
    assert isinstance(prompt, p.Prompt) and prompt.strokes[0].points == [(1.0, 2.0), (3.0, 4.0)]


@pytest.mark.parametrize("data, match", [
    ([1, 2], "a message is a JSON object, got list"),
    ({"kind": "stop"}, "unknown message type None"),
    ({"type": "dance"}, "unknown message type 'dance'"),
    ({"type": "ptt"}, r"bad ptt message: Field required \(down\)"),
    ({"type": "confirm", "profile": "crushing"}, r"bad confirm message: .*'fragile', 'normal' or 'firm' \(profile\)"),
    ({"type": "ping", "t": 1, "extra": True}, r"bad ping message: Extra inputs are not permitted \(extra\)"),
    ({"type": "prompt", "frame": {"camera_id": "wrist", "sequence": 1, "stamp_ns": 1}, "points": [{"x": float("nan"), "y": 1}]},
     r"bad prompt message: .*finite.* \(points.0.x\)"),
])
def test_a_bad_message_is_refused_naming_what_is_wrong(data, match):
    with pytest.raises(p.ProtocolError, match=match):
        p.parse_viewer_message(data)


def test_what_the_console_sends_is_one_of_its_messages():
    from pydantic import TypeAdapter

    from common.schemas import OccupancyGridMap, Pose2D

    grid = OccupancyGridMap(stamp_ns=1, resolution_m=0.05, origin_x_m=0.0, origin_y_m=0.0, cells=np.zeros((2, 2), np.int8))
    sent = [p.Hello(viewer="v1", operator=None, camera="wrist"), p.Outline(polygon=[], score=None),
            p.Frame(camera_id="wrist", sequence=1, stamp_ns=2, age_ms=None, width=640, height=480),
            p.Result(goal_id="g", outcome="failed", held=False, reason="x"), map_message(grid, Pose2D(x_m=1.0, y_m=0.0, yaw_rad=0.0))]
    adapter = TypeAdapter(p.ConsoleMessage)
    for message in sent:
        as_page_gets_it = json.loads(json.dumps(p.wire(message)))
        assert adapter.validate_python(as_page_gets_it) == message


def test_console_js_speaks_the_exported_schema():
    """The page against the schema it is served with (static/protocol.schema.json): a handler for
    every message the console sends and none for another, only fields a message has read from it
    (in the handler, and in drawMap for the map), and every message it sends one of the viewer's,
    with only that message's fields and all its required ones."""
    import re

    schema = json.loads(p.SCHEMA_FILE.read_text())
    js = (p.SCHEMA_FILE.parent / "console.js").read_text()

    def by_type(side: str) -> dict[str, dict]:
        defs = schema[side]["$defs"].values()
        return {m["properties"]["type"]["const"]: m for m in defs if "type" in m.get("properties", {})}

    to_page, to_console = by_type("console_to_viewer"), by_type("viewer_to_console")
    block = js.split("const handlers = {", 1)[1].split("\n};", 1)[0]
    bodies = dict(re.findall(r"^  (\w+): \(m\) =>(.*?)(?=^  \w+: \(m\) =>|\Z)", block, re.M | re.S))
    assert set(bodies) == set(to_page), f"handlers {sorted(bodies)} against the console's messages {sorted(to_page)}"
    bodies["map"] += js.split("function drawMap(m)", 1)[1].split("\n}\n", 1)[0]
    for kind, body in bodies.items():
        read = set(re.findall(r"\bm\.(\w+)", body))
        assert read <= set(to_page[kind]["properties"]), f"the {kind} handler reads {sorted(read - set(to_page[kind]['properties']))}"

    sent = re.findall(r"send\(\{ type: \"(\w+)\"(.*?)\}\)", js)
    prompt_fields = set(re.findall(r"prompt\(\{ (\w+):", js))
    assert {kind for kind, _ in sent} == set(to_console), "the page sends every viewer message, and no other"
    assert prompt_fields == {"points", "box", "strokes", "text"}
    for kind, rest in sent:
        fields = set(re.findall(r"(\w+)\s*:", rest)) | set(re.findall(r",\s*(\w+)\s*(?=,|$)", rest))
        if "...fields" in rest:
            fields |= prompt_fields
        model = to_console[kind]
        assert fields <= set(model["properties"]), f"{kind} sends {sorted(fields - set(model['properties']))}"
        missing = set(model.get("required", ())) - {"type"} - fields
        assert not missing, f"{kind} lacks its required {sorted(missing)}"
