"""The vision service process: wiring between the bus and the vision logic.

In its capture role it runs the camera driver and publishes RGB-D frames
(``vision/camera/wrist/rgbd``, with the joint state at capture); in its segment role it serves
``vision/segment`` on cached frames with the configured backend (``rgbd``, ``sam``, ``mobilesam``)
and grounder (``words``, ``clip``) and, once the operator confirms a prompt (``operator/prompt``,
intent ``confirm``), tracks that object on every new frame (``vision/track``).
"""

from __future__ import annotations

import asyncio
import logging
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from common.bus import Publisher, keys
from common.bus.channel import RawSample
from common.errors import MobigraspError
from common.frozen import Signature, fresh_only
from common.robot.kinematics import T_odom_arm, odom_point
from common.robot.pose_history import PoseHistory
from common.runtime.driver import load_driver, relay_stream
from common.runtime.service import Service
from common.schemas import JointState, RGBDFrame, SegmentationRequest, TrackUpdate
from common.schemas.codec import decode
from services.vision.config import VisionSettings
from services.vision.drivers import CAMERA_DRIVERS
from services.vision.frame_signature import encoded_frame_signature, frame_signature
from services.vision.grounding import GROUNDERS
from services.vision.segmentation import BACKENDS as SEGMENTERS
from services.vision.segmentation import TORCH_BACKENDS
from services.vision.server import FrameCache, SegmentationServer
from services.vision.tracker import Tracker

log = logging.getLogger("mobigrasp.vision")


class JointStateHistory:
    """The last second of ``arm/joint_state``, to attach the state at capture to a real camera's
    frames: the sample nearest the frame's stamp, if within ``max_gap_ns``."""

    def __init__(self, size: int = 200, max_gap_ns: int = 30_000_000) -> None:
        self._states: deque[JointState] = deque(maxlen=size)
        self._max_gap_ns = max_gap_ns

    async def follow(self, sub) -> None:
        async for state in sub:
            self._states.append(state)

    def at(self, stamp_ns: int) -> JointState | None:
        if not self._states:
            return None
        best = min(self._states, key=lambda s: abs(s.stamp_ns - stamp_ns))
        return best if abs(best.stamp_ns - stamp_ns) <= self._max_gap_ns else None


