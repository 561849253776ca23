"""The console service as a process, through its WebSocket, against the bus: frames out, prompts
in, the grasp it starts, STOP from any viewer, one operator at a time, push-to-talk audio."""

from __future__ import annotations

import asyncio
import json

import aiohttp
import cv2
import numpy as np
import pytest

from common.bus import keys, now_ns
from common.bus.action import ActionServer
from common.schemas import GraspFeedback, GraspResult, PixelBox, SegmentationResult, SegmentMask
from common.testing import sample_rgbd_frame
from services.console.bridge import ViewerError, prompt_of
from services.console.render import outline
from tests.support.stack import free_port, wait_alive

OPERATOR_CODE = "operator-code-1"
VIEWER_CODE = "viewer-code-22"


def test_outline_is_the_largest_contour():
    mask = np.zeros((100, 120), bool)
    cv2.circle(mask.view(np.uint8), (60, 50), 30, 1, -1)
    mask[5:8, 5:8] = True  # a speck: not the outline
    poly = np.array(outline(mask))
    assert len(poly) >= 8
    radii = np.hypot(poly[:, 0] - 60, poly[:, 1] - 50)
    assert np.all(np.abs(radii - 30) < 2.0)
    assert outline(np.zeros((10, 10), bool)) == []


@pytest.mark.parametrize("message, match", [
    ({"points": [{"x": 1, "y": 2}]}, "bad prompt message: Field required \\(frame\\)"),
    ({"frame": {"camera_id": "wrist", "sequence": 1, "stamp_ns": 2}}, "a prompt needs"),
    ({"frame": {"camera_id": "wrist", "sequence": "x", "stamp_ns": 2}, "text": "cup"}, "valid integer.*\\(frame.sequence\\)"),
    ({"frame": {"camera_id": "wrist", "sequence": 1, "stamp_ns": 2}, "box": [1, 2]}, "\\(box"),
])
def test_bad_prompts_are_named(message, match):
    with pytest.raises(ViewerError, match=match):
        prompt_of(message)


class Socket:
    """One viewer: its WebSocket and what it has been sent."""

    def __init__(self, ws) -> None:
        self.ws = ws
        self.messages: list[dict] = []
        self.jpegs: list[bytes] = []

    async def until(self, predicate, timeout_s: float = 10.0) -> dict:
        async with asyncio.timeout(timeout_s):
            while True:
                for m in self.messages:
                    if predicate(m):
                        self.messages.remove(m)
                        return m
                msg = await self.ws.receive()
                if msg.type == aiohttp.WSMsgType.TEXT:
                    self.messages.append(json.loads(msg.data))
                elif msg.type == aiohttp.WSMsgType.BINARY:
                    self.jpegs.append(msg.data)
                else:
                    raise ConnectionError(f"socket closed: {msg.type}")

    async def send(self, **message) -> None:
        await self.ws.send_str(json.dumps(message))


