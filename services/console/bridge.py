"""The console's bridge between the bus and the viewers' pages: what a page is sent, what it may
ask, and who may ask it.

The messages are ``protocol.py``'s models (the JSON Schema ``console.js`` reads is exported from
them); the drawing (outline, JPEG, map PNG) is ``render.py``'s.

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
from typing import Any, Literal

import numpy as np
from pydantic import ValidationError

from common.audio import audio_chunks
from common.bus import Bus, keys
from common.bus.action import ActionClient, GoalHandle, StartedGoals
from common.bus.errors import BusError, RemoteError
from common.errors import MobigraspError
from common.robot.kinematics import odom_point
from common.schemas import EStop, FrameRef, GraspGoal, OperatorPrompt, PixelBox, PromptPoint, PromptStroke, RGBDFrame, SegmentationPrompt, SegmentationRequest
from services.console import protocol as p
from services.console.config import ConsoleSettings
from services.console.render import jpeg, map_message, outline

log = logging.getLogger("mobigrasp.console")

AUDIO_RATE_HZ = 16000


class ViewerError(MobigraspError, ValueError):
    """A viewer's message that cannot be carried out; the text goes back to it as ``error``."""


def prompt_of(message: p.Prompt | dict) -> tuple[SegmentationPrompt, FrameRef]:
    """The segmentation prompt and the frame of a viewer's ``prompt`` message; ViewerError naming
    what is wrong."""
    try:
        if isinstance(message, dict):
            parsed = p.parse_viewer_message({"type": "prompt", **message})
            if not isinstance(parsed, p.Prompt):
                raise ViewerError(f"not a prompt message: {parsed.type}")
            message = parsed
        f = message.frame
        ref = FrameRef(camera_id=f.camera_id, sequence=f.sequence, stamp_ns=f.stamp_ns)
        box = message.box
        prompt = SegmentationPrompt(
            points=tuple(PromptPoint(x_px=q.x, y_px=q.y, positive=q.positive) for q in message.points),
            strokes=tuple(PromptStroke(kind=k.kind, points_px=tuple(k.points), positive=k.positive) for k in message.strokes),
            text=(message.text or "").strip() or None,
            box=PixelBox(x0_px=box[0], y0_px=box[1], x1_px=box[2], y1_px=box[3]) if box else None)
    except p.ProtocolError as exc:
        raise ViewerError(str(exc)) from None
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(q) for q in first["loc"])
        raise ViewerError(f"bad prompt: {first['msg']}{f' ({where})' if where else ''}") from None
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
    role: Literal["viewer", "operator"] = "operator"
    """What its login allows (``auth.py``): a viewer watches and may press STOP."""
    login: str = "local"
    prompts: Any = None
    """Its prompt rate limit (a token bucket); None: none."""

    def put(self, message: p.ConsoleModel) -> None:
        """Queue one of ``protocol``'s console messages (the oldest goes when 64 wait)."""
        if self.queue.full():
            self.queue.get_nowait()
            self.dropped += 1
        self.queue.put_nowait(p.wire(message))
        self.wake.set()

    def put_frame(self, meta: p.Frame, jpeg: bytes) -> None:
        self.frame = (p.wire(meta), jpeg)  # a slow viewer skips frames, never falls behind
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
        self.health: dict[str, p.ServiceHealth] = {}
        self.grasps = StartedGoals()
        """The grasp this console started (one at a time), from the moment it is confirmed."""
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
        viewer.put(p.Hello(viewer=viewer.id, operator=self.operator, camera=self.s.camera, role=viewer.role))
        viewer.put(p.Health(services=self.health))
        if self.asking:
            viewer.put(p.Ask(**self.asking))

    def leave(self, viewer_id: str) -> None:
        viewer = self.viewers.pop(viewer_id, None)
        if viewer is not None and viewer.talking:
            self._audio(viewer, np.zeros(0, np.int16), release=True)
        if viewer is not None and viewer.audio_pub is not None:
            viewer.audio_pub.close()
        if self.operator == viewer_id:
            self.operator = None
            self.broadcast(p.Control(operator=None))

    def broadcast(self, message: p.ConsoleModel) -> None:
        for viewer in self.viewers.values():
            viewer.put(message)

    async def handle(self, viewer: Viewer, data: Any) -> None:
        """One text message from a viewer (decoded JSON); ViewerError goes back to it as ``error``."""
        if isinstance(data, dict) and data.get("type") == "stop":  # anyone, at once, before anything else (even a malformed stop)
            self._estop.put(EStop(stamp_ns=self.now_ns(), engaged=True, source=f"console:{viewer.id}", reason="STOP pressed"))
            log.warning("e-stop from the console", extra={"viewer": viewer.id})
            self.broadcast(p.EStopNotice(engaged=True, by=viewer.id))
            return
        try:
            message = p.parse_viewer_message(data)
        except p.ProtocolError as exc:
            raise ViewerError(str(exc)) from None
        if isinstance(message, p.Ping):
            viewer.put(p.Pong(t=message.t))
            return
        if isinstance(message, p.TakeControl):
            if viewer.role != "operator":
                raise ViewerError("a viewer watches (and may press STOP): log in with the operator code to take control")
            if self.operator not in (None, viewer.id):
                if not message.force:
                    raise ViewerError(f"viewer {self.operator} holds control (take it over with force)")
                held = self.viewers.get(self.operator)
                log.warning("control taken over", extra={"by": viewer.id, "by_login": viewer.login, "from": self.operator,
                                                         "from_login": held.login if held else None})
            self.operator = viewer.id
            self.broadcast(p.Control(operator=viewer.id))
            return
        if isinstance(message, p.ReleaseControl):
            if self.operator == viewer.id:
                self.operator = None
                self.broadcast(p.Control(operator=None))
            return
        if self.operator != viewer.id:
            raise ViewerError("take control first: another viewer operates, or nobody does")
        if isinstance(message, p.Prompt) and viewer.prompts is not None and not viewer.prompts.take():
            raise ViewerError(f"too many prompts: at most {self.s.prompt_burst} at once and {self.s.prompt_rate_hz:g} a second")
        if isinstance(message, p.Prompt | p.Confirm | p.Cancel):  # a query or a goal to wait for: never in the way of this viewer's next message (a STOP)
            request = self._prompt(message) if isinstance(message, p.Prompt) else self._confirm(message) if isinstance(message, p.Confirm) else self._cancel()
            self.tasks.create_task(self._reported(viewer, request), name=f"{message.type}-{viewer.id}")
        elif isinstance(message, p.PushToTalk):
            viewer.talking = message.down
            if not viewer.talking:
                self._audio(viewer, np.zeros(0, np.int16), release=True)

    def audio(self, viewer: Viewer, data: bytes) -> None:
        """Binary audio from the operator's page while its talk button is down (16 kHz int16)."""
        if self.operator != viewer.id or not viewer.talking:
            return
        if len(data) % 2:
            raise ViewerError("audio must be 16-bit samples (an even number of bytes)")
        self._audio(viewer, np.frombuffer(data, dtype="<i2").astype(np.int16), release=False)

    def _audio(self, viewer: Viewer, samples: np.ndarray, release: bool) -> None:
        """Samples of the held talk button as voice's chunks (at most half a second each), on the
        viewer's stream; ``release``: the button went up (the utterance ends)."""
        stream = f"console-{viewer.id}"
        if viewer.audio_pub is None:
            viewer.audio_pub = self.bus.publisher(keys.VOICE_AUDIO, stream=stream)
        for chunk in audio_chunks(samples, stream, AUDIO_RATE_HZ, chunk_ms=500.0, push_to_talk=True, release=release,
                                  first_sequence=viewer.audio_sequence, now_ns=self.now_ns):
            viewer.audio_pub.put(chunk)
            viewer.audio_sequence = chunk.sequence + 1
        if release:
            viewer.audio_sequence = 0

    # ------------------------------------------------------------------------------- requests
    async def _reported(self, viewer: Viewer, request) -> None:
        try:
            await request
        except ViewerError as exc:
            viewer.put(p.Error(message=str(exc)))

    async def _prompt(self, message: p.Prompt) -> None:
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
        self.broadcast(p.Outline(polygon=outline(best.mask), score=round(float(best.score), 3), area_px=int(best.area_px),
                                 frame=p.FrameShown(**ref.model_dump()), backend=result.backend,
                                 click_to_outline_ms=round(1000 * (time.monotonic() - t0), 1)))

    async def _confirm(self, message: p.Confirm) -> None:
        if self.asking is not None and message.prompt_id == self.asking["prompt_id"]:  # voice's question
            await self.bus.publish(keys.OPERATOR_PROMPT, OperatorPrompt(stamp_ns=self.now_ns(), prompt_id=self.asking["prompt_id"],
                                                                        source="click", intent="confirm"))
            self.asking = None
            self.broadcast(p.Ask(prompt_id=None))
            return
        prompt = self.last_prompt
        if prompt is None:
            raise ViewerError("nothing to confirm: point out an object first")
        if self.grasps:
            raise ViewerError("a grasp is running: cancel it first")
        try:
            goal = GraspGoal(prompt=prompt, profile=message.profile)
        except ValidationError as exc:
            raise ViewerError(f"bad grasp: {exc.errors()[0]['msg']}") from None
        goal_id = self.grasps.reserve()  # a cancel from now on reaches it, even before motion accepts it
        try:
            handle = await self.grasps.send(self._grasps, goal, goal_id)
        except (MobigraspError, TimeoutError) as exc:
            raise ViewerError(f"motion did not take the grasp: {exc or type(exc).__name__}") from None
        self.broadcast(p.Phase(phase="sent", detail=prompt.text or "", goal_id=goal_id))
        self.tasks.create_task(self._follow(handle), name=f"grasp-{goal_id}")

    async def _follow(self, handle: GoalHandle) -> None:
        async def feedback() -> None:
            async for f in handle.feedback():
                self.broadcast(p.Phase(phase=f.phase, detail=f.detail, goal_id=handle.goal_id,
                                       distance_mm=round(1000 * f.distance_to_target_m) if f.distance_to_target_m is not None else None))

        follower = asyncio.create_task(feedback())
        try:
            result = await handle.result()
            self.broadcast(p.Result(goal_id=handle.goal_id, outcome=result.outcome, held=result.held, phase=result.phase, reason=result.reason))
        except (MobigraspError, TimeoutError) as exc:
            self.broadcast(p.Result(goal_id=handle.goal_id, outcome="failed", held=False, reason=str(exc)))
        finally:
            await asyncio.sleep(0.1)
            follower.cancel()
            self.grasps.forget(handle.goal_id)

    async def _cancel(self) -> None:
        await self.bus.publish(keys.OPERATOR_PROMPT, OperatorPrompt(stamp_ns=self.now_ns(), prompt_id=uuid.uuid4().hex[:12],
                                                                    source="click", intent="cancel"))
        self.grasps.cancel_sending("cancelled at the console")
        for handle in list(self.grasps.running.values()):
            try:
                await handle.cancel("cancelled at the console")
            except (BusError, TimeoutError) as exc:
                raise ViewerError(f"the cancel was not answered: {exc}") from None
        self.last_prompt = None
        self.broadcast(p.Outline(polygon=[], score=None))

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

    def encode(self, frame: RGBDFrame) -> tuple[p.Frame, bytes]:
        data = jpeg(frame.color, self.s.jpeg_quality)
        if data is None:
            raise ViewerError("JPEG encoding failed")
        h, w = frame.color.shape[:2]
        age = round((self.now_ns() - frame.stamp_ns) / 1e6, 1)
        age_ms: float | None = age
        if not -1000.0 < age < 3.6e6:  # stamped on another clock: the twin's time and a wall-clock console
            if not self._clock_warned:
                log.warning("frame stamps are on another clock than the console's (use_sim_time?)", extra={"age_ms": age_ms})
                self._clock_warned = True
            age_ms = None
        return p.Frame(camera_id=frame.camera_id, sequence=frame.sequence, stamp_ns=frame.stamp_ns, age_ms=age_ms, width=w, height=h), data

    async def tracks(self) -> None:
        async for update in self.bus.subscribe(keys.TRACK, policy="latest"):
            self.target_base_m = None if update.lost else update.point_base_m
            if self.viewers:
                self.broadcast(p.Track(track_id=update.track_id, lost=update.lost, polygon=outline(update.mask) if update.mask is not None else [],
                                       point_base_m=update.point_base_m, frame_sequence=update.frame_ref.sequence))

    async def heartbeats(self) -> None:
        beats = self.bus.subscribe(keys.HEARTBEAT, service="*", instance="*", policy="fifo")
        last_sent = 0.0
        async for beat in beats:
            before = self.health.get(beat.service)
            changed = before is None or before.state != beat.state
            self.health[beat.service] = p.ServiceHealth(state=beat.state, detail=beat.detail, instance=beat.instance, t=time.time())
            if changed or time.monotonic() - last_sent > 1.0:  # a state change at once, details once a second
                last_sent = time.monotonic()
                self.broadcast(p.Health(services=self.health))

    async def voice(self) -> None:
        transcripts = self.bus.subscribe(keys.VOICE_TRANSCRIPT, policy="fifo")
        prompts = self.bus.subscribe(keys.OPERATOR_PROMPT, policy="fifo")

        async def heard() -> None:
            async for t in transcripts:
                self.broadcast(p.Transcript(text=t.text, confidence=round(t.confidence, 2),
                                            intent=t.intent.model_dump(mode="json", exclude_none=True) if t.intent else None,
                                            needs_confirmation=t.needs_confirmation))

        self.tasks.create_task(heard(), name="transcripts")
        async for prompt in prompts:
            if prompt.source == "voice" and prompt.needs_confirmation:
                self.asking = {"prompt_id": prompt.prompt_id, "intent": prompt.intent,
                               "text": prompt.prompt.text if prompt.prompt else None}
                self.broadcast(p.Ask(**self.asking))
            elif self.asking is not None and prompt.prompt_id == self.asking["prompt_id"] and prompt.intent in ("cancel", "grasp", "goto", "release"):
                self.asking = None
                self.broadcast(p.Ask(prompt_id=None))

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


def dumps(message: dict) -> str:
    return json.dumps(message, separators=(",", ":"))
