"""The message contract: every message's JSON Schema, exported to ``common/schemas/contract/``, and
the check that a change to a message either keeps old payloads readable or bumps its VERSION.

A contract file is named by schema id (``mg.RGBDFrame.v1.json``); files of older versions stay,
so the history of the wire format is in the tree. ``breaking_changes`` compares two versions of one
message: a property removed or renamed, a type changed, a property added as or made required, or
an enum value removed is breaking; an added optional property or a new enum value is not.
Changes to constraints (bounds, lengths, patterns) and docs are drift: re-export, no bump needed.

That includes a ``maxLength`` (or ``maxItems``) added or lowered: the bytes of a valid payload do
not change, and refusing an over-long value from any peer, old or new, is what the bound is for.
What a tighter bound must not refuse is what producers really send; ``tests/test_golden.py``
decodes every golden payload (realistic values) with the current classes, so a bound below them
fails there, not here. ``unbounded`` finds the text no bound limits at all.
"""

from __future__ import annotations

import json
import sys
from collections import Counter
from pathlib import Path
from typing import Any

import common.schemas  # noqa: F401  # importing the package registers every message
from common.schemas.message import REGISTRY

CONTRACT_DIR = Path(__file__).resolve().parent / "contract"
EXPORT_COMMAND = "mobigrasp schema export"

JsonSchema = dict[str, Any]


def current_schemas() -> dict[str, JsonSchema]:
    """Schema id -> the JSON Schema of the registered message, with its id and version."""
    schemas: dict[str, JsonSchema] = {}
    for sid in sorted(REGISTRY):
        cls = REGISTRY[sid]
        schema = cls.model_json_schema()
        schema["x-mobigrasp-schema"] = sid
        schema["x-mobigrasp-version"] = cls.VERSION
        schemas[sid] = schema
    return schemas


def render(schema: JsonSchema) -> str:
    """The canonical text of a contract file: sorted keys, indent 2, trailing newline."""
    return json.dumps(schema, sort_keys=True, indent=2, ensure_ascii=False) + "\n"


