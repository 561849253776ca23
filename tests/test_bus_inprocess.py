"""The bus layer in one process (two sessions through a router process): malformed samples,
buffering policies, typed errors from publishers and queryables, router restarts."""

from __future__ import annotations

import asyncio
import logging
import subprocess
import sys
import time

import msgpack
import pytest
import zenoh

from common.bus import Bus, QueryTimeout, RemoteError, keys, now_ns
from common.errors import EncodeError
from common.schemas import ArmCommand, Heartbeat, JointState, Probe
from common.schemas.codec import encode, encoding_of
from tests.support.stack import ROOT, free_port, wait_port


def _joints(i: int) -> JointState:
    return JointState(stamp_ns=i, names=("joint0", "joint1"), position=(0.1 * i, -0.2))


async def _settle(pub_bus: Bus, sub, topic, message, **parts: str) -> None:
    """Publish until the subscriber sees one (declarations propagate asynchronously), then drain;
    a subscription that never hears one in 10 s fails here, naming it, not later as a timeout."""
    deadline = time.monotonic() + 10.0
    while True:
        await pub_bus.publish(topic, message, **parts)
        try:
            await sub.recv(timeout_s=0.05)
            break
        except TimeoutError:
            assert time.monotonic() < deadline, f"the subscription to {topic.pattern} heard none of 10 s of samples"
    while sub._channel.get_nowait() is not None:
        pass


async def test_malformed_sample_is_logged_dropped_and_the_subscriber_goes_on(bus, bus_config, caplog):
    sender = await Bus.open(bus_config)
    try:
        sub = bus.subscribe(keys.JOINT_STATE, policy="fifo")
        await _settle(sender, sub, keys.JOINT_STATE, _joints(0))
        key = keys.JOINT_STATE.key(bus.robot)
        enc = zenoh.Encoding(encoding_of(JointState))
        bad_field = msgpack.packb(["mg.JointState.v1", {"stamp_ns": 1, "names": ["a"], "position": ["not a number"]}])
        wrong_schema = encode(Heartbeat(stamp_ns=1, sequence=0, service="x", instance="y", state="ready", host="h", pid=1, uptime_s=0, period_s=1))
        with caplog.at_level(logging.WARNING, logger="mobigrasp.bus"):
            sender.session.put(key, b"\xc1\xc1 not msgpack", encoding=enc)
            sender.session.put(key, bad_field, encoding=enc)
            sender.session.put(key, wrong_schema, encoding=enc)
            await sender.publish(keys.JOINT_STATE, _joints(7))
            got = await sub.recv(timeout_s=5)
            with pytest.raises(TimeoutError):  # realtime priority may overtake the raw puts: drain them
                await sub.recv(timeout_s=0.5)
        assert got == _joints(7)
        assert sub.malformed == 3
        logged = [r for r in caplog.records if "malformed" in r.getMessage()]
        assert logged, "the drop must be logged"
        assert logged[0].key == key and logged[0].schema == "mg.JointState.v1"
        # rate limiting: three bad samples on one key within the period give one record
        assert len(logged) == 1 and logged[0].suppressed == 0
    finally:
        await sender.close()


def _halt(i: int) -> ArmCommand:
    return ArmCommand(stamp_ns=i, command_id=f"c{i}", mode="halt")


async def test_latest_policy_keeps_only_the_newest(bus, bus_config):
    # A key published with congestion control BLOCK, so that the transport loses nothing and every
    # drop counted is the subscriber's latest-value slot at work.
    sender = await Bus.open(bus_config)
    try:
        sub = bus.subscribe(keys.ARM_COMMAND, policy="latest")
        await _settle(sender, sub, keys.ARM_COMMAND, _halt(0))
        await asyncio.sleep(0.2)  # let stray settle samples land before counting
        while sub._channel.get_nowait() is not None:
            pass
        received, dropped = sub.received, sub.dropped
        for i in range(1, 51):
            await sender.publish(keys.ARM_COMMAND, _halt(i))
        deadline = time.monotonic() + 5
        while sub.received - received < 50 and time.monotonic() < deadline:  # delivered, none taken yet
            await asyncio.sleep(0.01)
        last = await sub.recv(timeout_s=1)
        # one slot: of the 50 that arrived, all but the one taken were overwritten
        assert last.stamp_ns == 50 and sub.received - received == 50 and sub.dropped - dropped == 49
    finally:
        await sender.close()


async def test_publishing_the_wrong_type_is_a_typed_error(bus):
    with pytest.raises(EncodeError) as info:
        await bus.publish(keys.JOINT_STATE, Probe(stamp_ns=1, sequence=1))
    assert info.value.key == keys.JOINT_STATE.key(bus.robot)