class VisionService(Service[VisionSettings]):
    """Visual interpretation: camera capture, promptable segmentation, 3D localization, tracking."""

    name = "vision"
    settings_type = VisionSettings

    # made in run() (segment role), used by the tasks it starts
    tracker: Tracker
    _tracker_lock: asyncio.Lock
    T_map_odom: np.ndarray | None = None
    """The odometry frame in the map (``_follow_map``; None without a base pose in the map)."""
    _carry_in_map = False
    """The present track is carried in the map frame (``_T_world_arm``)."""
    _track_pub: Publisher[TrackUpdate]
    last_track: TrackUpdate | None

    def _grounder(self):
        s = self.settings
        if s.grounder == "clip":
            return load_driver(GROUNDERS, "clip", checkpoint=s.grounder_checkpoint, vocab=s.grounder_vocab, device=s.segmenter_device)
        return load_driver(GROUNDERS, s.grounder)

    def _segmenter(self, grounder=None):
        """The configured backend; ``grounder`` for text prompts (None: the ``words`` default)."""
        s = self.settings
        if s.segmenter == "sam":
            return load_driver(SEGMENTERS, "sam", checkpoint=s.segmenter_checkpoint, variant=s.segmenter_variant, device=s.segmenter_device,
                               grounder=grounder)
        if s.segmenter == "mobilesam":
            return load_driver(SEGMENTERS, "mobilesam", checkpoint=s.segmenter_checkpoint, device=s.segmenter_device, grounder=grounder)
        return load_driver(SEGMENTERS, s.segmenter, grounder=grounder)

    async def _operator(self, prompts) -> None:
        """``confirm`` starts tracking the prompt's object on the prompt's frame; ``cancel`` stops
        it: an operator's (any id but an earlier track's), or the end of the goal that tracked it
        (its id). A cancel naming a track that another has replaced since stops nothing."""
        started: deque[str] = deque(maxlen=64)  # the tracks started, newest last
        async for prompt in prompts:
            if prompt.intent == "cancel":
                track = self.tracker.track
                if track is None or (prompt.prompt_id != track.track_id and prompt.prompt_id in started):
                    continue
                async with self._tracker_lock:
                    self.tracker.stop()
                log.info("tracking stopped", extra={"prompt_id": prompt.prompt_id})
            elif prompt.intent == "confirm" and prompt.prompt is not None and prompt.frame_ref is not None:
                try:
                    frame = self.frames.get(prompt.frame_ref)
                    request = SegmentationRequest(request_id=prompt.prompt_id, frame_ref=prompt.frame_ref, prompt=prompt.prompt)
                    mask = (await self.server.handle(request)).masks[0].mask
                    async with self._tracker_lock:
                        self._carry_in_map = self.T_map_odom is not None  # one frame for a track's life: a switch would jump it
                        await asyncio.to_thread(self.tracker.start, prompt.prompt_id, frame, mask,
                                                self._T_world_arm(frame.stamp_ns))
                    started.append(prompt.prompt_id)
                    log.info("tracking started", extra={"prompt_id": prompt.prompt_id})
                except MobigraspError as exc:  # a confirm that cannot be tracked moves nothing: say why
                    log.warning("cannot track the confirmed prompt", extra={"prompt_id": prompt.prompt_id, "reason": str(exc)})

    def _T_world_arm(self, stamp_ns: int) -> np.ndarray | None:
        """The arm base frame at ``stamp_ns`` in the frame the track is carried in (None before
        any odometry): the map, where the base's SLAM gave a pose when the track started (the
        odometry at the frame's time, corrected by the newest ``T_map_odom``), else the odometry
        frame. Odometry alone turns by what the tracks turned, and a crawler's tracks slip (15 %
        of a turn in the twin: 8 cm at half a metre after a 60 degree turn); the scan matching
        sees the turn the base made."""
        pose = self.odom_history.at(stamp_ns)
        if pose is None:
            return None
        T = T_odom_arm(pose)
        return self.T_map_odom @ T if self._carry_in_map and self.T_map_odom is not None else T

    async def _follow_map(self) -> None:
        """``T_map_odom`` from each base pose in the map (``base/pose``, per scan) and the
        odometry at its stamp."""
        async for pose in self.bus.subscribe(keys.BASE_POSE, policy="latest"):
            odom = self.odom_history.at(pose.stamp_ns)
            if odom is not None:
                self.T_map_odom = T_odom_arm(pose) @ np.linalg.inv(T_odom_arm(odom))

    async def _track(self, frames_in) -> None:
        """Each newest frame while a target is tracked: one ``vision/track`` update."""
        updates = self._track_pub
        odometry = self.bus.subscribe(keys.ODOMETRY, policy="fifo")  # every sample: frames are placed at their own time
        history = self.odom_history

        async def follow_odometry() -> None:
            async for odom in odometry:
                history.append(odom.stamp_ns, (odom.pose.x_m, odom.pose.y_m, odom.pose.yaw_rad))

        self.tasks.create_task(follow_odometry(), name="odometry")
        self.tasks.create_task(self._follow_map(), name="map-pose")
        async for sample in frames_in:
            if self.tracker.track is None:
                continue
            try:
                frame = decode(sample.payload, RGBDFrame, key=sample.key)
                async with self._tracker_lock:
                    if self.tracker.track is None:
                        continue
                    update = await asyncio.to_thread(self.tracker.update, frame, self._T_world_arm(frame.stamp_ns))
            except MobigraspError as exc:
                log.warning("tracking skipped a frame", extra={"reason": str(exc)})
                continue
            pose = self.odom_history.at(frame.stamp_ns)
            if pose is not None and update.point_base_m is not None:
                update = update.model_copy(update={"point_odom_m": odom_point(pose, update.point_base_m)})
            if self.camera_frozen:  # a view from before the freeze, done late: it must not look fresh
                update = _source_lost(update)
            self.last_track = update
            updates.put(update)

    def _camera_freeze(self, frozen: bool, detail: str) -> None:
        """The camera froze (or is back): the track it feeds is reported lost, once, so that a
        grasp or an approach on it stops now; tracking goes on with the next fresh frame."""
        self.camera_frozen = frozen
        last = self.last_track
        if frozen and last is not None and self.tracker.track is not None and last.track_id == self.tracker.track.track_id:
            self._track_pub.put(_source_lost(last, since_ns=self.clock.now_ns()))
            log.warning("track reported lost: the camera is frozen", extra={"track_id": last.track_id, "reason": detail})

    async def _cache_frames(self) -> None:
        async for sample in self.bus.subscribe_raw(keys.CAMERA_RGBD.wildcard(self.bus.robot), policy="fifo", depth=8):
            self.frames.add_raw(sample)

    async def run(self) -> None:
        s = self.settings
        self.odom_history = PoseHistory()
        """The base's odometry (empty until the base publishes): carries tracks along as it drives,
        each frame with the pose of its own capture time."""
        self.T_map_odom = None
        self._carry_in_map = False
        self.camera_frozen = False
        """The camera repeats itself (``camera_frozen_s``): its frames are not published, the track is lost."""
        self.last_track = None
        self.frames = FrameCache(s.frame_cache)
        if s.role in ("all", "capture"):
            extra = {}
            if s.camera_driver != "sim":  # a real camera: the joint state at capture comes from the arm's stream
                history = JointStateHistory()
                self.tasks.create_task(history.follow(self.bus.subscribe(keys.JOINT_STATE, policy="fifo", depth=256)))
                extra["joint_state_at"] = history.at
            self.camera = CAMERA_DRIVERS.load(s.camera_driver, self.bus, **extra)
            await self.camera.connect()
            self.resources.push_async_callback(self.camera.close)
            frames = self.bus.publisher(keys.CAMERA_RGBD, camera="wrist")

            def publish(frame: RGBDFrame) -> None:
                frames.put(frame)
                self.frames.add_frame(frame)

            def relay(sample: RawSample) -> None:  # already encoded by the one codec: forward the bytes
                frames.put_bytes(sample.zbytes)
                self.frames.add_raw(sample)

            out: Callable[[Any], None]  # a RawSample or an RGBDFrame, as read gives
            signature: Callable[[Any], Signature | None]
            if self.camera.next_encoded is not None:
                read, out, signature = self.camera.next_encoded, relay, encoded_frame_signature
            else:
                read, out, signature = self.camera.next_frame, publish, frame_signature
            # every driver's frames pass the frozen-camera check: a repeat is never published
            read = fresh_only(self, "camera", "the wrist camera", read, signature, s.camera_frozen_s,
                              self._camera_freeze if s.role == "all" else None)
            self.tasks.create_task(relay_stream(self, "camera", read, out, s.frame_timeout_s))
        if s.role in ("all", "segment"):
            self.server = SegmentationServer(self._segmenter(self._grounder()), self.frames)
            self.bus.serve(keys.SEGMENT, self.server.handle)
            if s.role == "segment":  # frames come over the bus from the capture side
                self.tasks.create_task(self._cache_frames(), name="frame-cache")
            self._track_pub = self.bus.publisher(keys.TRACK)
            self.tracker = Tracker(self.server.segmenter if s.segmenter in TORCH_BACKENDS else self._segmenter())  # one SAM in memory
            self._tracker_lock = asyncio.Lock()
            prompts = self.bus.subscribe(keys.OPERATOR_PROMPT, policy="fifo")
            frames_in = self.bus.subscribe_raw(keys.CAMERA_RGBD.wildcard(self.bus.robot), policy="latest")
            self.tasks.create_task(self._operator(prompts), name="operator")
            self.tasks.create_task(self._track(frames_in), name="tracking")
        self.set_health("ready", f"{s.segmenter} segmenter, {s.grounder} grounder (role {s.role})" if s.role != "capture"
                        else f"camera {s.camera_driver} (role {s.role})")


def _source_lost(update: TrackUpdate, since_ns: int | None = None) -> TrackUpdate:
    """``update`` as a lost track: its camera gives no new view. ``since_ns``: now, to age it."""
    age_ms = update.age_ms if since_ns is None else update.age_ms + max(0.0, (since_ns - update.stamp_ns) / 1e6)
    return update.model_copy(update={"lost": True, "confidence": 0.0, "mask": None, "box": None, "age_ms": age_ms})
