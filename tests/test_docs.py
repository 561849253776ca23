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
