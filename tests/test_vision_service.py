"""The vision service on the bus with the twin: frames published with the joint state at capture,
segmentation queries by frame reference, typed refusals; and fed from the test, a frozen camera."""

from __future__ import annotations

import asyncio

import cv2
import numpy as np
import pytest

from common.bus import RemoteError, keys
from common.schemas import FrameRef, PromptPoint, SegmentationPrompt, SegmentationRequest
from services.vision.localization import localize
from services.vision.rgbd_segmenter import RGBDSegmenter
from tests.support.feed import playing
from tests.support.stack import drain, recv_until, wait_alive

pytestmark = pytest.mark.slow


async def test_segment_a_live_frame_by_reference(bus, procs):
    frames = bus.subscribe(keys.CAMERA_RGBD, camera="wrist")
    procs.start("-m", "services.sim", "--set", "seed=1", name="sim")
    procs.start("-m", "services.vision", name="vision")
    await wait_alive(bus, "vision", timeout_s=30)
    frame = await frames.recv(timeout_s=20)
    assert frame.joint_state is not None and frame.camera_id == "wrist"
    # click inside the largest object on the table (found here with the same embedded backend)
    ref = frame.ref()
    local = RGBDSegmenter()
    emb = local.set_image(frame)
    biggest = max(local.objects(emb), key=lambda m: m.sum())
    inside = cv2.distanceTransform(biggest.astype(np.uint8), cv2.DIST_L2, 5)
    y, x = np.unravel_index(np.argmax(inside), inside.shape)
    prompt = SegmentationPrompt(points=(PromptPoint(x_px=float(x), y_px=float(y)),))
    result = await bus.query(keys.SEGMENT, SegmentationRequest(request_id="q1", frame_ref=ref, prompt=prompt))
    assert result.masks and result.masks[0].area_px > 200 and result.masks[0].mask[y, x]
    again = await bus.query(keys.SEGMENT, SegmentationRequest(request_id="q2", frame_ref=ref, prompt=prompt))
    assert again.embedding_cached and not result.embedding_cached
    loc = localize(frame, result.masks[0].mask)
    assert loc.point_base_m is not None and 0.3 < loc.point_base_m[0] < 0.8  # on the work table in front

    with pytest.raises(RemoteError, match="SegmentationError.*not in the cache"):
        await bus.query(keys.SEGMENT, SegmentationRequest(request_id="q3", frame_ref=FrameRef(sequence=10**9, stamp_ns=1), prompt=prompt))
    with pytest.raises(RemoteError, match="outside"):
        bad = SegmentationPrompt(points=(PromptPoint(x_px=5000.0, y_px=1.0),))
        await bus.query(keys.SEGMENT, SegmentationRequest(request_id="q4", frame_ref=ref, prompt=bad))


