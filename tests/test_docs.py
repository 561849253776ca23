"""docs/architecture.md and the README stay true to the code."""

from __future__ import annotations

from common.bus import keys
from common.runtime.supervisor import SERVICES
from tests.support.stack import ROOT


def test_architecture_lists_every_key_and_service():
    text = (ROOT / "docs" / "architecture.md").read_text()
    missing = [k.pattern for k in keys.all_keys() if f"`{k.pattern}`" not in text]
    assert missing == [], f"docs/architecture.md does not list {missing}"
    for name in SERVICES:
        assert f"`services/{name}/`" in text
    for decl in keys.all_keys():
        if isinstance(decl, keys.Topic):
            assert decl.message.schema_id() in text, decl.pattern


def test_readme_shows_the_two_commands():
    text = (ROOT / "README.md").read_text()
    assert "./deploy/demo" in text and "./deploy/test" in text
    ci = (ROOT / ".ci" / "run").read_text()
    assert "deploy/test" in ci


def test_the_keys_table_is_the_access_table():
    """docs/architecture.md's who-talks-to-whom per key is the bus's access table, as generated."""
    from common.bus.access import markdown_table

    text = (ROOT / "docs" / "architecture.md").read_text()
    assert markdown_table() in text, "regenerate it: .venv/bin/mobigrasp keys --markdown"


DIAGRAM_NODES = {"SUP": ("supervisor",), "SAF": ("safety",), "SIM": ("sim",), "VC": ("vision",), "VS": ("gpu-node",),
                 "MO": ("motion",), "BA": ("base",), "GR": ("gripper",), "VO": ("voice",), "CO": ("console",),
                 "OP": ("tools", "operator")}
"""The diagram's boxes as the access table's identities (OP: the people's tools and the operator)."""


def _diagram_edges(text: str) -> list[tuple[str, str, list[str]]]:
    """(from box, to box, keys) for each arrow of docs/architecture.md's mermaid diagram; a hop
    with no label of its own (``A -- k --> R --> B``) carries the one before it."""
    block = text.split("```mermaid", 1)[1].split("```", 1)[0]
    edges = []
    for line in block.splitlines():
        if "-->" not in line:
            continue
        segments = line.split("-->")
        label = ""
        for here, there in zip(segments, segments[1:]):
            nodes, _, own = here.partition(" -- ")
            label = own or label
            tokens = [part.split()[0] for part in label.split(",") if part.strip() and "/" in part.split()[0]]
            for a in nodes.split("&"):
                for b in there.split(" -- ")[0].split("&"):
                    edges.append((a.strip(), b.strip(), tokens))
    return edges


def test_the_diagrams_arrows_are_the_access_tables():
    """Every key on an arrow into the router is one its sender may publish (or ask, answer,
    declare); every key on an arrow out of it is one its receiver may subscribe to (or answer,
    ask, watch): docs/architecture.md's diagram says what the table allows, no more."""
    import zenoh

    from common.bus.access import READ_ALL, TABLE, _expand

    text = (ROOT / "docs" / "architecture.md").read_text()
    edges = _diagram_edges(text)
    assert len(edges) > 30 and {b for _, b, _ in edges} >= {"R", "SAF", "MO", "BA", "GR", "VO", "VS", "CO", "OP", "SIM"}
    robot = "docs"

    def row_of(token: str):
        expr = zenoh.KeyExpr(f"mg/{robot}/{token}")
        wild = {row.key.pattern: row.key.pattern.format(**{**{f: "*" for f in keys._fields(row.key.pattern)}, "robot": robot})
                for row in TABLE}
        rows = [row for row in TABLE if zenoh.KeyExpr(wild[row.key.pattern]).intersects(expr)]
        assert len(rows) == 1, f"the diagram's {token!r} is {len(rows)} keys of the table"
        return rows[0]

    checked = 0
    for a, b, tokens in edges:
        if "R" not in (a, b) or not tokens:
            continue
        box = b if a == "R" else a
        who = set(DIAGRAM_NODES[box])
        for token in tokens:
            row = row_of(token)
            if isinstance(row.key, keys.Query | keys.Action):
                may = set(_expand(row.ask)) | set(_expand(row.serve))
            elif a == "R":  # a topic or a token heard
                may = set(_expand(row.sub)) | set(READ_ALL)
            else:
                may = set(_expand(row.pub))
            assert who & may, f"the diagram's {a} -> {b} says {token!r}: the access table lets {sorted(who)} do none of that"
            checked += 1
    assert checked > 60