def export(directory: Path = CONTRACT_DIR) -> list[Path]:
    """Write ``<schema_id>.json`` for every current message (files of other ids are kept).
    Returns the paths of the current messages' files; unchanged files are not rewritten."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for sid, schema in current_schemas().items():
        path = directory / f"{sid}.json"
        text = render(schema)
        if not path.exists() or path.read_text(encoding="utf-8") != text:
            path.write_text(text, encoding="utf-8")
        paths.append(path)
    return paths


def check_contracts(directory: Path = CONTRACT_DIR) -> list[str]:
    """Problems between the current messages and the contract files in ``directory``: breaking
    changes under an unchanged VERSION, non-breaking drift, and missing files. Empty when in sync."""
    directory = Path(directory)
    problems: list[str] = []
    for sid, schema in current_schemas().items():
        path = directory / f"{sid}.json"
        if not path.exists():
            problems.append(f"{sid}: no contract file {path.name}; export it with `{EXPORT_COMMAND}`")
            continue
        try:
            committed = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            problems.append(f"{sid}: contract file {path.name} is unreadable ({exc})")
            continue
        breaks = breaking_changes(committed, schema)
        if breaks:
            # Re-exporting would hide the break: old payloads would stop decoding under the same id.
            problems.extend(f"{sid}: {change} (breaking: bump VERSION)" for change in breaks)
        elif json.loads(render(schema)) != committed:
            problems.append(f"{sid}: schema differs from {path.name}; re-export with `{EXPORT_COMMAND}`")
    return problems


def breaking_changes(old: JsonSchema, new: JsonSchema) -> list[str]:
    """The changes from ``old`` to ``new`` (two JSON Schemas of the same message) that break
    decoding of old payloads by new code or of new payloads by old code, as readable lines
    naming the path (``RGBDFrame.depth_scale_m: type number -> string``)."""
    name = new.get("title") or old.get("title") or "message"
    out: list[str] = []
    if old.get("title") != new.get("title"):
        out.append(f"{name}: message name {old.get('title')!r} -> {new.get('title')!r}")
    _Comparison(old, new, out).node(old, new, name)
    return out


class _Comparison:
    """One walk over two schema documents, resolving ``$ref`` into each document's ``$defs``."""

    def __init__(self, old_doc: JsonSchema, new_doc: JsonSchema, out: list[str]) -> None:
        self.docs = (old_doc, new_doc)
        self.out = out
        self.active: set[tuple[str, str]] = set()

    def node(self, old: Any, new: Any, path: str) -> None:
        old_alts = [self._inline(a, 0) for a in _alternatives(old)]
        new_alts = [self._inline(a, 1) for a in _alternatives(new)]
        old_kinds = [_kind(a) for a in old_alts]
        new_kinds = [_kind(a) for a in new_alts]
        if Counter(old_kinds) != Counter(new_kinds):
            self.out.append(f"{path}: type {_describe(old_kinds)} -> {_describe(new_kinds)}")
            return
        remaining = list(new_alts)
        for old_alt in old_alts:
            match = next(a for a in remaining if _kind(a) == _kind(old_alt))
            remaining.remove(match)
            self.single(old_alt, match, path)

    def single(self, old: Any, new: Any, path: str) -> None:
        if not (isinstance(old, dict) and isinstance(new, dict)):
            if old != new:
                self.out.append(f"{path}: schema {old!r} -> {new!r}")
            return
        if "$ref" in old:  # same target name on both sides (the kinds matched)
            key = (old["$ref"], new["$ref"])
            if key in self.active:
                return  # a recursive struct: its fields are being compared further up
            self.active.add(key)
            try:
                self.single(self._resolve(old, 0), self._resolve(new, 1), path)
            finally:
                self.active.discard(key)
            return
        old_array, new_array = old.get("x-mobigrasp-array"), new.get("x-mobigrasp-array")
        if old_array != new_array:
            self.out.append(f"{path}: array {_array_text(old_array)} -> {_array_text(new_array)}")
        if old.get("format") != new.get("format"):
            self.out.append(f"{path}: format {old.get('format')} -> {new.get('format')}")
        self._enum(old, new, path)
        self._items(old, new, path)
        if "properties" in old or "properties" in new:
            self._struct(old, new, path)
        old_extra, new_extra = old.get("additionalProperties"), new.get("additionalProperties")
        if isinstance(old_extra, dict) and isinstance(new_extra, dict):
            self.node(old_extra, new_extra, f"{path}{{}}")
        elif isinstance(old_extra, dict) != isinstance(new_extra, dict) and "properties" not in new:
            self.out.append(f"{path}: map values {old_extra!r} -> {new_extra!r}")

    def _inline(self, node: Any, side: int) -> Any:
        """A ``$ref`` to a named value type (an enum, not a struct) as the type it names: a
        ``Literal`` turned into an ``Enum`` is the same on the wire."""
        if isinstance(node, dict) and "$ref" in node:
            target = self._resolve(node, side)
            if "properties" not in target and "x-unresolved-ref" not in target:
                return target
        return node

    def _resolve(self, node: JsonSchema, side: int) -> JsonSchema:
        ref = node["$ref"]
        target = self.docs[side].get("$defs", {}).get(_ref_name(ref))
        if not ref.startswith("#/$defs/") or target is None:
            return {"x-unresolved-ref": ref}
        return target

    def _enum(self, old: JsonSchema, new: JsonSchema, path: str) -> None:
        if "enum" not in old and "enum" not in new:
            return
        if "enum" not in new:
            return  # any value of the type is accepted now
        if "enum" not in old:
            self.out.append(f"{path}: values restricted to {new['enum']!r}")
            return
        removed = [v for v in old["enum"] if v not in new["enum"]]
        if removed:
            self.out.append(f"{path}: enum values removed: {removed!r}")

    def _items(self, old: JsonSchema, new: JsonSchema, path: str) -> None:
        old_prefix, new_prefix = old.get("prefixItems"), new.get("prefixItems")
        if (old_prefix is None) != (new_prefix is None):
            shape = {True: "tuple", False: "list"}
            self.out.append(f"{path}: {shape[old_prefix is not None]} -> {shape[new_prefix is not None]}")
            return
        if old_prefix is not None and new_prefix is not None:  # both or neither, checked above
            if len(old_prefix) != len(new_prefix):
                self.out.append(f"{path}: tuple of {len(old_prefix)} -> tuple of {len(new_prefix)}")
                return
            for i, (o, n) in enumerate(zip(old_prefix, new_prefix)):
                self.node(o, n, f"{path}[{i}]")
        old_items, new_items = old.get("items"), new.get("items")
        if isinstance(old_items, dict) and isinstance(new_items, dict):
            self.node(old_items, new_items, f"{path}[]")
        elif old_items != new_items and old_prefix is None:
            self.out.append(f"{path}: items {old_items!r} -> {new_items!r}")

    def _struct(self, old: JsonSchema, new: JsonSchema, path: str) -> None:
        old_props, new_props = old.get("properties", {}), new.get("properties", {})
        old_required, new_required = set(old.get("required", ())), set(new.get("required", ()))
        for name in old_props:
            if name not in new_props:
                self.out.append(f"{path}.{name}: property removed")
        for name, schema in new_props.items():
            if name not in old_props:
                if name in new_required:
                    self.out.append(f"{path}.{name}: new required property")
                continue
            if name in new_required and name not in old_required:
                self.out.append(f"{path}.{name}: property is now required")
            self.node(old_props[name], schema, f"{path}.{name}")