@pytest.mark.slow
async def test_the_console_bridges_viewers_and_the_bus(bus, procs):
    port = free_port()
    procs.start("-m", "services.console", "--set", f"http_port={port}", "--set", "video_fps=10",
                "--set", f"operator_code={OPERATOR_CODE}", "--set", f"viewer_code={VIEWER_CODE}", "--set", "max_viewers=3", name="console")
    await wait_alive(bus, "console", timeout_s=30)

    # the rest of the robot, played here: wrist frames, a segmenter, the grasp action
    frame = sample_rgbd_frame(seed=1).model_copy(update={"camera_id": "wrist"})
    mask = np.zeros(frame.color.shape[:2], bool)
    mask[100:200, 150:260] = True
    requests, grasps = [], []

    async def segment(request):
        requests.append(request)
        if request.prompt.text == "slow":
            await asyncio.sleep(3.0)
        return SegmentationResult(request_id=request.request_id, frame_ref=request.frame_ref,
                                  masks=(SegmentMask(mask=mask, score=0.93, area_px=int(mask.sum()), box=PixelBox(x0_px=150, y0_px=100, x1_px=260, y1_px=200)),), backend="test")

    async def grasp(ctx):
        grasps.append(ctx.goal)
        for phase in ("locate", "ik", "execute", "lift", "done"):
            await ctx.feedback(GraspFeedback(stamp_ns=now_ns(), phase=phase, detail=f"{phase} detail"))
            await asyncio.sleep(0.05)
        return GraspResult(stamp_ns=now_ns(), outcome="succeeded", phase="done", held=True, reason="held")

    bus.serve(keys.SEGMENT, segment)
    server = ActionServer(bus, keys.GRASP, grasp)
    camera = bus.publisher(keys.CAMERA_RGBD, camera="wrist")
    estops = bus.subscribe(keys.ESTOP, policy="fifo")
    audio = bus.subscribe(keys.VOICE_AUDIO, stream="*", policy="fifo")

    async def stream_frames() -> None:
        n = 0
        while True:
            camera.put(frame.model_copy(update={"sequence": n, "stamp_ns": now_ns()}))
            n += 1
            await asyncio.sleep(0.05)

    streamer = asyncio.create_task(stream_frames())
    base = f"http://127.0.0.1:{port}"
    async with aiohttp.ClientSession(cookie_jar=aiohttp.CookieJar(unsafe=True)) as http, \
            aiohttp.ClientSession(cookie_jar=aiohttp.CookieJar(unsafe=True)) as http_b, \
            aiohttp.ClientSession(cookie_jar=aiohttp.CookieJar(unsafe=True)) as http_c:
        # no session: the page sends you to the login, the socket is refused
        page = await http.get(f"{base}/")
        assert page.url.path == "/login" and 'name="code"' in await page.text()
        with pytest.raises(aiohttp.WSServerHandshakeError) as refused:
            await http.ws_connect(f"{base}/ws")
        assert refused.value.status == 401
        wrong = await http.post(f"{base}/login", data={"code": "notthecode"})
        assert wrong.status == 401 and "Wrong code" in await wrong.text()
        for session, code in ((http, OPERATOR_CODE), (http_b, OPERATOR_CODE), (http_c, VIEWER_CODE)):
            login = await session.post(f"{base}/login", data={"code": code}, allow_redirects=False)
            assert login.status == 303 and login.headers["Location"] == "/"
            cookie = login.headers["Set-Cookie"]
            assert cookie.startswith("mg_console_session=") and "HttpOnly" in cookie and "SameSite=Strict" in cookie
        # a page of another origin in the same browser: refused, even with the session
        with pytest.raises(aiohttp.WSServerHandshakeError) as foreign:
            await http.ws_connect(f"{base}/ws", headers={"Origin": "http://evil.example:8080"})
        assert foreign.value.status == 403
        page = await http.get(f"{base}/")
        assert page.status == 200 and "STOP" in await page.text()
        assert (await http.get(f"{base}/static/console.js")).status == 200
        a = Socket(await http.ws_connect(f"{base}/ws", headers={"Origin": base}))
        b = Socket(await http_b.ws_connect(f"{base}/ws"))
        c = Socket(await http_c.ws_connect(f"{base}/ws"))
        hello_a, hello_b = await a.until(lambda m: m["type"] == "hello"), await b.until(lambda m: m["type"] == "hello")
        hello_c = await c.until(lambda m: m["type"] == "hello")
        with pytest.raises(aiohttp.WSServerHandshakeError) as full:  # max_viewers=3: a fourth page waits
            await http_c.ws_connect(f"{base}/ws")
        assert full.value.status == 503
        assert hello_a["viewer"] != hello_b["viewer"] and hello_a["operator"] is None
        assert hello_a["role"] == "operator" and hello_c["role"] == "viewer"

        # frames: a meta message, then the JPEG
        meta = await a.until(lambda m: m["type"] == "frame")
        assert meta["camera_id"] == "wrist" and meta["width"] == frame.color.shape[1] and meta["age_ms"] >= 0
        await a.until(lambda m: m["type"] == "frame")
        jpeg = cv2.imdecode(np.frombuffer(a.jpegs[0], np.uint8), cv2.IMREAD_COLOR)
        assert jpeg.shape == frame.color.shape

        # one operator: a watcher's prompt is refused, and so is a second operator
        ref = {"camera_id": meta["camera_id"], "sequence": meta["sequence"], "stamp_ns": meta["stamp_ns"]}
        await b.send(type="prompt", frame=ref, points=[{"x": 200, "y": 150}])
        assert "take control first" in (await b.until(lambda m: m["type"] == "error"))["message"]
        await a.send(type="take_control")
        assert (await b.until(lambda m: m["type"] == "control"))["operator"] == hello_a["viewer"]
        await b.send(type="take_control")
        assert "holds control" in (await b.until(lambda m: m["type"] == "error"))["message"]
        await c.send(type="take_control", force=True)  # a viewer never takes control
        assert "a viewer watches" in (await c.until(lambda m: m["type"] == "error"))["message"]
        await c.send(type="prompt", frame=ref, points=[{"x": 200, "y": 150}])
        assert "take control first" in (await c.until(lambda m: m["type"] == "error"))["message"]
        await b.send(type="take_control", force=True)  # another operator takes over, and gives it back
        await a.until(lambda m: m["type"] == "control" and m["operator"] == hello_b["viewer"])
        await a.send(type="take_control", force=True)
        await b.until(lambda m: m["type"] == "control" and m["operator"] == hello_a["viewer"])

        # a click: vision segments that frame, every viewer sees the outline
        await a.send(type="prompt", frame=ref, points=[{"x": 200, "y": 150, "positive": True}])
        shown = await b.until(lambda m: m["type"] == "outline")
        assert requests[-1].frame_ref.sequence == meta["sequence"] and requests[-1].prompt.points[0].x_px == 200
        xs, ys = zip(*shown["polygon"])
        assert (min(xs), max(xs), min(ys), max(ys)) == (150, 259, 100, 199) and shown["score"] == 0.93
        assert shown["click_to_outline_ms"] >= 0

        # confirm: the grasp goal goes to motion, phases and the result come back
        await a.send(type="confirm", profile="fragile")
        result = await b.until(lambda m: m["type"] == "result")
        assert result["outcome"] == "succeeded" and result["held"]
        assert grasps[0].profile == "fragile" and grasps[0].prompt.points[0].y_px == 150
        phases = [m["phase"] for m in b.messages if m["type"] == "phase"]
        assert phases[0] == "sent" and phases[-1] == "done"

        # bad input: named, the socket stays
        await a.ws.send_str("{not json")
        assert "not JSON" in (await a.until(lambda m: m["type"] == "error"))["message"]
        await a.send(type="launch_missiles")
        assert "unknown message type" in (await a.until(lambda m: m["type"] == "error"))["message"]

        # push-to-talk: the operator's audio goes to voice as one stream
        await a.send(type="ptt", down=True)
        await a.ws.send_bytes((np.arange(8000, dtype=np.int16) % 100).astype("<i2").tobytes())
        await a.send(type="ptt", down=False)
        chunk = await audio.recv(timeout_s=5)
        assert chunk.stream_id == f"console-{hello_a['viewer']}" and chunk.push_to_talk and len(chunk.samples) == 8000
        assert (await audio.recv(timeout_s=5)).push_to_talk is False

        # the operator's STOP right behind a prompt that takes vision 3 s: it does not wait for it
        await a.send(type="prompt", frame=ref, text="slow")
        await a.send(type="stop")
        estop = await estops.recv(timeout_s=1.0)
        assert estop.engaged and estop.source == f"console:{hello_a['viewer']}"

        # STOP from the watcher, and from a viewer: the e-stop, at once
        await b.send(type="stop")
        estop = await estops.recv(timeout_s=5)
        assert estop.engaged and estop.source == f"console:{hello_b['viewer']}"
        await c.send(type="stop")
        estop = await estops.recv(timeout_s=5)
        assert estop.engaged and estop.source == f"console:{hello_c['viewer']}"

        # 100 prompts in a second start a handful of segmentations; the rest are refused, named
        await asyncio.sleep(3.5)  # the bucket refills (the slow prompt above is answered meanwhile)
        before = len(requests)
        for i in range(100):
            await a.send(type="prompt", frame=ref, points=[{"x": 100 + i, "y": 150}])
        assert "too many prompts" in (await a.until(lambda m: m["type"] == "error" and "too many" in m["message"]))["message"]
        async with asyncio.timeout(10):
            while len(requests) == before:
                await asyncio.sleep(0.05)
        await asyncio.sleep(1.0)  # and no more come
        assert len(requests) - before <= 5
        await c.ws.close()

        # the operator leaves: control is free again
        await a.ws.close()
        await b.until(lambda m: m["type"] == "control" and m["operator"] is None)
        health = await b.until(lambda m: m["type"] == "health" and "console" in m["services"], timeout_s=10)
        assert health["services"]["console"]["state"] == "ready"
        await b.ws.close()
    streamer.cancel()
    await server.close()


