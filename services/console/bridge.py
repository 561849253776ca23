"""The console's bridge between the bus and the viewers' pages: what a page is sent, what it may
ask, and who may ask it.

To each viewer (JSON text messages, and binary JPEG frames each after a ``frame`` message):
``hello`` (its id, who holds control), ``frame`` (sequence, stamp, age at send), ``outline`` (a
prompt's segmentation: polygon, score, click-to-outline time), ``track`` (the tracked target's
polygon and 3D point), ``phase`` and ``result`` (the grasp), ``health`` (every service's last
heartbeat), ``map`` (a PNG of the base's map, with the pose, the path and the tracked target), ``transcript`` and
``ask`` (voice wants a confirmation), ``control`` (who holds it), ``estop``, ``error``.

From a viewer: ``prompt`` (points, box, strokes, text, on the frame it shows), ``confirm``,
``cancel``, ``ptt`` (the talk button, with binary 16 kHz int16 audio between down and up),
``take_control`` / ``release_control``, ``ping``; and ``stop`` from anyone, watcher or not:
the e-stop, at once. Everything else needs control: one operator at a time, the others watch.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
import uuid
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from pydantic import ValidationError

from common.bus import Bus, keys
from common.bus.action import ActionClient, GoalHandle
from common.bus.errors import BusError, RemoteError
from common.errors import MobigraspError
from common.robot.kinematics import odom_point
from common.schemas import AudioChunk, EStop, FrameRef, GraspGoal, OperatorPrompt, PixelBox, PromptPoint, PromptStroke, RGBDFrame, SegmentationPrompt, SegmentationRequest
from services.console.config import ConsoleSettings

log = logging.getLogger("mobigrasp.console")

AUDIO_RATE_HZ = 16000


class ViewerError(MobigraspError, ValueError):
    """A viewer's message that cannot be carried out; the text goes back to it as ``error``."""


def outline(mask: np.ndarray, max_points: int = 200) -> list[list[float]]:
    """The mask's largest outer contour as ``[[x, y], ...]`` pixels, simplified to at most
    ``max_points`` points (empty for an empty mask)."""
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return []
    contour = max(contours, key=cv2.contourArea)
    epsilon = 1.0
    while len(contour) > max_points:
        contour = cv2.approxPolyDP(contour, epsilon, True)
        epsilon *= 1.5
    return [[float(x), float(y)] for x, y in contour.reshape(-1, 2)]


def prompt_of(message: dict) -> tuple[SegmentationPrompt, FrameRef]:
    """The segmentation prompt and the frame of a viewer's ``prompt`` message; ViewerError naming
    what is wrong."""
    try:
        frame = message["frame"]
        ref = FrameRef(camera_id=frame["camera_id"], sequence=int(frame["sequence"]), stamp_ns=int(frame["stamp_ns"]))
        points = tuple(PromptPoint(x_px=float(p["x"]), y_px=float(p["y"]), positive=bool(p.get("positive", True)))
                       for p in message.get("points", ()))
        box = message.get("box")
        strokes = tuple(PromptStroke(kind=s.get("kind", "scribble"), points_px=tuple((float(x), float(y)) for x, y in s["points"]),
                                     positive=bool(s.get("positive", True))) for s in message.get("strokes", ()))
        text = (message.get("text") or "").strip() or None
        prompt = SegmentationPrompt(points=points, strokes=strokes, text=text,
                                    box=PixelBox(x0_px=float(box[0]), y0_px=float(box[1]), x1_px=float(box[2]), y1_px=float(box[3])) if box else None)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise ViewerError(f"bad prompt: {first['msg']}{f' ({where})' if where else ''}") from None
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise ViewerError(f"bad prompt: {exc.__class__.__name__}: {exc}".splitlines()[0]) from None
    return prompt, ref


