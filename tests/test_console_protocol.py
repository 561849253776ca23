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