async def test_handler_exception_becomes_a_remote_error_and_serving_goes_on(bus, bus_config):
    calls = []

    async def flaky(probe: Probe) -> Probe:
        calls.append(probe.sequence)
        if probe.sequence == 1:
            raise ZeroDivisionError("boom")
        return probe

    bus.serve(keys.PROBE_QUERY, flaky, service="flaky")
    client = await Bus.open(bus_config)
    try:
        with pytest.raises(RemoteError, match="internal error: ZeroDivisionError: boom"):
            await client.query(keys.PROBE_QUERY, Probe(stamp_ns=1, sequence=1), service="flaky")
        answer = await client.query(keys.PROBE_QUERY, Probe(stamp_ns=2, sequence=2), service="flaky")
        assert answer.sequence == 2 and calls == [1, 2]
    finally:
        await client.close()


async def test_a_queryable_refuses_queries_beyond_its_bound_as_overloaded(bus, bus_config):
    from common.bus.session import Queryable

    release = asyncio.Event()
    started = []

    async def slow(probe: Probe, _key: str) -> Probe:
        started.append(probe.sequence)
        await release.wait()
        return probe

    served = Queryable(bus, keys.PROBE_QUERY, keys.PROBE_QUERY.key(bus.robot, service="slow"), slow, max_pending=2)
    client = await Bus.open(bus_config)
    try:
        release.set()  # one answered query first: the queryable's declaration has reached the client
        for _ in range(200):
            try:
                await client.query(keys.PROBE_QUERY, Probe(stamp_ns=1, sequence=0), service="slow", timeout_s=1)
                break
            except QueryTimeout:
                await asyncio.sleep(0.02)
        release.clear()
        started.clear()
        asks = [asyncio.ensure_future(client.query(keys.PROBE_QUERY, Probe(stamp_ns=1, sequence=i), service="slow", timeout_s=10))
                for i in range(1, 6)]
        while len(started) < 2 or served.overloaded < 3:  # two in hand, three refused at once
            await asyncio.sleep(0.01)  # (polling counters; the test's timeout bounds it)
        release.set()
        results = await asyncio.gather(*asks, return_exceptions=True)
        refused = [r for r in results if isinstance(r, RemoteError)]
        answered = [r for r in results if isinstance(r, Probe)]
        assert len(answered) == 2 and len(refused) == 3 and all("overloaded" in str(r) for r in refused)
        assert served.pending == 0 and served.overloaded == 3
    finally:
        await client.close()


@pytest.mark.slow
async def test_clients_recover_when_the_router_restarts(robot, tmp_path):
    from common.bus import BusConfig

    port = free_port()

    def start_router() -> subprocess.Popen:
        p = subprocess.Popen([sys.executable, "-m", "common.bus.router", "--listen", f"tcp/127.0.0.1:{port}"], cwd=ROOT,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        wait_port(port)
        return p

    router = start_router()
    config = BusConfig(robot=robot, connect=(f"tcp/127.0.0.1:{port}",))
    a, b = await Bus.open(config), await Bus.open(config)
    try:
        sub = b.subscribe(keys.PROBE_PING, service="x", policy="fifo")
        await _settle(a, sub, keys.PROBE_PING, Probe(stamp_ns=now_ns(), sequence=0), service="x")
        router.terminate()
        router.wait(5)
        router = start_router()
        got = None
        for i in range(1, 200):  # the clients reconnect by themselves (about 2 s)
            await a.publish(keys.PROBE_PING, Probe(stamp_ns=now_ns(), sequence=i), service="x")
            try:
                got = await sub.recv(timeout_s=0.1)
                break
            except TimeoutError:
                continue
        assert got is not None and got.sequence > 0
    finally:
        await a.close()
        await b.close()
        router.terminate()
        router.wait(5)


async def test_sim_time_clock_follows_the_twin(bus, bus_config):
    from common.runtime.clock import SimTimeClock
    from common.schemas import SimClock

    clock = SimTimeClock(bus)
    follower = asyncio.ensure_future(clock.follow())
    twin = await Bus.open(bus_config)
    try:
        assert clock.now_ns() == 0
        for _ in range(200):  # until the subscription has propagated
            await twin.publish(keys.SIM_CLOCK, SimClock(stamp_ns=now_ns(), sim_time_ns=5_000_000_000, realtime_factor=0.5))
            try:
                await clock.wait_ready(0.05)
                break
            except TimeoutError:
                continue
        t0 = clock.now_ns()
        await asyncio.sleep(0.2)
        advanced = clock.now_ns() - t0
        assert 5_000_000_000 <= t0 < 5_100_000_000
        assert 0.06e9 < advanced < 0.2e9  # half of the wall time: the twin runs at half speed
    finally:
        follower.cancel()
        await twin.close()
