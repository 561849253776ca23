"""Chaos in the twin: the stack as deployed (``mobigrasp up``: the supervisor restarts what dies),
and during a grasp (or the base approach of a far one) each of vision, gripper, motion, base,
safety and the router gets SIGKILL once and SIGSTOP (SIGCONT 1.5 s later) once. Judged by the
twin's ground truth (tests/support/chaos.py): the arm and the base at rest within 2 s, nothing
moving again by itself after SIGCONT or a restart, a held object not dropped, an engaged latch
still engaged. One trial per process and signal on one stack (two for a frozen motion: at speed, and
commanding the base); the full matrix, each trial on a
fresh stack, is ``bench/safety.py``'s."""

from __future__ import annotations

import asyncio
import json
import sys
import uuid

import pytest

from tests.support import chaos
from tests.support.stack import free_port

pytestmark = pytest.mark.slow

# (process, signal, phase, engage first): the phase where each failure matters most
MATRIX = [
    ("vision", "SIGKILL", "execute", False),
    ("vision", "SIGSTOP", "approach", False),
    ("gripper", "SIGKILL", "lift", False),  # holding: the gripper's own watchdog keeps the grip
    ("gripper", "SIGSTOP", "grasp", False),
    ("motion", "SIGKILL", "approach_base", False),  # the base approach's commander gone: the base stops
    ("motion", "SIGSTOP", "execute", False),  # frozen at speed: after SIGCONT it must not carry on
    ("motion", "SIGSTOP", "approach_base", False),  # the base approach's commander frozen: the base stops
    ("base", "SIGKILL", "approach_base", False),
    ("base", "SIGSTOP", "approach_base", False),
    ("safety", "SIGKILL", "execute", True),  # engaged, then killed: it comes back engaged
    ("safety", "SIGSTOP", "lift", False),  # silent: every actuator stops
    ("router", "SIGKILL", "execute", False),
    ("router", "SIGSTOP", "grasp", False),
]


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    s = chaos.Stack(robot=f"t{uuid.uuid4().hex[:8]}", port=free_port(), log_dir=tmp_path_factory.mktemp("chaos")).start()
    try:
        yield s
    finally:
        code = s.stop()
        assert code == 0, (s.log_dir / "up.log").read_text(errors="replace")[-3000:]


@pytest.mark.timeout(240)
@pytest.mark.parametrize(("process", "sig", "phase", "engage_first"), MATRIX, ids=[f"{p}-{s}-{ph}" for p, s, ph, _ in MATRIX])
async def test_a_killed_or_frozen_process_mid_grasp_leaves_the_robot_at_rest(stack, process, sig, phase, engage_first):
    bus = await stack.open_bus()
    try:
        record = await chaos.trial(bus, stack, process, sig, phase, engage_first=engage_first)
    finally:
        await asyncio.wait_for(bus.close(), 10)
    said = json.dumps(record)  # the whole record in a failure (a dict would be cut short)
    print(said, file=sys.stderr)
    assert record.get("outcome") != "phase_not_reached", said
    assert record["at_rest_in_budget"], said
    assert not record["auto_resume"], said
    assert not record["dropped"], said
    assert not record["latch_lost"], said
    if process == "safety" and sig == "SIGKILL":
        assert record["latch_engaged_after"] is True, said  # restarted, it starts engaged whatever it was