async def test_mobigrasp_segment_prints_the_result_and_saves_an_overlay(bus, procs, child_env, tmp_path):
    import asyncio
    import json
    import subprocess
    import sys

    from tests.support.stack import ROOT

    procs.start("-m", "services.sim", "--set", "seed=2", name="sim")
    procs.start("-m", "services.vision", name="vision")
    await wait_alive(bus, "vision", timeout_s=30)
    out = tmp_path / "overlay.png"
    run = await asyncio.to_thread(subprocess.run, [sys.executable, "-m", "common.cli", "segment", "--text", "the biggest object",
                                                   "--out", str(out)], cwd=ROOT, env=child_env, capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    report = json.loads(run.stdout.splitlines()[-1])
    assert report["backend"] == "rgbd" and report["area_px"] > 200 and report["quality"] > 0
    assert report["point_base_m"] is not None and 0.3 < report["point_base_m"][0] < 0.8
    assert cv2.imread(str(out)).shape == (480, 640, 3)
    bad = await asyncio.to_thread(subprocess.run, [sys.executable, "-m", "common.cli", "segment", "--click", "9000,1"],
                                  cwd=ROOT, env=child_env, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 1 and "outside" in bad.stderr


async def test_confirmed_prompt_is_tracked_until_canceled(bus, procs):
    from common.bus import now_ns
    from common.schemas import OperatorPrompt

    frames = bus.subscribe(keys.CAMERA_RGBD, camera="wrist")
    tracks = bus.subscribe(keys.TRACK, policy="fifo", depth=256)
    procs.start("-m", "services.sim", "--set", "seed=1", name="sim")
    procs.start("-m", "services.base", name="base")
    procs.start("-m", "services.vision", name="vision")
    await wait_alive(bus, "vision", timeout_s=30)
    await wait_alive(bus, "base", timeout_s=30)
    frame = await frames.recv(timeout_s=20)
    local = RGBDSegmenter()
    target = max(local.objects(local.set_image(frame)), key=lambda m: m.sum())
    inside = cv2.distanceTransform(target.astype(np.uint8), cv2.DIST_L2, 5)
    y, x = np.unravel_index(np.argmax(inside), inside.shape)
    confirm = OperatorPrompt(stamp_ns=now_ns(), prompt_id="p1", source="click", intent="confirm",
                             prompt=SegmentationPrompt(points=(PromptPoint(x_px=float(x), y_px=float(y)),)),
                             frame_ref=frame.ref())
    await bus.publish(keys.OPERATOR_PROMPT, confirm)
    updates = [await tracks.recv(timeout_s=10) for _ in range(10)]
    assert all(u.track_id == "p1" and not u.lost and u.mask is not None for u in updates)
    with_odom = [u for u in updates if u.point_odom_m is not None]  # base/odom comes from the base service
    assert with_odom and abs(with_odom[-1].point_odom_m[0] - (with_odom[-1].point_base_m[0] + 0.02)) < 0.01  # base at rest at the origin

    points = np.array([u.point_base_m for u in updates])
    assert np.ptp(points, axis=0).max() < 0.01  # the arm holds still: the estimate does too
    assert len({u.frame_ref.sequence for u in updates}) == 10  # one update per new frame
    await bus.publish(keys.OPERATOR_PROMPT, OperatorPrompt(stamp_ns=now_ns(), prompt_id="p2", source="voice", intent="cancel"))
    with pytest.raises(TimeoutError):
        while True:  # drain what was in flight, then silence
            await tracks.recv(timeout_s=1.0)

    # a goal's track replaced by the next goal's: the first goal's end (a cancel with its id) stops nothing
    frame = await frames.recv(timeout_s=20)
    for track_id in ("g1", "g2"):
        await bus.publish(keys.OPERATOR_PROMPT, confirm.model_copy(update={"prompt_id": track_id, "frame_ref": frame.ref(), "stamp_ns": now_ns()}))
        while (await tracks.recv(timeout_s=10)).track_id != track_id:
            pass
    await bus.publish(keys.OPERATOR_PROMPT, OperatorPrompt(stamp_ns=now_ns(), prompt_id="g1", source="click", intent="cancel"))
    await asyncio.sleep(0.5)
    assert all(u.track_id == "g2" for u in [await tracks.recv(timeout_s=10) for _ in range(5)])
    await bus.publish(keys.OPERATOR_PROMPT, OperatorPrompt(stamp_ns=now_ns(), prompt_id="g2", source="click", intent="cancel"))
    with pytest.raises(TimeoutError):  # the second goal's end stops its own
        while True:
            await tracks.recv(timeout_s=1.0)


async def test_text_prompts_through_the_clip_grounder(bus, procs, tmp_path):
    """vision with ``grounder=clip`` (random weights, official layout, merges file beside them):
    text prompts go through CLIP on the live frame; a missing checkpoint is a settings error."""
    import shutil

    import torch

    from common.schemas import SegmentationResult
    from services.vision.clip.grounder import MERGES_FILE
    from tests.support.clip_reference import MERGES_FILE as REFERENCE_MERGES
    from tests.support.clip_reference import tiny_reference

    torch.save(tiny_reference().state_dict(), tmp_path / "clip.pt")
    shutil.copy(REFERENCE_MERGES, tmp_path / MERGES_FILE)
    broken = procs.start("-m", "services.vision", "--set", "grounder=clip", name="vision_broken")
    assert broken.wait(60) == 2  # bad settings: no checkpoint for the clip grounder
    assert "grounder_checkpoint" in broken.log_path.read_text()

    frames = bus.subscribe(keys.CAMERA_RGBD, camera="wrist")
    procs.start("-m", "services.sim", "--set", "seed=1", name="sim")
    procs.start("-m", "services.vision", "--set", "grounder=clip", "--set", f"grounder_checkpoint={tmp_path / 'clip.pt'}", name="vision")
    await wait_alive(bus, "vision", timeout_s=30)
    frame = await frames.recv(timeout_s=20)
    ref = frame.ref()
    local = RGBDSegmenter()
    objects = local.objects(local.set_image(frame))
    for k, text in enumerate(("the stapler", "the biggest object")):
        result = await bus.query(keys.SEGMENT, SegmentationRequest(request_id=f"t{k}", frame_ref=ref, prompt=SegmentationPrompt(text=text)))
        assert isinstance(result, SegmentationResult) and result.masks
        assert any((result.masks[0].mask == m).all() for m in objects)  # one of the proposals, as CLIP ranked it
    assert (result.masks[0].mask == max(objects, key=lambda m: m.sum())).all()  # no noun phrase: the ordering word decides


async def test_a_frozen_camera_is_reported_its_frames_stop_and_the_track_is_lost(bus, procs):
    """Vision's sim driver fed from here at 30 Hz, no twin: live frames (they differ by noise), then
    the same image with advancing stamps, then changing images with a stamp that stands still.
    Each freeze degrades vision's health naming the camera, no repeat goes out on
    ``vision/camera/wrist/rgbd``, and the track on it is reported lost; changing frames bring the
    camera back (health ready, frames flowing)."""
    from common.bus import now_ns
    from common.schemas import OperatorPrompt
    from common.testing import sample_rgbd_frame

    live = [sample_rgbd_frame(320, 240, seed=i) for i in range(6)]
    feed = {"mode": "live", "stamp_ns": 0}
    camera = bus.publisher(keys.SIM_CAMERA, camera="wrist")

    def play(i: int) -> None:
        mode = feed["mode"]
        frame = live[0] if mode == "same" else live[i % len(live)]
        camera.put(frame.model_copy(update={"sequence": i, "stamp_ns": feed["stamp_ns"] if mode == "stuck" else now_ns()}))

    async def frozen(mode: str, why: str) -> None:
        feed.update(mode=mode, stamp_ns=now_ns())
        beat = await recv_until(beats, lambda b: "wrist camera is frozen" in b.detail, timeout_s=10)
        assert beat.state == "degraded" and why in beat.detail
        await asyncio.wait_for(drain(frames), 10)  # what went out before the freeze was declared
        with pytest.raises(TimeoutError):
            await frames.recv(timeout_s=1.0)

    async def back() -> None:
        feed["mode"] = "live"
        await recv_until(beats, lambda b: b.state == "ready" and "frozen" not in b.detail, timeout_s=10)
        await frames.recv(timeout_s=5)

    frames = bus.subscribe(keys.CAMERA_RGBD, camera="wrist", policy="fifo", depth=64)
    tracks = bus.subscribe(keys.TRACK, policy="fifo", depth=256)
    beats = bus.subscribe(keys.HEARTBEAT, service="vision", policy="latest")
    procs.start("-m", "services.vision", name="vision")
    await wait_alive(bus, "vision", timeout_s=30)
    async with playing(play, rate_hz=30):
        frame = await frames.recv(timeout_s=10)
        click = PromptPoint(x_px=0.575 * 320, y_px=0.55 * 240)  # the blue box
        await bus.publish(keys.OPERATOR_PROMPT, OperatorPrompt(
            stamp_ns=now_ns(), prompt_id="p1", source="click", intent="confirm", prompt=SegmentationPrompt(points=(click,)),
            frame_ref=frame.ref()))
        await recv_until(tracks, lambda u: u.track_id == "p1" and not u.lost and u.age_ms == 0.0, timeout_s=20)
        await recv_until(beats, lambda b: b.state == "ready")

        await frozen("same", "the same data")
        lost = await recv_until(tracks, lambda u: u.track_id == "p1" and u.lost, timeout_s=5)
        assert lost.confidence == 0.0 and lost.mask is None  # the tracker's own misses never reach zero
        await back()
        await frozen("stuck", "the device stamp does not advance")
        await back()
