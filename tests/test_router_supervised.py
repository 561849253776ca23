"""The router under the supervisor (``mobigrasp up``): SIGKILLed, it is restarted on the same port,
and the services' zenoh clients (and ours) reconnect by themselves."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common.bus import Bus, keys, now_ns
from common.bus.config import BusConfig
from tests.support.chaos import children
from tests.support.stack import ROOT, free_port, wait_port

pytestmark = pytest.mark.slow

MG = [sys.executable, "-m", "common.cli"]


def router_pids(parent: int) -> list[int]:
    """The pids of the routers the supervisor ``parent`` runs (its children running common.bus.router)."""
    return children(parent, "common.bus.router")


async def _until(check, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if result := check():
            return result
        await asyncio.sleep(0.05)
    raise AssertionError(f"not within {timeout_s} s: {what}")


async def _fresh_state(sub, since_ns: int, timeout_s: float):
    """A safety/state sample stamped after ``since_ns`` (older ones are skipped)."""
    deadline = time.monotonic() + timeout_s
    while True:
        state = await sub.recv(timeout_s=max(0.01, deadline - time.monotonic()))
        if state.stamp_ns > since_ns:
            return state


async def test_killed_router_is_restarted_and_clients_reconnect(robot, tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    env = {k: v for k, v in os.environ.items() if not k.startswith("MOBIGRASP_")}
    env.update(MOBIGRASP_ROBOT=robot, MOBIGRASP_ZENOH_CONNECT=endpoint, PYTHONUNBUFFERED="1")
    log = open(tmp_path / "up.log", "wb")
    up = subprocess.Popen([*MG, "up", "--services", "safety", "--set", f'log_dir="{tmp_path}/logs"'], cwd=ROOT, env=env,
                          stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    routers: list[int] = []
    try:
        await asyncio.to_thread(wait_port, port, 20)
        bus = await Bus.open(BusConfig(robot=robot, connect=(endpoint,)), retry_until_s=10.0)
        try:
            states = bus.subscribe(keys.SAFETY_STATE, policy="fifo", depth=256)
            events = bus.subscribe(keys.SUPERVISOR_EVENTS, policy="fifo", depth=256)
            await _fresh_state(states, 0, 20.0)  # the safety service is up and heard
            (old,) = await _until(lambda: router_pids(up.pid), 10.0, "the router is the supervisor's child")
            routers.append(old)

            killed_ns = now_ns()
            os.kill(old, signal.SIGKILL)
            (new,) = await _until(lambda: [p for p in router_pids(up.pid) if p != old], 10.0, "a new router process")
            routers.append(new)
            await asyncio.to_thread(wait_port, port, 10)  # on the same port again

            # Both the safety service and this test's client reconnected by themselves.
            state = await _fresh_state(states, killed_ns, 15.0)
            assert state.stamp_ns > killed_ns
            assert router_pids(up.pid) == [new]

            async def router_back():  # the supervisor's own client is back too, and says so
                while (event := await events.recv(timeout_s=10.0)).service != "router":
                    pass
                return event

            event = await router_back()
            assert event.event == "started" and event.pid == new and event.restarts == 1
            assert router_pids(up.pid) == [new]
        finally:
            await bus.close()
    finally:
        os.killpg(up.pid, signal.SIGTERM)
        code = up.wait(30)
        log.close()
        text = (tmp_path / "up.log").read_text(errors="replace")
    assert code == 0, text[-4000:]
    assert "router exited; restarting" in text and "router restarted" in text
    for pid in routers:  # stopped on shutdown, and not restarted
        assert not Path(f"/proc/{pid}").exists() or "Z" in Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0]
    assert router_pids(up.pid) == []
