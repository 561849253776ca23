"""Shared fixtures: a Python-hosted zenoh router on a loopback port it binds itself, bus configs
pointing at it, and child processes that are always cleaned up (``tests/support/stack.py``).
Multicast scouting is off everywhere."""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from pathlib import Path

# hypothesis's pytest plugin imports this module at the session's end, through pytest's assertion
# rewriter (an ast.parse); CPython 3.11's ast.parse can then fail with "AST constructor recursion
# depth mismatch" (an INTERNALERROR after all tests ran). Imported here, at collection, it is parsed
# before any test starts a thread.
import hypothesis.internal.observability  # noqa: F401
import pytest

import services.sim  # noqa: F401 - the twin's package chooses the rendering backend before any test loads mujoco
from common.bus import Bus, BusConfig
from tests.support.stack import Stack


@pytest.fixture
def robot() -> str:
    """A robot name of its own per test, so tests never see each other's samples."""
    return f"t{uuid.uuid4().hex[:8]}"


@pytest.fixture
def stack(tmp_path: Path, robot: str) -> Iterator[Stack]:
    """The test's router (started) and its child processes (stopped at teardown, the router last)."""
    with Stack(tmp_path, robot) as s:
        yield s


@pytest.fixture
def router_port(stack: Stack) -> int:
    return stack.port


@pytest.fixture
def bus_config(stack: Stack) -> BusConfig:
    return stack.bus_config


@pytest.fixture
def child_env(stack: Stack) -> dict[str, str]:
    """The environment of the test's children: its robot, its router."""
    return stack.env


@pytest.fixture
def procs(stack: Stack) -> Stack:
    return stack


@pytest.fixture
async def bus(bus_config: BusConfig):
    b = await Bus.open(bus_config, retry_until_s=5.0)
    try:
        yield b
    finally:
        await b.close()
