"""The grasp action, the paper's Algorithm 1: from an object pointed out to the object held.

Phases (each reported as ``GraspFeedback``, with how far the TCP is from the target):

* ``locate``: a goal with a ``prompt`` is segmented on the newest wrist frame (``vision/segment``,
  so a prompt that matches nothing fails at once with vision's reason) and confirmed
  (``operator/prompt``, intent ``confirm``, the goal id as the prompt id): vision tracks it as
  track ``<goal id>``. A goal with a ``track_id`` uses that track. Either way the first fresh
  ``vision/track`` update with a 3D point locates the target.
* ``ik``: the grasp pose from what the track says (``grasp_geometry``), solved with placo, and
  a straight approach line to it (``plan_grasp``). The goal's ``auto`` approach means top-down:
  from the side, a table-top object is lost by the wrist camera on the way, and the fingers
  sweep the table (``front`` stays available when a goal asks for it).
* ``approach_base``: out of reach, and the goal allows base motion, the base's Approach action
  (``base/navigate``, mode ``approach`` on this track) brings the target to the standoff distance
  ``ik.standoff`` gives, guided by the track; the grasp is then solved again from views taken after
  the base stopped. Otherwise, or when that fails, the result is ``out_of_reach`` with the
  standoff pose.
* ``plan`` / ``precheck``: the pre-grasp pose (``pregrasp_distance_m`` back along the approach)
  and the straight approach from it, each checked through the kinematic model (joint range,
  floor, the base's body, self-collision, and the estimated support surface under the object).
* ``execute``: streamed to the pre-grasp pose; every fresh track update re-solves the pre-grasp
  IK and moves the ruckig target, without a stop (the view sharpens as the camera comes over the
  object). Within ``handoff_m`` of the pre-grasp pose the wrist camera is too close to the object
  for depth (the D415 sees from 0.16 m): tracking is no longer required. ``pregrasp``: the median
  of the ``settle_updates`` most confident of the newest fresh views is the final estimate, the
  pose is corrected to it, and the gripper is open to the object's width plus ``open_margin_m``.
* ``approach``: the straight line down to the grasp pose at ``approach_speed_scale`` (too close
  for the camera: the estimate is final). ``grasp``: ``grip`` with the goal's force profile.
  ``verify``: the gripper reports ``holding`` with the fingers apart (not closed on nothing).
  ``lift``: up ``lift_height_m``, and the hold verified again.

Safety, checked every control period while a goal runs: a cancel, the e-stop, a vision or
gripper process vanishing (liveliness) or frozen (its heartbeat silent), in every phase, the
same for the base when one was there at the start (the platform under the arm: a mobile
manipulator whose platform controller died stops), the track going stale or lost before the pre-grasp estimate is
final, or the arm's own controlled stop (stale joint state) stop the arm through ruckig
(controlled) and end the goal; nothing moves again until a new goal or command. Vision counts in
every phase, also after the track is handed off (its views are final then): the operator watches
the grasp through vision's relay and overlay, and a frozen perception process means a sick
stack, not one to go on moving with.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from common.bus import keys
from common.bus.action import ActionClient, GoalFailed
from common.bus.errors import BusError, GoalRejected, RemoteError
from common.errors import MobigraspError
from common.robot import ROBOT
from common.robot.kinematics import T_base_arm
from common.runtime.liveness import instance_of
from common.schemas import (FrameRef, GraspFeedback, GraspGoal, GraspResult, GripperCommand, GripperState, NavigationGoal, OperatorPrompt,
                            RGBDFrame, SegmentationRequest, TrackUpdate)
from common.schemas.types import clip
from services.motion.check import Box, PlanRejected, check_motion
from services.motion.ik import IKError

if TYPE_CHECKING:
    from common.bus.action import GoalContext
    from services.motion.service import MotionService

log = logging.getLogger("mobigrasp.motion.grasp")

TIP_CLEARANCE_M = 0.008  # finger tips above the object's estimated bottom
MIN_HEIGHT_M = 0.02  # an object is assumed at least this tall
SUPPORT_BELOW_M = 0.02  # the support surface box's top, below the estimated bottom
SUPPORT_HALF_M = 0.25  # and its half size around the object
MIN_PREGRASP_M = 0.06  # the shortest approach line
WAYPOINT_TOL_M = 0.005  # the approach line's waypoints before the grasp pose: near enough
RETARGET_DEADBAND_M = 0.003  # a track update moving the pre-grasp point less than this leaves the target


class GraspStop(MobigraspError):
    """The goal ends here: ``outcome`` and ``reason`` go into the result."""

    def __init__(self, outcome: str, reason: str, standoff=None) -> None:
        super().__init__(reason)
        self.outcome, self.reason, self.standoff = outcome, reason, standoff


@dataclass(frozen=True)
class GraspGeometry:
    """Where to grasp, ``base_link`` frame: the TCP at ``grasp_m``, the fingers closing along
    ``closing_yaw_rad`` (across the object's narrow side), opened to ``open_width_m`` first; the
    object's estimated ``top_z_m`` and ``bottom_z_m``."""

    grasp_m: np.ndarray
    closing_yaw_rad: float
    open_width_m: float
    top_z_m: float
    bottom_z_m: float

    @property
    def support(self) -> Box:
        """The surface the object stands on, as an obstacle for the pre-execution check."""
        x, y, z = self.grasp_m[0], self.grasp_m[1], self.bottom_z_m - SUPPORT_BELOW_M
        return Box("support surface", (x - SUPPORT_HALF_M, y - SUPPORT_HALF_M, z - 0.05), (x + SUPPORT_HALF_M, y + SUPPORT_HALF_M, z))


def grasp_geometry(update: TrackUpdate, height_m: float, open_margin_m: float) -> GraspGeometry:
    """The grasp for the object as ``update`` sees it: the finger tips ``TIP_CLEARANCE_M`` above
    its bottom, or as deep as the fingers go, whichever is higher. The top and the bottom are
    the track's (its highest points, the surface around it) where it has them; else the top
    from the visible points' centroid and spread, and the object ``height_m`` tall (the
    tallest its views have shown it)."""
    if update.point_base_m is None or update.extent_m is None:
        raise GraspStop("lost_target", f"track {update.track_id} gives no 3D point in the arm frame")
    g = ROBOT.gripper
    T = T_base_arm()
    p = (T @ np.array([*update.point_base_m, 1.0]))[:3]
    _, minor, vertical = update.extent_m

    def height_in_base(z_arm: float) -> float:
        return float((T @ np.array([update.point_base_m[0], update.point_base_m[1], z_arm, 1.0]))[2])

    top = height_in_base(update.top_z_m) if update.top_z_m is not None else float(p[2] + vertical / 2)
    support = height_in_base(update.support_z_m) if update.support_z_m is not None else None
    if support is not None and support < top - 0.75 * MIN_HEIGHT_M:
        height = top - support
    else:  # no surface seen around it (or not below its top): what the views showed
        height = max(height_m, vertical, MIN_HEIGHT_M)
    depth = min(height - TIP_CLEARANCE_M, g.finger_length_m - 0.005)  # how far the tips go below the top
    tcp_z = top - depth + g.finger_length_m / 2
    major = update.major_axis_base or (1.0, 0.0, 0.0)
    closing = math.atan2(major[1], major[0]) + math.pi / 2  # across the narrow side
    open_width = min(g.max_width_m, max(minor + open_margin_m, 0.05))
    return GraspGeometry(np.array([p[0], p[1], tcp_z]), closing, open_width, top, top - height)


@dataclass(frozen=True)
class GraspPlan:
    pregrasp: np.ndarray  # joints at the start of the approach line
    line: list  # joints along it, the grasp pose last
    axis: np.ndarray  # the approach direction (base_link)
    distance_m: float  # the approach line's length
    mode: str  # top or front


def plan_grasp(ik, geometry: GraspGeometry, approach: str = "auto", distance_m: float = 0.12, steps: int = 4, seed=None) -> GraspPlan:
    """The grasp pose and a straight approach line to it, from ``distance_m`` back along the
    approach or as far back as the arm reaches (down to ``MIN_PREGRASP_M``); ``GraspStop``
    (``out_of_reach``, with the standoff pose where the base should stand) if there is none."""
    mode = "top" if approach == "auto" else approach  # auto: top-down (see the module's ik)
    try:
        grasp = ik.solve(geometry.grasp_m, mode, geometry.closing_yaw_rad, seed=seed)
        axis = ik.approach_axis(geometry.grasp_m, grasp.approach)
        why = ""
        for distance in np.arange(distance_m, MIN_PREGRASP_M - 1e-9, -0.02):
            line: list[np.ndarray] = []
            try:
                for f in np.linspace(0.0, 1.0, steps + 1)[1:]:  # from the grasp back along the approach
                    point = geometry.grasp_m - axis * distance * f
                    line.append(ik.solve(point, mode, geometry.closing_yaw_rad, seed=line[-1] if line else grasp.q,
                                         tolerance_m=WAYPOINT_TOL_M).q)
            except IKError as exc:
                why = f"no {mode} approach line to the grasp: {exc}"
                continue
            line.reverse()
            return GraspPlan(line[0], [*line[1:], grasp.q], axis, float(distance), mode)
    except IKError as exc:
        why = str(exc)
    try:
        stand = ik.standoff(geometry.grasp_m, mode)
    except IKError:
        stand = None
    raise GraspStop("out_of_reach", why, stand)


class GraspRun:
    """One grasp goal on the motion service (``svc``): its phases, its watchdogs, its result."""

    def __init__(self, svc: MotionService, ctx: GoalContext[GraspGoal, GraspFeedback]) -> None:
        self.svc, self.ctx, self.goal = svc, ctx, ctx.goal
        self.s = svc.settings
        self.phase = "locate"
        self._grips = 0
        self.track_id = self.goal.track_id or ctx.goal_id
        self.updates: deque[TrackUpdate] = deque(maxlen=300)
        self.n_updates = 0  # fresh updates so far (the deque keeps the newest)
        self._fresh_at = -math.inf  # monotonic time of the last fresh track update
        self._lost = ""
        self._jumps = 0
        self.tracking_required = True
        self.target: GraspGeometry | None = None
        self.gripper: GripperState | None = None
        self.vision_at_start: set[str] = set()
        self.base_at_start: set[str] = set()
        """The base processes alive when the goal started: the platform under the arm (its
        odometry places the track), watched in every phase, not only while it drives."""
        self.t_phase = time.monotonic()
        self.phase_s: dict[str, float] = {}

    # ----------------------------------------------------------------------------- plumbing
    async def feedback(self, phase: str, detail: str = "") -> None:
        now = time.monotonic()
        self.phase_s[self.phase] = self.phase_s.get(self.phase, 0.0) + now - self.t_phase
        self.phase, self.t_phase = phase, now
        distance = None
        if self.target is not None:
            distance = float(np.linalg.norm(self.svc.tcp_m() - self.target.grasp_m))
        log.info("grasp %s: %s %s", self.ctx.goal_id, phase, detail)
        await self.ctx.feedback(GraspFeedback(stamp_ns=self.svc.clock.now_ns(), phase=phase, detail=clip(detail),  # type: ignore[arg-type]
                                              target_base_m=tuple(self.target.grasp_m.tolist()) if self.target is not None else None,
                                              distance_to_target_m=distance))

    def watch(self) -> None:
        """Raise ``GraspStop`` if the goal must end now (see the module's Safety)."""
        svc = self.svc
        if self.ctx.cancel_requested.is_set():
            raise GraspStop("canceled", f"canceled in {self.phase}")
        if svc.estop:
            raise GraspStop("failed", f"stopped: {svc.estop}")
        gone = self.vision_at_start - svc.alive["vision"]
        if gone:
            raise GraspStop("failed", f"the vision service is gone ({', '.join(sorted(gone))})")
        if not svc.alive["gripper"]:
            raise GraspStop("failed", "the gripper service is gone")
        gone = self.base_at_start - svc.alive["base"]
        if gone:
            raise GraspStop("failed", f"the base service is gone ({', '.join(sorted(gone))})")
        frozen = {"vision": svc.heartbeats.silent("vision", map(instance_of, self.vision_at_start)),
                  "gripper": svc.heartbeats.silent("gripper", map(instance_of, svc.alive["gripper"])),
                  # driving, the base is silent for the heartbeat timeout; under the arm it stands, and
                  # a longer silence (base_silent_s) is what stops the grasp
                  "base": svc.heartbeats.silent("base", map(instance_of, self.base_at_start | svc.alive["base"]),
                                                None if self.phase == "approach_base" else self.s.base_silent_s)}
        for name, silent in frozen.items():
            if silent:
                raise GraspStop("failed", f"the {name} service is frozen ({', '.join(silent)})")
        if svc.controlled_stop:
            raise GraspStop("failed", svc.controlled_stop)
        if self.tracking_required and self.phase == "execute":
            if self._lost:
                raise GraspStop("lost_target", self._lost)
            age = time.monotonic() - self._fresh_at
            if age > self.s.track_stale_s:
                raise GraspStop("lost_target", f"no fresh track update for {age:.2f} s (limit {self.s.track_stale_s:g} s)")

    async def wait(self, condition, timeout_s: float, what: str):
        """Watch every control period until ``condition()`` is truthy; its value."""
        deadline = time.monotonic() + timeout_s
        period = 1.0 / self.s.control_hz
        while True:
            self.watch()
            value = condition()
            if value:
                return value
            if time.monotonic() > deadline:
                raise GraspStop("failed", f"{what} did not happen within {timeout_s:g} s")
            await asyncio.sleep(period)

    async def move(self, q, scale: float, what: str, on_tick=None) -> None:
        """Stream to ``q`` (checked first) and wait until there; ``on_tick`` each period."""
        try:
            if not self.svc.moving:
                await self.svc.fresh_state()
            self.svc.start_move(q, scale, self.target.support if self.target is not None else None)
        except PlanRejected as exc:
            raise GraspStop("failed", f"{what}: {exc}") from None

        def arrived() -> bool:
            if on_tick is not None:
                on_tick()
            return not self.svc.moving
        await self.wait(arrived, self.s.move_timeout_s, what)
        if self.svc.streamer.halted and not self.svc.at(q):
            raise GraspStop("failed", f"{what}: the arm stopped short")

    # ----------------------------------------------------------------------------- tracking
    async def follow_track(self) -> None:
        async for update in self.svc.bus.subscribe(keys.TRACK, policy="latest"):
            if update.track_id != self.track_id:
                continue
            if update.lost:
                self._lost = f"the tracker lost {self.track_id}"
                continue
            if (update.point_base_m is None or update.extent_m is None or update.age_ms > 0.0
                    or update.confidence < self.s.min_track_confidence):
                continue  # a miss (the last estimate, aged) or a doubtful view: not fresh
            if self.updates and np.linalg.norm(np.subtract(update.point_base_m, self.updates[-1].point_base_m)) > self.s.max_track_jump_m:
                self._jumps += 1
                if self._jumps < 3:
                    continue  # a jump, once or twice: a partial view or a wrong match; three running: the object moved
            self._jumps = 0
            self._lost = ""
            self.updates.append(update)
            self.n_updates += 1
            self._fresh_at = time.monotonic()

    def estimate(self, last: int = 1) -> GraspGeometry:
        """The grasp from ``last`` fresh updates (their median): the most confident of the newest
        ``3 * last``, the newer first among equals (confidence in steps of 0.1). Close up, a dark
        object's depth thins out and its views lose confidence: the better views before count."""
        newest = list(self.updates)[-3 * last:]
        ranked = sorted(range(len(newest)), key=lambda i: (round(newest[i].confidence, 1), i), reverse=True)
        recent = [newest[i] for i in sorted(ranked[:last])]
        height = float(np.percentile([u.extent_m[2] for u in self.updates], 80))  # type: ignore[index]
        if len(recent) > 1:
            def median(values):
                values = [v for v in values if v is not None]
                return float(np.median(values)) if values else None
            point = tuple(np.median([u.point_base_m for u in recent], axis=0).tolist())
            extent = tuple(np.median([u.extent_m for u in recent], axis=0).tolist())
            recent = [recent[-1].model_copy(update={"point_base_m": point, "extent_m": extent, "top_z_m": median(u.top_z_m for u in recent)})]
        supports = [u.support_z_m for u in self.updates if u.support_z_m is not None]
        if supports:  # the surface does not rise: a close view's ring may lie on the object itself
            recent = [recent[-1].model_copy(update={"support_z_m": float(np.percentile(supports, 20))})]
        return grasp_geometry(recent[-1], height, self.s.open_margin_m)

    # ----------------------------------------------------------------------------- phases
    async def locate(self) -> None:
        goal, svc = self.goal, self.svc
        if goal.prompt is not None:
            frames = svc.bus.subscribe(keys.CAMERA_RGBD, camera="wrist", policy="latest")
            try:
                frame: RGBDFrame = await frames.recv(timeout_s=self.s.locate_timeout_s)
            except TimeoutError:
                raise GraspStop("lost_target", f"no wrist camera frame within {self.s.locate_timeout_s:g} s") from None
            finally:
                frames.close()
            ref = FrameRef(camera_id=frame.camera_id, sequence=frame.sequence, stamp_ns=frame.stamp_ns)
            request = SegmentationRequest(request_id=self.ctx.goal_id, frame_ref=ref, prompt=goal.prompt)
            try:
                result = await svc.bus.query(keys.SEGMENT, request)
            except (RemoteError, BusError) as exc:
                raise GraspStop("lost_target", f"vision could not segment the prompt: {exc}") from None
            if not result.masks:
                raise GraspStop("lost_target", "vision found nothing for the prompt")
            source = "text" if goal.prompt.text else "box" if goal.prompt.box else "draw" if goal.prompt.strokes else "click"
            await svc.bus.publish(keys.OPERATOR_PROMPT, OperatorPrompt(stamp_ns=svc.clock.now_ns(), prompt_id=self.ctx.goal_id, source=source,
                                                                        intent="confirm", prompt=goal.prompt, frame_ref=ref, profile=goal.profile))
        await self.wait(lambda: self.updates, self.s.locate_timeout_s, f"a fresh 3D point for track {self.track_id}")

    def solve(self, geometry: GraspGeometry, seed=None):
        """(pre-grasp q, [approach waypoints..., grasp q]) for ``geometry``; GraspStop if out of reach."""
        plan = plan_grasp(self.svc.ik, geometry, self.goal.approach, self.s.pregrasp_distance_m, self.s.approach_steps, seed)
        self.axis, self.pregrasp_distance_m, self.mode = plan.axis, plan.distance_m, plan.mode
        return plan.pregrasp, plan.line

    async def solve_or_approach(self):
        """``solve``; out of reach, the base brings the target into reach (``approach_base``:
        the base's Approach action on this track, as often as ``max_base_approaches``) and the
        grasp is solved again from views taken after the base stopped."""
        for attempt in range(self.s.max_base_approaches + 1):
            try:
                return self.solve(self.target)
            except GraspStop as stop:
                if (stop.outcome != "out_of_reach" or stop.standoff is None or not self.goal.allow_base_motion
                        or attempt == self.s.max_base_approaches or not self.svc.alive["base"]):
                    raise
                await self.approach_base(stop.standoff)
                await self.feedback("ik", "from views after the base stopped")
                self.target = self.estimate()
        raise AssertionError("unreachable")  # the loop returns or raises

    async def approach_base(self, stand) -> None:
        """Drive the base until the target is ``stand`` away (the standoff ``ik.standoff`` gave, in
        the arm's base frame), guided by the track; then wait for fresh views from there."""
        grasp = self.target.grasp_m
        standoff_m = math.hypot(grasp[0] - stand.x_m, grasp[1] - stand.y_m) + ROBOT.base.arm_mount_xyz_m[0]
        await self.feedback("approach_base", f"the target is out of reach: the base drives to {standoff_m:.2f} m from it")
        goal = NavigationGoal(mode="approach", track_id=self.track_id, standoff_m=standoff_m,
                              position_tolerance_m=0.02, yaw_tolerance_rad=0.05, max_speed_m_s=self.s.base_approach_speed_m_s,
                              requester="motion")
        client = ActionClient(self.svc.bus, keys.NAVIGATE, clock_ns=self.svc.clock.now_ns)
        try:
            handle = await client.send_goal(goal, goal_id=f"{self.ctx.goal_id}-base")
        except (GoalRejected, BusError) as exc:
            raise GraspStop("out_of_reach", f"the base did not take the approach: {exc}") from None
        result = asyncio.ensure_future(handle.result(timeout_s=self.s.base_approach_timeout_s))
        try:
            while not result.done():
                try:
                    self.watch()
                except GraspStop:
                    with contextlib.suppress(BusError, TimeoutError):
                        await handle.cancel("the grasp stopped")
                    raise
                await asyncio.sleep(1.0 / self.s.control_hz)
            try:
                outcome = result.result()
            except (GoalFailed, BusError, TimeoutError) as exc:
                raise GraspStop("out_of_reach", f"the base's approach ended without a result: {exc}") from None
        finally:
            result.cancel()
            handle.close()
        if outcome.outcome == "lost_target":
            raise GraspStop("lost_target", f"the base lost the target on the way: {outcome.reason}")
        if outcome.outcome == "canceled":  # by someone else: the operator's console, say
            raise GraspStop("failed", f"the base's approach was canceled: {outcome.reason}")
        if outcome.outcome != "succeeded":  # stopped short (blocked, out of time): it may be near enough; the views say
            log.info("grasp %s: the base's approach %s (%s); solving from where it stopped", self.ctx.goal_id, outcome.outcome, outcome.reason)
        # the points so far are in the arm's frame as it stood before the drive; the base reports
        # success only after standing still, so the views from here on are from where it stopped
        self.updates.clear()
        await self.wait(lambda: len(self.updates) >= self.s.settle_updates, self.s.locate_timeout_s,
                        "fresh views of the target after the base stopped")

    def precheck(self, pregrasp, line) -> None:
        support = (self.target.support,) if self.target is not None else ()
        try:
            check_motion(self.svc.current_q(), pregrasp, support, dt_s=1.0 / self.s.control_hz, speed_scale=self.scale)
            for a, b in zip([pregrasp, *line[:-1]], line):
                check_motion(a, b, support, dt_s=1.0 / self.s.control_hz, speed_scale=self.scale * self.s.approach_speed_scale)
        except PlanRejected as exc:
            raise GraspStop("failed", f"the pre-execution check rejected the plan: {exc}") from None

    @property
    def scale(self) -> float:
        return self.svc.speed_scale(self.goal.speed_scale)

    async def execute(self, pregrasp) -> None:
        """To the pre-grasp pose, the ruckig target moved on every fresh track update."""
        seen = self.n_updates
        target = [pregrasp]
        aimed = [self.target.grasp_m - self.axis * self.pregrasp_distance_m]

        def retarget() -> None:
            nonlocal seen
            if not self.tracking_required:
                return  # handed off: the pose the arm is heading for stands
            if np.linalg.norm(self.svc.tcp_m() - aimed[0]) < self.s.handoff_m:
                self.tracking_required = False  # the camera is too close from here on: the views so far are final
                log.info("grasp %s: tracking handed off %.0f mm before the pre-grasp pose", self.ctx.goal_id, 1000 * self.s.handoff_m)
                return
            if self.n_updates == seen:
                return
            seen = self.n_updates
            try:  # the pre-grasp pose only (one IK from the present target): the line is planned again at the pose
                self.target = self.estimate()
                pre = self.target.grasp_m - self.axis * self.pregrasp_distance_m
                if np.linalg.norm(pre - aimed[0]) < RETARGET_DEADBAND_M:
                    return  # the same target, give or take the views' jitter
                q = self.svc.ik.solve(pre, self.mode, self.target.closing_yaw_rad, seed=target[0], tolerance_m=WAYPOINT_TOL_M).q
            except (GraspStop, IKError) as exc:
                log.info("retarget skipped: %s", exc)
                return
            target[0], aimed[0] = q, pre
            self.svc.retarget(q)

        await self.move(pregrasp, self.scale, "reaching the pre-grasp pose", on_tick=retarget)
        if not self.svc.at(target[0]):
            await self.move(target[0], self.scale, "reaching the pre-grasp pose")

    async def run(self) -> GraspResult:
        svc = self.svc
        tracker = asyncio.create_task(self.follow_track(), name=f"track-{self.track_id}")
        gripper = asyncio.create_task(self.follow_gripper(), name="gripper-state")
        try:
            self.vision_at_start = set(svc.alive["vision"])
            self.base_at_start = set(svc.alive["base"])
            if not self.vision_at_start:
                raise GraspStop("failed", "no vision service is alive")
            if not svc.alive["gripper"]:
                raise GraspStop("failed", "no gripper service is alive")
            await self.feedback("locate", f"track {self.track_id}" if self.goal.track_id else "segmenting the prompt")
            await self.locate()
            await self.feedback("ik")
            self.target = self.estimate()
            pregrasp, line = await self.solve_or_approach()
            await self.feedback("plan", f"grasp at {np.round(self.target.grasp_m, 3).tolist()}, open to {self.target.open_width_m * 1000:.0f} mm")
            await self.feedback("precheck")
            self.precheck(pregrasp, line)
            self.grip("position", width_m=self.target.open_width_m)
            await self.feedback("execute", "tracking the target while reaching the pre-grasp pose")
            await self.execute(pregrasp)
            self.tracking_required = False
            await self.feedback("pregrasp", f"the final estimate from {self.s.settle_updates} of the newest views")
            self.target = self.estimate(self.s.settle_updates)
            pregrasp, line = self.solve(self.target, seed=svc.current_q())
            self.precheck(pregrasp, line)
            await self.move(pregrasp, self.scale, "the corrected pre-grasp pose")
            self.grip("position", width_m=self.target.open_width_m)
            await self.wait(lambda: self.gripper is not None and self.gripper.phase == "idle"
                            and self.gripper.width_m >= self.target.open_width_m - 0.004, self.s.grip_timeout_s, "opening the gripper")
            await self.feedback("approach", f"open to {self.target.open_width_m * 1000:.0f} mm, down {self.pregrasp_distance_m * 1000:.0f} mm")
            for q in line:
                await self.move(q, self.scale * self.s.approach_speed_scale, "the approach")
            await self.feedback("grasp", f"{self.goal.profile} profile")
            self.grip("grip", profile=self.goal.profile)
            await self.wait(lambda: self.gripper is not None and self.gripper.phase in ("closing", "contact", "holding"), 1.0,
                            "the gripper starting to close")
            held = await self.wait(lambda: self.gripper is not None and (self.gripper.holding or self.gripper.phase in ("idle", "fault"))
                                   and self.gripper, self.s.grip_timeout_s, "the grip")
            await self.feedback("verify")
            self.verify(held)
            await self.feedback("lift")
            lift = svc.tcp_m() + (0.0, 0.0, self.goal.lift_height_m)
            try:
                q_lift = svc.ik.solve(lift, "auto", self.target.closing_yaw_rad, seed=svc.current_q()).q
            except IKError as exc:
                raise GraspStop("failed", f"cannot lift: {exc}") from None
            self.target = None
            await self.move(q_lift, self.scale * self.s.approach_speed_scale, "the lift")
            await asyncio.sleep(self.s.settle_s)
            self.verify(self.gripper)
            await self.feedback("done", "held")
            return GraspResult(stamp_ns=svc.clock.now_ns(), outcome="succeeded", phase="done", held=True,
                               reason=clip("held at " + ", ".join(f"{k} {v:.1f} s" for k, v in self.phase_s.items())))
        except GraspStop as stop:
            if svc.moving:
                svc.halt(f"grasp {self.ctx.goal_id}: {stop.reason}")
            log.warning("grasp %s ended in %s: %s", self.ctx.goal_id, self.phase, stop.reason)
            standoff = None
            if stop.standoff is not None:
                from common.schemas.types import Pose2D

                standoff = Pose2D(x_m=stop.standoff.x_m, y_m=stop.standoff.y_m, yaw_rad=stop.standoff.yaw_rad)
            held = bool(self.gripper is not None and self.gripper.holding)
            return GraspResult(stamp_ns=svc.clock.now_ns(), outcome=stop.outcome, phase=self.phase, reason=clip(stop.reason),  # type: ignore[arg-type]
                               held=held, standoff=standoff)
        finally:
            tracker.cancel()
            gripper.cancel()

    def verify(self, state: GripperState | None) -> None:
        g = ROBOT.gripper
        if state is None or not state.holding:
            phase = state.phase if state is not None else "no state"
            raise GraspStop("failed", f"the gripper is not holding ({phase}{', faults ' + ', '.join(state.faults) if state and state.faults else ''})")
        if state.width_m <= g.min_width_m + self.s.min_held_width_m:
            raise GraspStop("failed", f"the fingers closed to {state.width_m * 1000:.0f} mm: nothing between them")

    # ----------------------------------------------------------------------------- gripper
    def grip(self, mode: str, **fields) -> None:
        self._grips += 1  # ids are unique per sender: a second open in one goal is a new command
        self.svc.gripper_command.put(GripperCommand(stamp_ns=self.svc.clock.now_ns(), command_id=f"{self.ctx.goal_id}-{mode}-{self._grips}",
                                                    mode=mode, source="motion", **fields))
        self.gripper = None  # the verdict comes from states after the command

    async def follow_gripper(self) -> None:
        async for state in self.svc.bus.subscribe(keys.GRIPPER_STATE, policy="latest"):
            self.gripper = state