@dataclass
class Viewer:
    """One connected page: its outgoing queue (frames: only the newest waits) and its state."""

    id: str
    send_json: Any
    send_bytes: Any
    queue: asyncio.Queue = field(default_factory=lambda: asyncio.Queue(maxsize=64))
    frame: tuple[dict, bytes] | None = None
    wake: asyncio.Event = field(default_factory=asyncio.Event)
    audio_sequence: int = 0
    audio_pub: Any = None
    talking: bool = False
    dropped: int = 0

    def put(self, message: dict) -> None:
        if self.queue.full():
            self.queue.get_nowait()
            self.dropped += 1
        self.queue.put_nowait(message)
        self.wake.set()

    def put_frame(self, meta: dict, jpeg: bytes) -> None:
        self.frame = (meta, jpeg)  # a slow viewer skips frames, never falls behind
        self.wake.set()

    async def pump(self) -> None:
        """Send what is queued, control messages first, then the newest frame."""
        while True:
            await self.wake.wait()
            self.wake.clear()
            while not self.queue.empty():
                await self.send_json(self.queue.get_nowait())
            if self.frame is not None:
                (meta, jpeg), self.frame = self.frame, None
                await self.send_json(meta)
                await self.send_bytes(jpeg)


class Console:
    """The bus side: streams to every viewer, and the one operator's requests to the bus."""

    def __init__(self, bus: Bus, settings: ConsoleSettings, now_ns, tasks: asyncio.TaskGroup) -> None:
        self.bus, self.s, self.now_ns, self.tasks = bus, settings, now_ns, tasks
        self.viewers: dict[str, Viewer] = {}
        self.operator: str | None = None
        self.health: dict[str, dict] = {}
        self.grasp: GoalHandle | None = None
        self.last_prompt: SegmentationPrompt | None = None
        self.asking: dict | None = None
        """Voice's prompt waiting for a confirmation (its id, what was heard)."""
        self._clock_warned = False
        self.target_base_m: tuple[float, float, float] | None = None
        """The tracked target in the arm base frame (drawn on the map with the base's pose)."""
        self._grasps = ActionClient(bus, keys.GRASP, clock_ns=self.now_ns)
        self._estop = bus.publisher(keys.ESTOP)

    # ------------------------------------------------------------------------------- viewers
    def join(self, viewer: Viewer) -> None:
        self.viewers[viewer.id] = viewer
        viewer.put({"type": "hello", "viewer": viewer.id, "operator": self.operator, "camera": self.s.camera})
        viewer.put({"type": "health", "services": self.health})
        if self.asking:
            viewer.put({"type": "ask", **self.asking})

    def leave(self, viewer_id: str) -> None:
        viewer = self.viewers.pop(viewer_id, None)
        if viewer is not None and viewer.talking:
            self._audio(viewer, np.zeros(0, np.int16), push_to_talk=False)
        if viewer is not None and viewer.audio_pub is not None:
            viewer.audio_pub.close()
        if self.operator == viewer_id:
            self.operator = None
            self.broadcast({"type": "control", "operator": None})

    def broadcast(self, message: dict) -> None:
        for viewer in self.viewers.values():
            viewer.put(message)

    async def handle(self, viewer: Viewer, message: dict) -> None:
        """One text message from a viewer; ViewerError goes back to it as ``error``."""
        kind = message.get("type")
        if kind == "stop":  # anyone, at once, before anything else
            self._estop.put(EStop(stamp_ns=self.now_ns(), engaged=True, source=f"console:{viewer.id}", reason="STOP pressed"))
            log.warning("e-stop from the console", extra={"viewer": viewer.id})
            self.broadcast({"type": "estop", "engaged": True, "by": viewer.id})
            return
        if kind == "ping":
            viewer.put({"type": "pong", "t": message.get("t")})
            return
        if kind == "take_control":
            if self.operator not in (None, viewer.id):
                raise ViewerError(f"viewer {self.operator} holds control")
            self.operator = viewer.id
            self.broadcast({"type": "control", "operator": viewer.id})
            return
        if kind == "release_control":
            if self.operator == viewer.id:
                self.operator = None
                self.broadcast({"type": "control", "operator": None})
            return
        if self.operator != viewer.id:
            raise ViewerError("take control first: another viewer operates, or nobody does" if kind in OPERATOR_ONLY
                              else f"unknown message type {kind!r}")
        if kind in SLOW:  # a query or a goal to wait for: never in the way of this viewer's next message (a STOP)
            self.tasks.create_task(self._reported(viewer, SLOW[kind](self, viewer, message)), name=f"{kind}-{viewer.id}")
        elif kind == "ptt":
            viewer.talking = bool(message.get("down"))
            if not viewer.talking:
                self._audio(viewer, np.zeros(0, np.int16), push_to_talk=False)
        else:
            raise ViewerError(f"unknown message type {kind!r}")

    def audio(self, viewer: Viewer, data: bytes) -> None:
        """Binary audio from the operator's page while its talk button is down (16 kHz int16)."""
        if self.operator != viewer.id or not viewer.talking:
            return
        if len(data) % 2:
            raise ViewerError("audio must be 16-bit samples (an even number of bytes)")
        samples = np.frombuffer(data, dtype="<i2").astype(np.int16)
        for i in range(0, len(samples), AUDIO_RATE_HZ // 2):  # at most half a second a chunk
            self._audio(viewer, samples[i:i + AUDIO_RATE_HZ // 2], push_to_talk=True)

    def _audio(self, viewer: Viewer, samples: np.ndarray, push_to_talk: bool) -> None:
        stream = f"console-{viewer.id}"
        if viewer.audio_pub is None:
            viewer.audio_pub = self.bus.publisher(keys.VOICE_AUDIO, stream=stream)
        viewer.audio_pub.put(AudioChunk(
            stamp_ns=self.now_ns(), stream_id=stream, sequence=viewer.audio_sequence, sample_rate_hz=AUDIO_RATE_HZ,
            samples=samples, push_to_talk=push_to_talk))
        viewer.audio_sequence = 0 if not push_to_talk else viewer.audio_sequence + 1

    # ------------------------------------------------------------------------------- requests
    async def _reported(self, viewer: Viewer, request) -> None:
        try:
            await request
        except ViewerError as exc:
            viewer.put({"type": "error", "message": str(exc)})

    async def _prompt(self, viewer: Viewer, message: dict) -> None:
        prompt, ref = prompt_of(message)
        t0 = time.monotonic()
        request = SegmentationRequest(request_id=uuid.uuid4().hex[:12], frame_ref=ref, prompt=prompt)
        try:
            result = await self.bus.query(keys.SEGMENT, request)
        except (RemoteError, BusError, TimeoutError) as exc:
            raise ViewerError(f"vision could not segment it: {exc or type(exc).__name__}") from None
        if not result.masks:
            raise ViewerError("vision found nothing there")
        best = result.masks[0]
        self.last_prompt = prompt
        self.broadcast({"type": "outline", "polygon": outline(best.mask), "score": round(float(best.score), 3),
                        "area_px": int(best.area_px), "frame": ref.model_dump(), "backend": result.backend,
                        "click_to_outline_ms": round(1000 * (time.monotonic() - t0), 1)})

    async def _confirm(self, viewer: Viewer, message: dict) -> None:
        if self.asking is not None and message.get("prompt_id") == self.asking["prompt_id"]:  # voice's question
            await self.bus.publish(keys.OPERATOR_PROMPT, OperatorPrompt(stamp_ns=self.now_ns(), prompt_id=self.asking["prompt_id"],
                                                                        source="click", intent="confirm"))
            self.asking = None
            self.broadcast({"type": "ask", "prompt_id": None})
            return
        prompt = self.last_prompt
        if prompt is None:
            raise ViewerError("nothing to confirm: point out an object first")
        if self.grasp is not None:
            raise ViewerError("a grasp is running: cancel it first")
        profile = message.get("profile", "normal")
        try:
            goal = GraspGoal(prompt=prompt, profile=profile)
        except ValidationError as exc:
            raise ViewerError(f"bad grasp: {exc.errors()[0]['msg']}") from None
        try:
            self.grasp = await self._grasps.send_goal(goal)
        except (MobigraspError, TimeoutError) as exc:
            raise ViewerError(f"motion did not take the grasp: {exc or type(exc).__name__}") from None
        self.broadcast({"type": "phase", "phase": "sent", "detail": prompt.text or "", "goal_id": self.grasp.goal_id})
        self.tasks.create_task(self._follow(self.grasp), name=f"grasp-{self.grasp.goal_id}")

    async def _follow(self, handle: GoalHandle) -> None:
        async def feedback() -> None:
            async for f in handle.feedback():
                self.broadcast({"type": "phase", "phase": f.phase, "detail": f.detail, "goal_id": handle.goal_id,
                                "distance_mm": round(1000 * f.distance_to_target_m) if f.distance_to_target_m is not None else None})

        follower = asyncio.create_task(feedback())
        try:
            result = await handle.result()
            self.broadcast({"type": "result", "goal_id": handle.goal_id, "outcome": result.outcome, "held": result.held,
                            "phase": result.phase, "reason": result.reason})
        except (MobigraspError, TimeoutError) as exc:
            self.broadcast({"type": "result", "goal_id": handle.goal_id, "outcome": "failed", "held": False, "reason": str(exc)})
        finally:
            await asyncio.sleep(0.1)
            follower.cancel()
            if self.grasp is handle:
                self.grasp = None

    async def _cancel(self, viewer: Viewer, message: dict) -> None:
        await self.bus.publish(keys.OPERATOR_PROMPT, OperatorPrompt(stamp_ns=self.now_ns(), prompt_id=uuid.uuid4().hex[:12],
                                                                    source="click", intent="cancel"))
        if self.grasp is not None:
            try:
                await self.grasp.cancel("cancelled at the console")
            except (BusError, TimeoutError) as exc:
                raise ViewerError(f"the cancel was not answered: {exc}") from None
        self.last_prompt = None
        self.broadcast({"type": "outline", "polygon": [], "score": None})

    # ------------------------------------------------------------------------------- streams
    async def video(self) -> None:
        frames = self.bus.subscribe(keys.CAMERA_RGBD, camera=self.s.camera, policy="latest")
        period = 1.0 / self.s.video_fps
        async for frame in frames:
            if not self.viewers:
                continue
            t0 = time.monotonic()
            meta, jpeg = self.encode(frame)
            for viewer in self.viewers.values():
                viewer.put_frame(meta, jpeg)
            await asyncio.sleep(max(0.0, period - (time.monotonic() - t0)))

    def encode(self, frame: RGBDFrame) -> tuple[dict, bytes]:
        ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(frame.color, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, self.s.jpeg_quality])
        if not ok:
            raise ViewerError("JPEG encoding failed")
        h, w = frame.color.shape[:2]
        age = round((self.now_ns() - frame.stamp_ns) / 1e6, 1)
        age_ms: float | None = age
        if not -1000.0 < age < 3.6e6:  # stamped on another clock: the twin's time and a wall-clock console
            if not self._clock_warned:
                log.warning("frame stamps are on another clock than the console's (use_sim_time?)", extra={"age_ms": age_ms})
                self._clock_warned = True
            age_ms = None
        meta = {"type": "frame", "camera_id": frame.camera_id, "sequence": frame.sequence, "stamp_ns": frame.stamp_ns,
                "age_ms": age_ms, "width": w, "height": h}
        return meta, jpeg.tobytes()

    async def tracks(self) -> None:
        async for update in self.bus.subscribe(keys.TRACK, policy="latest"):
            self.target_base_m = None if update.lost else update.point_base_m
            if self.viewers:
                self.broadcast({"type": "track", "track_id": update.track_id, "lost": update.lost,
                                "polygon": outline(update.mask) if update.mask is not None else [],
                                "point_base_m": update.point_base_m, "frame_sequence": update.frame_ref.sequence})

    async def heartbeats(self) -> None:
        beats = self.bus.subscribe(keys.HEARTBEAT, service="*", instance="*", policy="fifo")
        last_sent = 0.0
        async for beat in beats:
            changed = self.health.get(beat.service, {}).get("state") != beat.state
            self.health[beat.service] = {"state": beat.state, "detail": beat.detail, "instance": beat.instance, "t": time.time()}
            if changed or time.monotonic() - last_sent > 1.0:  # a state change at once, details once a second
                last_sent = time.monotonic()
                self.broadcast({"type": "health", "services": self.health})

    async def voice(self) -> None:
        transcripts = self.bus.subscribe(keys.VOICE_TRANSCRIPT, policy="fifo")
        prompts = self.bus.subscribe(keys.OPERATOR_PROMPT, policy="fifo")

        async def heard() -> None:
            async for t in transcripts:
                self.broadcast({"type": "transcript", "text": t.text, "confidence": round(t.confidence, 2),
                                "intent": t.intent.model_dump(mode="json", exclude_none=True) if t.intent else None,
                                "needs_confirmation": t.needs_confirmation})

        self.tasks.create_task(heard(), name="transcripts")
        async for prompt in prompts:
            if prompt.source == "voice" and prompt.needs_confirmation:
                self.asking = {"prompt_id": prompt.prompt_id, "intent": prompt.intent,
                               "text": prompt.prompt.text if prompt.prompt else None}
                self.broadcast({"type": "ask", **self.asking})
            elif self.asking is not None and prompt.prompt_id == self.asking["prompt_id"] and prompt.intent in ("cancel", "grasp", "goto", "release"):
                self.asking = None
                self.broadcast({"type": "ask", "prompt_id": None})

    async def maps(self) -> None:
        from common.schemas import MapRequest

        poses = self.bus.subscribe(keys.BASE_POSE, policy="latest")
        newest: list = []

        async def follow() -> None:
            async for pose in poses:
                newest[:] = [pose]

        self.tasks.create_task(follow(), name="base-pose")
        while True:
            await asyncio.sleep(self.s.map_period_s)
            if not self.viewers or "base" not in self.health:
                continue
            try:
                grid = await self.bus.query(keys.BASE_MAP, MapRequest(include_path=True), timeout_s=2.0)
            except (RemoteError, BusError, TimeoutError):
                continue
            pose = newest[0] if newest else None
            target = odom_point(pose, self.target_base_m) if pose is not None and self.target_base_m is not None else None
            self.broadcast(map_message(grid, pose.pose if pose is not None else None, target))


OPERATOR_ONLY = ("prompt", "confirm", "cancel", "ptt")
SLOW = {"prompt": Console._prompt, "confirm": Console._confirm, "cancel": Console._cancel}
"""Requests that wait on the bus (a segmentation, a goal): each runs as its own task."""


def map_message(grid, pose=None, target_xy_m=None) -> dict:
    """The base's map as a PNG (data URL; unknown grey, free white, occupied black, row 0 at the
    bottom) with what the page needs to draw the pose and path on it."""
    import base64

    cells = grid.cells
    image = np.full(cells.shape, 128, np.uint8)
    image[cells == 0] = 255
    image[cells >= 50] = 0
    ok, png = cv2.imencode(".png", np.flipud(image))
    path = grid.path_xy_m.reshape(-1, 2).tolist() if grid.path_xy_m is not None else []
    return {"type": "map", "png": "data:image/png;base64," + base64.b64encode(png.tobytes()).decode() if ok else None,
            "resolution_m": grid.resolution_m, "origin": [grid.origin_x_m, grid.origin_y_m], "height": int(cells.shape[0]),
            "pose": pose.model_dump() if pose is not None else None, "path": path,
            "target": list(target_xy_m[:2]) if target_xy_m is not None else None}


def dumps(message: dict) -> str:
    return json.dumps(message, separators=(",", ":"))