def unbounded(schema: JsonSchema) -> list[str]:
    """Where a message's JSON Schema lets a peer send any amount of text, as readable lines naming
    the path (``EStop.source: string without maxLength``): a string (or bytes) with no
    ``maxLength`` (an enum or a const is bounded by its values), an array holding text with no
    ``maxItems``, a map with no ``maxProperties`` or with keys of no ``maxLength``."""
    out: list[str] = []
    _Bounds(schema, out).node(schema, schema.get("title") or "message")
    return out


class _Bounds:
    """One walk over a schema document, resolving ``$ref`` into its ``$defs``."""

    def __init__(self, doc: JsonSchema, out: list[str]) -> None:
        self.doc = doc
        self.out = out
        self.active: set[str] = set()

    def node(self, node: Any, path: str) -> bool:
        """Report the unbounded text in ``node``; whether it holds text at all."""
        if not isinstance(node, dict):
            return False
        if "$ref" in node:
            ref = node["$ref"]
            if ref in self.active:
                return False  # a recursive struct: its fields are being walked further up
            self.active.add(ref)
            try:
                return self.node(self.doc.get("$defs", {}).get(_ref_name(ref)), path)
            finally:
                self.active.discard(ref)
        alternatives = [self.node(alt, path) for key in ("anyOf", "oneOf", "allOf") for alt in node.get(key, ())]
        fields = [self.node(sub, f"{path}.{name}") for name, sub in node.get("properties", {}).items()]
        members = [self.node(sub, f"{path}[{i}]") for i, sub in enumerate(node.get("prefixItems", ()))]
        holds = any(alternatives) or any(fields) or any(members)
        kinds = node.get("type", ())
        if "string" in ([kinds] if isinstance(kinds, str) else kinds) and "enum" not in node and "const" not in node:
            holds = True
            if "maxLength" not in node:
                self.out.append(f"{path}: string without maxLength")
        if self.node(node.get("items"), f"{path}[]"):
            holds = True
            if "maxItems" not in node:
                self.out.append(f"{path}: array of text without maxItems")
        if isinstance(node.get("additionalProperties"), dict):
            holds = True  # the keys are text
            self.node(node["additionalProperties"], f"{path}{{}}")
            if "maxProperties" not in node:
                self.out.append(f"{path}: map without maxProperties")
            if "maxLength" not in node.get("propertyNames", {}):
                self.out.append(f"{path}: map keys without maxLength")
        return holds


def _alternatives(node: Any) -> list[Any]:
    if isinstance(node, dict):
        for key in ("anyOf", "oneOf"):
            if isinstance(node.get(key), list):
                return [alt for item in node[key] for alt in _alternatives(item)]
    return [node]


def _ref_name(ref: str) -> str:
    return ref.rsplit("/", 1)[-1]


def _kind(node: Any) -> str:
    """What an alternative is, for matching alternatives and naming types in messages."""
    if not isinstance(node, dict):
        return repr(node)
    if "$ref" in node:
        return _ref_name(node["$ref"])
    if "const" in node:
        return f"const {node['const']!r}"
    if "x-mobigrasp-array" in node:
        return "NDArray"
    kind = node.get("type", "any")
    return "|".join(kind) if isinstance(kind, list) else str(kind)


def _describe(kinds: list[str]) -> str:
    return " | ".join(kinds)


def _array_text(spec: Any) -> str:
    if not isinstance(spec, dict):
        return "none"
    return ", ".join(f"{k}={spec.get(k)}" for k in ("dtype", "ndim", "channels", "wire"))


def main(argv: list[str] | None = None) -> int:
    """``python -m common.schemas.contract export|check``: write or verify the contract files."""
    args = sys.argv[1:] if argv is None else argv
    if args == ["export"]:
        for path in export():
            print(path)
        return 0
    if args == ["check"]:
        problems = check_contracts()
        for line in problems:
            print(line)
        return 1 if problems else 0
    print("usage: python -m common.schemas.contract export|check", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
