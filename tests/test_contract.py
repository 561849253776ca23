"""The message contract: the committed JSON Schemas match the code, and the compatibility check
tells a breaking change (bump VERSION) from a harmless one (re-export)."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import pytest
from pydantic import ConfigDict

from common.schemas import REGISTRY, RGBDFrame
from common.schemas.contract import CONTRACT_DIR, breaking_changes, check_contracts, current_schemas, export, render


def test_committed_contracts_match_the_code() -> None:
    assert check_contracts(CONTRACT_DIR) == []


def test_contract_files_are_canonical() -> None:
    for path in sorted(CONTRACT_DIR.glob("*.json")):
        text = path.read_text(encoding="utf-8")
        schema = json.loads(text)
        assert render(schema) == text, path.name
        assert path.name == f"{schema['x-mobigrasp-schema']}.json"


def test_current_schemas_carry_id_and_version() -> None:
    schemas = current_schemas()
    assert sorted(schemas) == sorted(REGISTRY)
    for sid, schema in schemas.items():
        assert schema["x-mobigrasp-schema"] == sid
        assert schema["x-mobigrasp-version"] == REGISTRY[sid].VERSION
        assert schema["title"] == REGISTRY[sid].SCHEMA


# ------------------------------------------------------------------------ breaking_changes units

BASE: dict[str, Any] = {
    "title": "Thing",
    "type": "object",
    "additionalProperties": False,
    "properties": {
        "count": {"type": "integer", "minimum": 0},
        "mode": {"type": "string", "enum": ["a", "b"], "default": "a"},
        "pose": {"$ref": "#/$defs/Pose"},
        "note": {"anyOf": [{"type": "string"}, {"type": "null"}], "default": None},
        "points": {"type": "array", "items": {"type": "array", "prefixItems": [{"type": "number"}] * 2}},
        "image": {"type": "object", "x-mobigrasp-array": {"dtype": "uint8", "ndim": 3, "channels": 3, "wire": "color"}},
        "rates": {"type": "object", "additionalProperties": {"type": "number"}},
    },
    "required": ["count", "pose", "points", "image"],
    "$defs": {
        "Pose": {
            "title": "Pose",
            "type": "object",
            "properties": {"x_m": {"type": "number"}, "y_m": {"type": "number"}},
            "required": ["x_m", "y_m"],
        },
    },
}


def _changed(edit) -> list[str]:
    new = copy.deepcopy(BASE)
    edit(new)
    return breaking_changes(BASE, new)


def test_identical_is_compatible() -> None:
    assert breaking_changes(BASE, copy.deepcopy(BASE)) == []


def test_property_removed() -> None:
    assert _changed(lambda s: s["properties"].pop("mode")) == ["Thing.mode: property removed"]


def test_property_renamed() -> None:
    def rename(s: dict) -> None:
        s["properties"]["number"] = s["properties"].pop("count")
        s["required"] = ["number" if r == "count" else r for r in s["required"]]

    assert _changed(rename) == ["Thing.count: property removed", "Thing.number: new required property"]


def test_property_retyped() -> None:
    assert _changed(lambda s: s["properties"]["count"].update(type="string")) == [
        "Thing.count: type integer -> string"
    ]


def test_nested_struct_retyped() -> None:
    changes = _changed(lambda s: s["$defs"]["Pose"]["properties"]["x_m"].update(type="string"))
    assert changes == ["Thing.pose.x_m: type number -> string"]


def test_struct_replaced_by_another() -> None:
    def swap(s: dict) -> None:
        s["$defs"]["Pose3"] = s["$defs"].pop("Pose")
        s["properties"]["pose"] = {"$ref": "#/$defs/Pose3"}

    assert _changed(swap) == ["Thing.pose: type Pose -> Pose3"]


def test_nullable_added_or_removed() -> None:
    made_optional = _changed(lambda s: s["properties"].update(count={"anyOf": [{"type": "integer"}, {"type": "null"}]}))
    assert made_optional == ["Thing.count: type integer -> integer | null"]
    assert _changed(lambda s: s["properties"].update(note={"type": "string"})) == ["Thing.note: type string | null -> string"]


def test_tuple_items_and_map_values_retyped() -> None:
    assert _changed(lambda s: s["properties"]["points"]["items"]["prefixItems"].append({"type": "number"})) == [
        "Thing.points[]: tuple of 2 -> tuple of 3"
    ]
    assert _changed(lambda s: s["properties"]["rates"]["additionalProperties"].update(type="string")) == [
        "Thing.rates{}: type number -> string"
    ]


def test_array_spec_changed() -> None:
    changes = _changed(lambda s: s["properties"]["image"]["x-mobigrasp-array"].update(wire="raw"))
    assert len(changes) == 1 and changes[0].startswith("Thing.image: array") and "wire=raw" in changes[0]


def test_required_property_added() -> None:
    def add(s: dict) -> None:
        s["properties"]["stamp_ns"] = {"type": "integer"}
        s["required"].append("stamp_ns")

    assert _changed(add) == ["Thing.stamp_ns: new required property"]


def test_optional_property_made_required() -> None:
    assert _changed(lambda s: s["required"].append("mode")) == ["Thing.mode: property is now required"]


def test_optional_property_added_is_compatible() -> None:
    assert _changed(lambda s: s["properties"].update(extra={"type": "boolean", "default": False})) == []


def test_docs_and_constraints_are_not_breaking() -> None:
    def retouch(s: dict) -> None:
        s["description"] = "a thing"
        s["properties"]["count"]["minimum"] = 1
        s["$defs"]["Pose"]["properties"]["x_m"]["title"] = "X"

    assert _changed(retouch) == []


def test_a_bound_added_or_lowered_is_drift_only() -> None:
    # What a tighter bound may refuse is checked on real payloads: tests/test_golden.py decodes them.
    bounded = copy.deepcopy(BASE)
    bounded["properties"]["note"]["anyOf"][0]["maxLength"] = 1024
    tighter = copy.deepcopy(bounded)
    tighter["properties"]["note"]["anyOf"][0]["maxLength"] = 64
    assert breaking_changes(BASE, bounded) == []
    assert breaking_changes(bounded, tighter) == []


def test_enum_values() -> None:
    assert _changed(lambda s: s["properties"]["mode"].update(enum=["a"])) == ["Thing.mode: enum values removed: ['b']"]
    assert _changed(lambda s: s["properties"]["mode"].update(enum=["a", "b", "c"])) == []


def test_a_literal_turned_into_a_named_enum_is_the_same_on_the_wire() -> None:
    def to_enum(values):
        def edit(s):
            s["properties"]["mode"] = {"$ref": "#/$defs/Mode", "default": "a"}
            s["$defs"]["Mode"] = {"title": "Mode", "type": "string", "enum": values}
        return edit
    assert _changed(to_enum(["a", "b"])) == []
    assert _changed(to_enum(["a"])) == ["Thing.mode: enum values removed: ['b']"]
    assert _changed(lambda s: s["$defs"].update(Mode={"title": "Mode", "type": "integer", "enum": [1, 2]})
                    or s["properties"].update(mode={"$ref": "#/$defs/Mode"})) == ["Thing.mode: type string -> integer"]


def test_recursive_structs_terminate() -> None:
    tree = {
        "title": "Tree", "type": "object", "properties": {"root": {"$ref": "#/$defs/Node"}}, "required": ["root"],
        "$defs": {"Node": {"type": "object", "properties": {
            "value": {"type": "number"},
            "children": {"type": "array", "items": {"$ref": "#/$defs/Node"}},
        }}},
    }
    retyped = copy.deepcopy(tree)
    retyped["$defs"]["Node"]["properties"]["value"]["type"] = "string"
    assert breaking_changes(tree, copy.deepcopy(tree)) == []
    assert breaking_changes(tree, retyped) == ["Tree.root.value: type number -> string"]


# ----------------------------------------------------------------------- check_contracts on files


@pytest.fixture
def contract_dir(tmp_path: Path) -> Path:
    export(tmp_path)
    return tmp_path


def _edit_file(path: Path, edit) -> None:
    schema = json.loads(path.read_text(encoding="utf-8"))
    edit(schema)
    path.write_text(render(schema), encoding="utf-8")


def test_export_keeps_old_versions(contract_dir: Path) -> None:
    old = contract_dir / "mg.RGBDFrame.v0.json"
    old.write_text("{}\n", encoding="utf-8")
    paths = export(contract_dir)
    assert old.exists() and old not in paths
    assert sorted(p.name for p in paths) == sorted(f"{sid}.json" for sid in REGISTRY)
    assert check_contracts(contract_dir) == []


def test_check_reports_a_missing_file(contract_dir: Path) -> None:
    (contract_dir / "mg.EStop.v1.json").unlink()
    [problem] = check_contracts(contract_dir)
    assert problem.startswith("mg.EStop.v1: no contract file")


def test_check_reports_drift(contract_dir: Path) -> None:
    _edit_file(contract_dir / "mg.EStop.v1.json", lambda s: s.update(description="older words"))
    [problem] = check_contracts(contract_dir)
    assert problem.startswith("mg.EStop.v1:") and "re-export with `mobigrasp schema export`" in problem


def test_check_reports_a_break(contract_dir: Path) -> None:
    _edit_file(contract_dir / "mg.EStop.v1.json", lambda s: s["properties"]["engaged"].update(type="integer"))
    assert check_contracts(contract_dir) == [
        "mg.EStop.v1: EStop.engaged: type integer -> boolean (breaking: bump VERSION)"
    ]


class _RetypedFrame(RGBDFrame):
    """RGBDFrame with ``depth_scale_m`` as a string: no SCHEMA of its own, so it is not registered."""

    model_config = ConfigDict(title="RGBDFrame")
    depth_scale_m: str  # type: ignore[assignment]


class _ExtendedFrame(RGBDFrame):
    """RGBDFrame with one more, optional, field."""

    model_config = ConfigDict(title="RGBDFrame")
    exposure_us: float | None = None


def test_a_changed_message_class_is_caught(monkeypatch: pytest.MonkeyPatch) -> None:
    sid = RGBDFrame.schema_id()
    assert "SCHEMA" not in _RetypedFrame.__dict__ and REGISTRY[sid] is RGBDFrame
    committed = json.loads((CONTRACT_DIR / f"{sid}.json").read_text(encoding="utf-8"))
    assert breaking_changes(committed, _RetypedFrame.model_json_schema()) == [
        "RGBDFrame.depth_scale_m: type number -> string"
    ]
    monkeypatch.setitem(REGISTRY, sid, _RetypedFrame)
    assert check_contracts(CONTRACT_DIR) == [
        f"{sid}: RGBDFrame.depth_scale_m: type number -> string (breaking: bump VERSION)"
    ]


def test_an_added_optional_field_is_drift_only(monkeypatch: pytest.MonkeyPatch) -> None:
    sid = RGBDFrame.schema_id()
    committed = json.loads((CONTRACT_DIR / f"{sid}.json").read_text(encoding="utf-8"))
    assert breaking_changes(committed, _ExtendedFrame.model_json_schema()) == []
    monkeypatch.setitem(REGISTRY, sid, _ExtendedFrame)
    [problem] = check_contracts(CONTRACT_DIR)
    assert problem.startswith(f"{sid}: schema differs") and "re-export" in problem