def test_the_map_message_is_a_png_with_row_zero_at_the_bottom():
    import base64

    from common.schemas import OccupancyGridMap, Pose2D
    from services.console.protocol import wire
    from services.console.render import map_message

    cells = np.full((4, 6), -1, np.int8)
    cells[0, :] = 0  # the bottom row (smallest y) is free
    cells[3, 5] = 100  # the top right cell is occupied
    grid = OccupancyGridMap(stamp_ns=1, resolution_m=0.05, origin_x_m=-1.0, origin_y_m=-0.5, cells=cells,
                            path_xy_m=np.array([0.0, 0.0, 0.1, 0.05], np.float32))
    message = wire(map_message(grid, Pose2D(x_m=0.1, y_m=0.05, yaw_rad=0.3), (0.5, 0.2, 0.1)))
    png = base64.b64decode(message["png"].split(",", 1)[1])
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_GRAYSCALE)
    assert image.shape == (4, 6)
    assert (image[3, :] == 255).all() and image[0, 5] == 0 and image[1, 1] == 128  # flipped: y up on the page
    assert message["origin"] == [-1.0, -0.5] and message["height"] == 4
    assert message["path"] == [[0.0, 0.0], [pytest.approx(0.1), pytest.approx(0.05)]]
    assert message["pose"] == {"x_m": 0.1, "y_m": 0.05, "yaw_rad": 0.3} and message["target"] == [0.5, 0.2]
