"""The bus between real processes on loopback, through the Python-hosted router."""

from __future__ import annotations

import asyncio
import os
import signal

import pytest

from common.bus import QueryTimeout, RemoteError, keys, now_ns
from common.bus.action import ActionClient, StartedGoals
from common.bus.errors import GoalRejected
from common.schemas import (
    FrameRef,
    Heartbeat,
    NavigationGoal,
    Pose2D,
    Probe,
    SegmentationPrompt,
    SegmentationRequest,
)
from common.schemas.codec import encoding_of
from tests.support.stack import wait_alive

pytestmark = pytest.mark.slow


def _request(i: int = 0) -> SegmentationRequest:
    return SegmentationRequest(
        request_id=f"r{i}", frame_ref=FrameRef(sequence=i, stamp_ns=1), prompt=SegmentationPrompt(text="the red cup")
    )


async def test_pubsub_with_a_service_process(bus, procs):
    procs.start("-m", "services.gripper")
    await wait_alive(bus, "gripper")
    pongs = bus.subscribe(keys.PROBE_PONG, service="gripper", policy="fifo", depth=64)
    sent = [Probe(stamp_ns=now_ns(), sequence=i, origin="test", payload=bytes([i]) * 40) for i in range(20)]
    for probe in sent:
        await bus.publish(keys.PROBE_PING, probe, service="gripper")
    got = [await pongs.recv(timeout_s=5) for _ in sent]
    assert got == sent  # all of them, in order, equal after two codec passes


async def test_samples_name_codec_and_schema(bus, procs):
    procs.start("-m", "services.voice")
    with bus.subscribe_raw(keys.HEARTBEAT.wildcard(bus.robot, service="voice")) as sub:
        raw = await sub.next_raw(15)
    assert raw.encoding == encoding_of(Heartbeat) == "application/x-msgpack;mg.Heartbeat.v1"


async def test_query_timeout_and_late_answer(bus, procs):
    procs.start("-m", "common.testing", "slowseg", "--set", "reply_delay_s=1.0", name="slowseg")
    await wait_alive(bus, "slowseg")
    with pytest.raises(QueryTimeout) as info:
        await bus.query(keys.SEGMENT, _request(1), timeout_s=0.3)
    assert info.value.key == keys.SEGMENT.key(bus.robot)
    result = await bus.query(keys.SEGMENT, _request(2), timeout_s=5.0)
    assert result.request_id == "r2" and result.backend == "double"


async def test_query_with_no_server_times_out(bus):
    with pytest.raises(QueryTimeout):
        await bus.query(keys.SEGMENT, _request(), timeout_s=0.5)


async def test_malformed_request_gets_a_typed_error_and_the_server_goes_on(bus, procs):
    procs.start("-m", "common.testing", "slowseg", name="slowseg")
    await wait_alive(bus, "slowseg")
    with pytest.raises(RemoteError) as info:
        await bus._get(keys.SEGMENT.key(bus.robot), b"\x93garbage", encoding_of(SegmentationRequest), 5.0)
    assert "DecodeError" in info.value.remote_message and "mg.SegmentationRequest.v1" in info.value.remote_message
    assert (await bus.query(keys.SEGMENT, _request(3), timeout_s=5.0)).request_id == "r3"


async def test_action_feedback_cancel_and_result(bus, procs):
    procs.start("-m", "common.testing", "navdouble", "--set", "steps=200", "--set", "step_s=0.02", name="navdouble")
    await wait_alive(bus, "navdouble")
    client = ActionClient(bus, keys.NAVIGATE)
    goal = NavigationGoal(mode="pose", pose=Pose2D(x_m=2.0, y_m=0.0, yaw_rad=0.0))
    handle = await client.send_goal(goal)
    seen = []
    async for feedback in handle.feedback():
        seen.append(feedback)
        if len(seen) == 5:
            response = await handle.cancel("operator pressed cancel")
            assert response.accepted
    result = await handle.result(timeout_s=5)
    assert result.outcome == "canceled"
    assert 5 <= len(seen) < 200
    assert [s.state for s in handle.statuses] == ["accepted", "executing", "canceling", "canceled"]
    assert result.pose.x_m == pytest.approx(seen[-1].pose.x_m)


async def test_action_rejects_and_completes(bus, procs):
    procs.start("-m", "common.testing", "navdouble", "--set", "steps=5", "--set", "step_s=0.01", name="navdouble")
    await wait_alive(bus, "navdouble")
    client = ActionClient(bus, keys.NAVIGATE)
    with pytest.raises(GoalRejected, match="only drives to poses"):
        await client.send_goal(NavigationGoal(mode="approach", track_id="cup-1"))
    handle = await client.send_goal(NavigationGoal(mode="pose", pose=Pose2D(x_m=1.0, y_m=1.0, yaw_rad=0.5)))
    result = await handle.result(timeout_s=5)
    assert result.outcome == "succeeded" and result.pose.x_m == pytest.approx(1.0)
    assert handle.statuses[-1].state == "succeeded"
    late = await handle.cancel()  # the goal is over: nothing to cancel
    assert not late.accepted and "no such running goal" in late.reason


async def test_a_cancel_while_the_goal_is_on_its_way_reaches_it_once_accepted(bus, procs):
    """The console's and voice's way to start goals: a cancel in the round trip of the goal
    query (the goal sent, its acceptance not back) is not lost; the goal is cancelled on arrival."""
    procs.start("-m", "common.testing", "navdouble", "--set", "steps=200", "--set", "step_s=0.02", name="navdouble")
    await wait_alive(bus, "navdouble")
    started = StartedGoals()
    goal_id = started.reserve()
    sending = asyncio.create_task(started.send(ActionClient(bus, keys.NAVIGATE), NavigationGoal(mode="pose", pose=Pose2D(x_m=2.0, y_m=0.0, yaw_rad=0.0)), goal_id))
    await asyncio.sleep(0)  # the query is out; its answer is not back
    assert started and started.running == {} and list(started.sending) == [goal_id]
    started.cancel_sending("the operator changed their mind")
    handle = await sending
    result = await handle.result(timeout_s=5)
    assert result.outcome == "canceled" and handle.goal_id == goal_id
    canceling = [s for s in handle.statuses if s.state == "canceling"]
    assert canceling and canceling[0].detail == "the operator changed their mind"
    started.forget(goal_id)
    assert not started


async def test_killed_service_token_disappears(bus, procs):
    proc = procs.start("-m", "services.base")
    key = await wait_alive(bus, "base")
    with bus.watch_liveliness(key) as watch:
        assert not (await watch.next_raw(5)).deleted  # the present token is reported first
        os.kill(proc.pid, signal.SIGKILL)
        gone = await watch.next_raw(5)
    assert gone.deleted and gone.key == key
    assert await bus.alive(keys.ALIVE.wildcard(bus.robot, service="base")) == []


async def test_sigterm_stops_gracefully(bus, procs):
    proc = procs.start("-m", "services.motion")
    key = await wait_alive(bus, "motion")
    beats = bus.subscribe(keys.HEARTBEAT, service="motion", policy="fifo")
    await beats.recv(timeout_s=5)
    with bus.watch_liveliness(key) as watch:
        await watch.next_raw(5)
        proc.send_signal(signal.SIGTERM)
        assert (await watch.next_raw(5)).deleted
    last = None
    while True:
        try:
            last = await beats.recv(timeout_s=1.0)
        except TimeoutError:
            break
    assert last is not None and last.state == "stopping"
    assert await asyncio.to_thread(proc.wait, 10) == 0
