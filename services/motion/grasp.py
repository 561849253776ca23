"""The grasp action, the paper's Algorithm 1: from an object pointed out to the object held.

Phases (each reported as ``GraspFeedback``, with how far the TCP is from the target):

* ``locate``: a goal with a ``prompt`` is segmented on the newest wrist frame (``vision/segment``,
  so a prompt that matches nothing fails at once with vision's reason) and confirmed
  (``operator/prompt``, intent ``confirm``, the goal id as the prompt id): vision tracks it as
  track ``<goal id>``. A goal with a ``track_id`` uses that track. Either way the first fresh
  ``vision/track`` update with a 3D point locates the target. Seen cut by the image's border,
  or with the table beside it (the fingers' room) out of view, the camera is turned to it and
  its views start over (``look_at_target``): the grasp is planned from a view of all of it.
* ``ik``: the grasp pose from what the track says (``grasp_geometry``), solved with placo, and
  a straight approach line to it (``plan_grasp``). The goal's ``auto`` approach means top-down,
  else ``oblique`` (tilted 30 degrees outwards: it reaches a few centimetres farther, over a
  table's edge that stops the base): from the side, a table-top object is lost by the wrist
  camera on the way, and the fingers sweep the table (``front`` stays available when a goal
  asks for it).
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
  for the camera: the estimate is final), watching the tool force the joint torques give beyond
  gravity and inertia (``contact.py``): a contact on the way down (a finger on the object, the
  table) holds the arm where it is measured, so the servos stop pressing; the setpoints through,
  the arm settles at rest, still capped and watched, before the fingers close. ``grasp``: ``grip``
  with the goal's force profile. ``verify``: the gripper reports ``holding`` with the fingers
  apart (not closed on nothing). ``lift``: straight up ``lift_height_m`` with the hand as it
  grasped, as high as the arm reaches so (the object off the table), the rest as it reaches (never
  turning the hand while the object still stands), and the hold verified again.

Retry: a miss (an empty grip, a slip in the lift, a contact on the way down, the track lost or
stale while reaching, the final estimate out of reach) ends the attempt, not the goal: the
gripper opens, the arm goes straight up and back to the pose it first looked from, the remembered
track is waited for afresh (else, for a click, box or drawing, a click where the track last
placed the target; else the prompt is segmented again), and the next attempt starts at ``ik``,
up to ``max_attempts``. The result lists how each attempt ended.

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
from collections.abc import Awaitable, Callable, Mapping
from typing import TYPE_CHECKING, Any, Literal, Protocol, TypeVar

import numpy as np

from common.bus import keys
from common.bus.action import ActionClient, GoalFailed
from common.bus.errors import BusError, GoalRejected, RemoteError
from common.robot import ROBOT
from common.robot.description import LOOK_FAR_RAD, LOOK_NEAR_RAD
from common.robot.kinematics import T_base_arm, fk
from common.runtime.liveness import HeartbeatWatch, instance_of
from common.schemas import (
    GraspAttempt,
    GraspFeedback,
    GraspGoal,
    GraspOutcome,
    GraspResult,
    GripperCommand,
    GripperState,
    JointState,
    NavigationGoal,
    OperatorPrompt,
    PromptPoint,
    RGBDFrame,
    SegmentationPrompt,
    SegmentationRequest,
    TrackUpdate,
)
from common.schemas.camera import FrameRef
from common.schemas.grasp import GraspPhase
from common.schemas.types import BORDER_PX, Pose2D, clip
from services.motion.check import Box, PlanRejected, check_motion
from services.motion.config import MotionSettings
from services.motion.contact import ContactSensor, ContactWatch
from services.motion.grasp_plan import WAYPOINT_TOL_M, GraspGeometry, GraspStop, gaze, oblique_grasp, plan_grasp
from services.motion.ik import OBLIQUE_TILT_RAD, Approach, ArmIK, IKError, Standoff
from services.motion.track_filter import TrackFilter

if TYPE_CHECKING:
    from common.bus import Bus
    from common.bus.action import GoalContext

log = logging.getLogger("mobigrasp.motion.grasp")

COMPLIANT_FACTOR = 2.0  # the approach's torque caps allow this many times the contact threshold at the tool
REACQUIRE_S = 3.0  # after the base turned to a target, its track has this long to be seen again before the prompt is looked for again
APPROACH_YAW_TOL_RAD = 0.25
"""The base's approach ends this near the line facing the target: the arm's yaw makes up the rest,
and a base a few centimetres from a table may not turn in place (its corners sweep the table: the
collision monitor stops the turn, and a 0.05 rad tolerance spent the goal's time there)."""
ELSEWHERE_M = 0.4  # a text prompt looked for again whose match is this far from the track's estimate found another object
LOOK_AGAIN_M = 0.15  # a text prompt looked for again picks the match this near the track's estimate over vision's first
TRACKED_S = 0.5  # a clicked target with a fresh view this recent is followed by the tracker, not looked for by its looks
APPEARANCE_M = 0.25  # a clicked target looked for again by its looks is only the match this near where the track places it
REFIND_M = 0.03  # a target looked for where it was last seen is what is found there within this of that point
MAX_EDGE_LOOKS = 3  # a search turns to at most this many of the matches it saw cut by the border
GAZE_PERIOD_S = 0.5  # while the base drives up to the target, the look is corrected this often
GAZE_DEADBAND_RAD = 0.05  # and only by more than this
FACE_PAN_RAD = 0.35  # a target found with the arm turned more than this: the base turns to face it first
MAX_BEARING_RAD = 1.5  # the most a base approach keeps the target off its nose (where the arm looks)
TILT_INSTEAD_M = 0.12  # out of the top-down reach by less than this drive: the grasp tilts instead, where that reaches
BASE_PROGRESS = 0.8  # a base approach that leaves the target more than this share of the last distance to go made no headway
ONSET_M = 0.01
"""Contact sensing starts once the tool is this far down the approach line (the pre-grasp pose is
6-12 cm above the grasp), measured or commanded: a finger that lands on something within the first
centimetre holds the measured tool there while its setpoint goes on down (a cup pushed under a
finger was pressed 12 N, unsensed, for 7 s, then crushed)."""
REST_RAD_S = 0.05  # the arm is at rest below this joint speed (the reference for contact sensing)
MOVING_M_S = 0.01  # a target whose newest views move faster than this is moving (their jitter at rest: 2-4 mm/s)
STILL_WINDOW_S = 0.6  # ... over this much of them
UNSEEN_MOVING_S = 0.5  # a moving target with no fresh view for this long, waited for at the pre-grasp pose, is looked for again
LIFT_SHARES = (1.0, 0.8, 0.6, 0.5, 0.4, 0.3, 0.2)  # the lift straight up with the hand as it grasped, as a share of the goal's height, tried in turn
SLOW_ABOVE_TOP_M = 0.01  # the fragile profile's approach slows where the waypoint puts the finger tips this far above the object's top, or lower
SLOW_BEFORE_MEET_M = 0.02  # an approach whose plan says the hand may meet something slows this far before the place
CLOSE_ON_CONTACT_M = 0.01  # a contact this near the grasp pose (and under half the tips' depth below the top): closed there, not retried
REST_WAIT_S = 2.0  # how long the approach waits for rest, before its reference and before the fingers close, before it goes on anyway
RETARGET_DEADBAND_M = 0.003  # a track update moving the pre-grasp point less than this leaves the target
FAILED, LOST, OUT_OF_REACH = GraspOutcome.FAILED, GraspOutcome.LOST_TARGET, GraspOutcome.OUT_OF_REACH
T = TypeVar("T")


def straight_lift(ik: ArmIK, tcp_m, mode: Approach, closing_yaw_rad: float, seed, height_m: float,
                  tilt_rad: float = OBLIQUE_TILT_RAD) -> list[tuple[np.ndarray, float]]:
    """The lift's waypoints, (joint positions, height above the TCP): straight up with the hand as
    it grasped (``mode``, ``closing_yaw_rad``, ``tilt_rad`` for ``oblique``), ``height_m`` or as high as the arm reaches so
    (``LIFT_SHARES``, down to a fifth: the object off its support); from there, short of
    ``height_m``, on up to it as the arm reaches (top-down, else front), or not if it cannot.
    ``IKError`` if it cannot go straight up even a fifth of the way. The hand never turns while
    the object still stands on its support: that wedges it there (a can pressed into the table at
    58 N and crushed, in a traced run, when the lift turned to a front approach from the start)."""
    tcp = np.asarray(tcp_m, dtype=float)
    why = ""
    for share in LIFT_SHARES:
        try:
            q = ik.solve(tcp + (0.0, 0.0, share * height_m), mode, closing_yaw_rad, seed=seed, tilt_rad=tilt_rad).q
        except IKError as exc:
            why = str(exc)
            continue
        if share == 1.0:
            return [(q, height_m)]
        try:  # off the support: the rest as the arm reaches
            return [(q, share * height_m), (ik.solve(tcp + (0.0, 0.0, height_m), "auto", closing_yaw_rad, seed=q).q, height_m)]
        except IKError:
            return [(q, share * height_m)]
    raise IKError(why)


class Arm(Protocol):
    """What a grasp needs of the arm: the motion service's streamer and joint state (the service
    is the one implementation; a test may pass another)."""

    ik: ArmIK
    contact: ContactSensor
    state: JointState | None
    """The newest measured joint state (efforts for contact sensing)."""
    controlled_stop: str
    """Why the arm stopped on its own (stale joint state, a stalled loop); empty while it did not."""

    @property
    def estop(self) -> str | None:
        """Why the safety layer stops the arm now; None while it may move."""

    @property
    def moving(self) -> bool: ...

    @property
    def halted(self) -> bool:
        """The last move was stopped (halted) rather than finished."""

    def current_q(self) -> np.ndarray: ...

    def tcp_m(self) -> np.ndarray: ...

    def at(self, q: Any) -> bool: ...

    def speed_scale(self, wanted: float) -> float: ...

    async def fresh_state(self) -> None: ...

    def computing(self) -> contextlib.AbstractContextManager[None]:
        """Around the grasp's own long computations on the control loop's thread (IK, the
        pre-execution check): not a stall of the process."""

    def start_move(self, q: Any, scale: float, support: Box | None = None) -> None:
        """Check the motion to ``q`` (``PlanRejected``) and start streaming to it."""

    def retarget(self, q: Any) -> None:
        """Move the streaming target to ``q`` without a stop."""

    def halt(self, why: str) -> None: ...

    def limit_effort(self, limits: tuple[float, ...] | None) -> None:
        """Cap each joint's torque for the setpoints from now on (a compliant move); None: the servos' own limits."""

    def hold_measured(self, why: str) -> None:
        """Stop at once where the arm is measured to be (the servos stop pushing: a contact)."""


class _CloseHere(Exception):
    """A contact at the bottom of the approach: the fingers are around the object; close there."""


def closes_at_contact(aim: GraspGeometry, above_m: float) -> bool:
    """Whether a contact ``above_m`` above the grasp pose ``aim`` is the fingers around the object
    (closed there) rather than one landing on it or beside it (retried): within
    ``CLOSE_ON_CONTACT_M`` of the pose, and under half the tips' way down the object's side (a
    finger on its top is as far above the pose as the tips go below the top)."""
    depth = aim.top_z_m - (float(aim.grasp_m[2]) - ROBOT.gripper.finger_length_m / 2)  # the tips below the object's top at the grasp pose
    return above_m < min(CLOSE_ON_CONTACT_M, depth / 2)


def at_view_edge(update: TrackUpdate) -> str | None:
    """Why a view of the target is not one to plan from (its box cut by the image's border, or
    its finger room ending at the image's edge: ``clear_by_view``), or None."""
    k = ROBOT.camera.color
    box = update.box
    if box is not None and box.at_border(k.width_px, k.height_px):
        return "seen cut by the image's border"
    if update.clear_by_view is not None and any(update.clear_by_view):
        return "the table beside it out of view"
    return None


def interior_click(mask: np.ndarray) -> SegmentationPrompt:
    """A click on ``mask``: its pixel nearest the mask's centroid (on it, even where the outline is not convex)."""
    ys, xs = np.nonzero(mask)
    i = int(np.argmin((xs - xs.mean()) ** 2 + (ys - ys.mean()) ** 2))
    return SegmentationPrompt(points=(PromptPoint(x_px=float(xs[i]), y_px=float(ys[i])),))


def _mask_point(frame: RGBDFrame, mask: np.ndarray) -> np.ndarray:
    """The middle of ``mask`` in the arm's base frame: its pixels' centroid at their median depth,
    through the frame's intrinsics and its capture joint state (NaN without depth or joint state)."""
    z = frame.depth[mask].astype(float) * frame.depth_scale_m
    z = z[z > 0.0]
    if frame.joint_state is None or z.size == 0:
        return np.full(3, np.nan)
    ys, xs = np.nonzero(mask)
    k, depth = frame.intrinsics, float(np.median(z))
    camera = np.array([(xs.mean() - k.cx_px) / k.fx_px * depth, (ys.mean() - k.cy_px) / k.fy_px * depth, depth, 1.0])
    return (fk(frame.joint_state.position, "camera") @ camera)[:3]


class GraspRun:
    """One grasp goal on ``arm``: its phases, its watchdogs (the goal's cancel, the safety layer,
    the arm's own stops, the services it needs alive and beating), its result."""

    def __init__(self, arm: Arm, ctx: GoalContext[GraspGoal, GraspFeedback], *, bus: Bus, now_ns: Callable[[], int], settings: MotionSettings,
                 alive: Mapping[str, set[str]], heartbeats: HeartbeatWatch, send_gripper: Callable[[GripperCommand], None]) -> None:
        self.arm, self.ctx, self.goal = arm, ctx, ctx.goal
        self.bus, self.now_ns, self.s = bus, now_ns, settings
        self.alive, self.heartbeats, self.send_gripper = alive, heartbeats, send_gripper
        self.phase: GraspPhase = "locate"
        self._grips = 0
        self.track_id = self.goal.track_id or ctx.goal_id
        self.track = TrackFilter(self.track_id, settings.min_track_confidence, settings.max_track_jump_m)
        self.tracking_required = True
        self.target: GraspGeometry | None = None
        self.mode: Approach = "top"
        """The approach the present plan takes (``plan_grasp``'s: top or oblique for ``auto``)."""
        self.gripper: GripperState | None = None
        self.vision_at_start: set[str] = set()
        self.base_at_start: set[str] = set()
        """The base processes alive when the goal started: the platform under the arm (its
        odometry places the track), watched in every phase, not only while it drives."""
        self.look_q: np.ndarray | None = None
        self._gazed_at = -math.inf
        """When ``keep_in_view`` last corrected the look (monotonic, s)."""
        self._looks: str | None = None
        """The newest segmentation's best mask as vision described it (``_segmented``)."""
        self.appearance: str | None = None
        """What a clicked (boxed, drawn) target looks like, as vision described its mask when the goal
        began (``SegmentMask.looks``): it is looked for again by it where the track places it."""
        self.base_moved = False
        """A navigation goal was sent: a click, box or drawing from before no longer points where it did."""
        self.touched: list[float] = []
        """The closing directions (yaw, ``base_link``) whose fingers met something on the way down:
        the next attempts close another way (``grasp_plan.fit_fingers``); emptied when the base moves."""
        self.swept: list[float] = []
        """And those whose tilted fingers would sweep through something on the way down, as the
        depth shows it (``grasp_plan.approach_sweep``): passed over by the plans from then on, so
        that the estimates on the way close the way planned; emptied when the base moves."""
        self.planned: GraspGeometry | None = None
        """The grasp the newest plan is for (``solve``: the closing it took, raised for ``oblique``)."""
        self.sweep_note = ""
        """What the newest plan's sweep check said (``grasp_plan.approach_sweep``), for the plan's feedback."""
        self.meets_up_m = 0.0
        """How far up the approach line from the grasp pose the newest plan says the hand may meet
        something (a neighbour no closing clears: ``approach_sweep``, ``palm_depth``); 0: nothing."""
        self.tilt_rad = OBLIQUE_TILT_RAD
        """The present plan's tilt, for an ``oblique`` one (``grasp_plan.plan_grasp``)."""
        self.t_phase = time.monotonic()
        self.phase_s: dict[str, float] = {}

    # ----------------------------------------------------------------------------- plumbing
    async def feedback(self, phase: GraspPhase, detail: str = "") -> None:
        now = time.monotonic()
        self.phase_s[self.phase] = self.phase_s.get(self.phase, 0.0) + now - self.t_phase
        self.phase, self.t_phase = phase, now
        distance = None
        if self.target is not None:
            distance = float(np.linalg.norm(self.arm.tcp_m() - self.target.grasp_m))
        log.info("grasp %s: %s %s", self.ctx.goal_id, phase, detail)
        await self.ctx.feedback(GraspFeedback(stamp_ns=self.now_ns(), phase=phase, detail=clip(detail),
                                              target_base_m=tuple(self.target.grasp_m.tolist()) if self.target is not None else None,
                                              distance_to_target_m=distance))

    def watch(self) -> None:
        """Raise ``GraspStop`` if the goal must end now (see the module's Safety)."""
        alive, beats = self.alive, self.heartbeats
        if self.ctx.cancel_requested.is_set():
            raise GraspStop(GraspOutcome.CANCELED, f"canceled in {self.phase}")
        if self.arm.estop:
            raise GraspStop(FAILED, f"stopped: {self.arm.estop}")
        gone = self.vision_at_start - alive["vision"]
        if gone:
            raise GraspStop(FAILED, f"the vision service is gone ({', '.join(sorted(gone))})")
        if not alive["gripper"]:
            raise GraspStop(FAILED, "the gripper service is gone")
        gone = self.base_at_start - alive["base"]
        if gone:
            raise GraspStop(FAILED, f"the base service is gone ({', '.join(sorted(gone))})")
        frozen = {"vision": beats.silent("vision", map(instance_of, self.vision_at_start)),
                  "gripper": beats.silent("gripper", map(instance_of, alive["gripper"])),
                  # driving, the base is silent for the heartbeat timeout; under the arm it stands, and
                  # a longer silence (base_silent_s) is what stops the grasp
                  "base": beats.silent("base", map(instance_of, self.base_at_start | alive["base"]),
                                       None if self.phase == "approach_base" else self.s.base_silent_s)}
        for name, silent in frozen.items():
            if silent:
                raise GraspStop(FAILED, f"the {name} service is frozen ({', '.join(silent)})")
        if self.arm.controlled_stop:
            raise GraspStop(FAILED, self.arm.controlled_stop)
        if self.tracking_required and self.phase == "execute":
            if self.track.lost:
                raise GraspStop(LOST, self.track.lost, retry=True)
            age = time.monotonic() - self.track.fresh_at
            if age > self.s.track_stale_s:
                raise GraspStop(LOST, f"no fresh track update for {age:.2f} s (limit {self.s.track_stale_s:g} s)", retry=True)

    async def wait(self, condition: Callable[[], T | None], timeout_s: float, what: str, retry: bool = False) -> T:
        """Watch every control period until ``condition()`` is truthy; its value. Not within
        ``timeout_s``: the attempt ends (``retry``: a miss another attempt may overcome)."""
        deadline = time.monotonic() + timeout_s
        period = 1.0 / self.s.control_hz
        while True:
            self.watch()
            value = condition()
            if value:
                return value
            if time.monotonic() > deadline:
                raise GraspStop(FAILED, f"{what} did not happen within {timeout_s:g} s (track {self.track_id}: {self.track.describe()})",
                                retry=retry)
            await asyncio.sleep(period)

    async def move(self, q: np.ndarray, scale: float, what: str, on_tick: Callable[[], None] | None = None) -> None:
        """Stream to ``q`` (checked first) and wait until there; ``on_tick`` each period."""
        try:
            if not self.arm.moving:
                await self.arm.fresh_state()
            self.arm.start_move(q, scale, self.target.support if self.target is not None else None)
        except PlanRejected as exc:
            raise GraspStop(FAILED, f"{what}: {exc}") from None

        def arrived() -> bool:
            if on_tick is not None:
                on_tick()
            return not self.arm.moving
        await self.wait(arrived, self.s.move_timeout_s, what)
        if self.arm.halted and not self.arm.at(q):
            raise GraspStop(FAILED, f"{what}: the arm stopped short")

    # ----------------------------------------------------------------------------- tracking
    async def follow_track(self) -> None:
        async for update in self.bus.subscribe(keys.TRACK, policy="latest"):
            self.track.offer(update, time.monotonic())

    def estimate(self, last: int = 1) -> GraspGeometry:
        """The grasp from the track's ``last`` best newest views (``TrackFilter.estimate``); with
        no fresh view since the track was last cleared, the attempt ends (lost, to retry)."""
        try:
            return self.track.estimate(self.s.open_margin_m, last, (*self.touched, *self.swept))
        except ValueError as exc:
            raise GraspStop(LOST, str(exc), retry=True) from None

    # ----------------------------------------------------------------------------- phases
    async def locate(self) -> None:
        """The target tracked: the prompt segmented on the newest wrist frame and confirmed (a
        text prompt that matches nothing there is searched for: ``search``), or the goal's track."""
        goal = self.goal
        if goal.prompt is not None:
            found = await self.segment_prompt()
            if not isinstance(found, str) and not goal.prompt.text and self.appearance is None:
                self.appearance = self._looks
            if isinstance(found, str):
                if not goal.prompt.text or not self.s.search:
                    raise GraspStop(LOST, found)
                found = await self.search(found)
            await self.confirm(found)
        await self.wait(lambda: len(self.track.updates) > 0, self.s.locate_timeout_s, f"a fresh 3D point for track {self.track_id}")
        if (why := at_view_edge(self.track.updates[-1])) is not None:
            await self.look_at_target(why)
        pan = float(self.arm.current_q()[0])
        if abs(pan) > FACE_PAN_RAD and self.goal.allow_base_motion and self.alive["base"] and not self.reaches():
            await self.face_target(pan)

    def reaches(self) -> bool:
        """Whether the grasp solves from where the base stands (top-down, else tilted), on the
        views so far: a target to the side but in reach needs no turn of the base (one standing
        at a table often cannot turn in place). The plan it leaves is redone by ``attempt``."""
        try:
            target = self.estimate()
            try:
                self.solve(target)
            except GraspStop as stop:
                if stop.outcome != OUT_OF_REACH:
                    raise
                self.solve_tilted(target, stop)
        except GraspStop:
            return False
        return True

    async def look_at_target(self, why: str) -> None:
        """Seen at the edge of the view (``at_view_edge``): the camera is turned to the target
        (``gaze`` at its estimate) and its views start over from there, so that the grasp is
        planned from a view that shows all of it and the table beside it. A retry looks from here."""
        latest = self.track.updates[-1]
        assert latest.point_base_m is not None
        q = gaze(self.arm.current_q(), latest.point_base_m, pan=True)
        log.info("grasp %s: %s: the camera turns to it", self.ctx.goal_id, why)
        await self.feedback("locate", f"{why}: looking at it")
        await self.move(q, self.scale, "the camera turned to the target")
        self.look_q = q
        await self.seen_again("the camera turned to it", REACQUIRE_S)

    async def seen_again(self, after: str, timeout_s: float, search: bool = False) -> None:
        """The track's views started over after the camera or the base moved: ``settle_updates``
        fresh ones within ``timeout_s``; else the prompt segmented again from here (a text
        prompt), else with ``search`` looked for all round, else ``GraspStop``."""
        self.track.clear()
        try:
            await self.wait(lambda: len(self.track.updates) >= self.s.settle_updates, timeout_s, f"the track seen again after {after}")
            return
        except GraspStop as stop:
            if stop.outcome != GraspOutcome.FAILED or "seen again" not in stop.reason:
                raise
        # a crawler's turn slips (the odometry that carried the track is off by degrees): the
        # prompt is segmented again on the view from here, and the track starts over from it
        if not await self.look_again():
            if not search:
                raise GraspStop(LOST, f"the target was not seen again after {after}")
            self.track.clear()  # the turn was off: look around again from here (the base does not turn to it twice)
            await self.confirm(await self.search(f"not in view after {after}"))
        await self.wait(lambda: len(self.track.updates) >= self.s.settle_updates, self.s.locate_timeout_s,
                        f"fresh views of the target after {after}")

    async def face_target(self, pan: float) -> None:
        """Found with the arm turned ``pan`` to the side, out of reach: the base turns that way (the track is
        carried by its odometry meanwhile), the arm turns back to straight ahead, and the target
        is seen again there, so that a drive to it keeps it in view."""
        await self.turn_base(pan, f"found {math.degrees(pan):.0f} deg to the side")
        ahead = self.arm.current_q()
        ahead[0] = 0.0
        if self.track.latest is not None and self.track.latest.point_base_m is not None:
            ahead = gaze(ahead, self.track.latest.point_base_m)  # carried through the turn: mid-view, not at its edge
        await self.move(ahead, self.scale, "straight ahead again")
        self.look_q = ahead
        await self.seen_again("the base turned to it", REACQUIRE_S, search=True)  # carried through the turn by the base's odometry

    async def look_again(self) -> bool:
        """A text prompt segmented again on a fresh view from here, and the track started over
        from it (after a turn or a drive, the track's carried estimate may be off): of the
        matches, the one nearest the track's estimate where that is within ``LOOK_AGAIN_M``
        (confirmed by a click inside it), else vision's first unless that is ``ELSEWHERE_M`` or
        more from it (another object the words fit: the track goes on as it is). A clicked (boxed, drawn) target
        is looked for by its looks (``appearance``), and only the match within ``APPEARANCE_M``
        of the track's estimate is taken (another object of its colour is not it). Whether it
        was found (not found, or nothing to look for it by, leaves the track as it is)."""
        prompt = self.goal.prompt
        words = prompt.text or self.appearance if prompt is not None else None
        if prompt is None or not words:
            return False
        by_looks = not prompt.text
        await asyncio.sleep(self.s.search_settle_s)
        latest = self.track.latest
        if by_looks and (latest is None or latest.point_base_m is None or time.monotonic() - self.track.fresh_at < TRACKED_S):
            return False  # nowhere to look, or the tracker follows it still: its track is surer than its colour
        if latest is None or latest.point_base_m is None:
            found = await self.segment_prompt()
            if isinstance(found, str):
                log.info("grasp %s: looking again: %s", self.ctx.goal_id, found)
                return False
            self.track.clear()
            await self.confirm(found)
            return True
        # the match nearest where the track placed it: two objects the words fit ("the yellow
        # cube" beside a yellow block seen in part) are told apart by where the target was
        if by_looks:
            await self.feedback("locate", f"looking for the clicked target by its looks ({words}) where the track places it")
        segmented = await self._segmented(SegmentationPrompt(text=words) if by_looks else None, multimask=True)
        if isinstance(segmented, str):
            log.info("grasp %s: looking again: %s", self.ctx.goal_id, segmented)
            return False
        frame, masks = segmented
        offs = [float(np.linalg.norm(_mask_point(frame, m.mask) - np.asarray(latest.point_base_m))) for m in masks]
        near = min(range(len(masks)), key=lambda i: offs[i] if math.isfinite(offs[i]) else math.inf)
        if by_looks:
            if not offs[near] <= APPEARANCE_M:
                log.info("grasp %s: looking again by its looks: no match within %.0f mm of where the track places it (nearest %s)", self.ctx.goal_id,
                         APPEARANCE_M * 1000, f"{offs[near] * 1000:.0f} mm" if math.isfinite(offs[near]) else "at no depth")
                return False
            log.info("grasp %s: found again by its looks, %.0f mm from where the track placed it", self.ctx.goal_id, offs[near] * 1000)
            self.track.clear()
            await self.confirm(frame.ref(), interior_click(masks[near].mask))
            return True
        if not offs[near] <= LOOK_AGAIN_M:
            near = 0
            if not offs[0] <= ELSEWHERE_M:  # another object the words fit, across the room: not what the track followed
                log.info("grasp %s: looking again: vision's match is %s from where the track places it (limit %.0f mm): the track goes "
                         "on as it is", self.ctx.goal_id, f"{offs[0] * 1000:.0f} mm" if math.isfinite(offs[0]) else "at no depth",
                         ELSEWHERE_M * 1000)
                return False
        self.track.clear()
        if near == 0:
            await self.confirm(frame.ref())
            return True
        log.info("grasp %s: looking again: the match %.0f mm from where the track placed it, not the first (%s)", self.ctx.goal_id,
                 offs[near] * 1000, f"{offs[0] * 1000:.0f} mm" if math.isfinite(offs[0]) else "at no depth")
        await self.confirm(frame.ref(), interior_click(masks[near].mask))
        return True

    async def confirm(self, ref: FrameRef, prompt: SegmentationPrompt | None = None) -> None:
        """The goal's prompt (or ``prompt``) confirmed on frame ``ref``: vision tracks it (again) as this goal's track."""
        prompt = prompt or self.goal.prompt
        assert prompt is not None
        source = self._prompt_kind(prompt)
        await self.bus.publish(keys.OPERATOR_PROMPT, OperatorPrompt(stamp_ns=self.now_ns(), prompt_id=self.ctx.goal_id, source=source,
                                                                    intent="confirm", prompt=prompt, frame_ref=ref, profile=self.goal.profile))

    def _prompt_kind(self, prompt: SegmentationPrompt | None = None) -> Literal["text", "box", "draw", "click"]:
        prompt = prompt or self.goal.prompt
        assert prompt is not None
        return "text" if prompt.text else "box" if prompt.box else "draw" if prompt.strokes else "click"

    async def segment_prompt(self, prompt: SegmentationPrompt | None = None) -> FrameRef | str:
        """The goal's prompt (or ``prompt``) segmented on the newest wrist frame: that frame, or why nothing was found."""
        found = await self._segment(prompt)
        return found if isinstance(found, str) else found[0]

    async def _segment(self, prompt: SegmentationPrompt | None = None, where: bool = False) -> tuple[FrameRef, np.ndarray | None] | str:
        """``segment_prompt``'s frame and, if the best mask touches the image's border (cut off
        there: the corner of a table looks like a small object; a search looks on for one seen
        whole), where it is (the arm's base frame, from the frame's depth inside the mask; NaN
        where the depth has none); None if it is whole (``where``: where it is, whole or not). Or
        why nothing was found."""
        found = await self._segmented(prompt)
        if isinstance(found, str):
            return found
        frame, masks = found
        best, (h, w) = masks[0], frame.depth.shape
        box = best.box
        if not where and not box.at_border(w, h):
            return frame.ref(), None
        return frame.ref(), _mask_point(frame, best.mask)

    async def _segmented(self, prompt: SegmentationPrompt | None = None, multimask: bool = False) -> tuple[RGBDFrame, list[Any]] | str:
        """The goal's prompt (or ``prompt``) segmented by vision on the newest wrist frame: the
        frame and its masks, best first (``multimask``: every candidate); or why nothing was found."""
        prompt = prompt or self.goal.prompt
        assert prompt is not None
        frames = self.bus.subscribe(keys.CAMERA_RGBD, camera="wrist", policy="latest")
        try:
            frame: RGBDFrame = await frames.recv(timeout_s=self.s.locate_timeout_s)
        except TimeoutError:
            raise GraspStop(LOST, f"no wrist camera frame within {self.s.locate_timeout_s:g} s") from None
        finally:
            frames.close()
        request = SegmentationRequest(request_id=self.ctx.goal_id, frame_ref=frame.ref(), prompt=prompt, multimask=multimask)
        try:
            result = await self.bus.query(keys.SEGMENT, request)
        except (RemoteError, BusError) as exc:
            return f"vision could not segment the prompt: {exc}"
        if not result.masks:
            return "vision found nothing for the prompt"
        self._looks = result.masks[0].looks
        return frame, list(result.masks)

    def search_poses(self) -> list[np.ndarray]:
        """Where the wrist camera looks for a target not in view: the far look pose straight
        ahead, then the near and far ones turned to each side (``search_pan_rad``)."""
        near, far = np.array(LOOK_NEAR_RAD), np.array(LOOK_FAR_RAD)
        poses = [far]
        for pan in self.s.search_pan_rad:
            for side in (1.0, -1.0):
                for pose in (near, far):
                    q = pose.copy()
                    q[0] = side * pan
                    poses.append(q)
        return poses

    async def search(self, why: str) -> FrameRef:
        """Look for the prompt from each search pose (the operator sees each look: the feedback
        says which, the overlay shows the view); with base motion allowed, the base turns in place
        by ``search_turn_rad`` and the looks are made again, up to a full turn. A match cut by the
        image's border does not end the search (a table's corner passes for "the orange cube"):
        the looks go on for one seen whole, and only if none is, the camera is turned to the cut
        ones (``gaze`` at their depth) and one is taken if it is seen whole from there, before the
        base turns for the next round. The frame it was found on, or ``GraspStop``
        (``lost_target``) with where it looked."""
        poses = self.search_poses()
        turns = max(0, round(2 * math.pi / self.s.search_turn_rad) - 1) if self.goal.allow_base_motion and self.alive["base"] else 0
        looked = 0
        for turn in range(turns + 1):
            if turn:
                await self.turn_base(self.s.search_turn_rad, f"not found in {looked} looks")
            cut: list[tuple[np.ndarray, int, np.ndarray]] = []  # matches cut by the image's border: looked at whole before taken
            for i, q in enumerate(poses):
                looked += 1
                await self.feedback("locate", f"searching for the prompt: look {i + 1} of {len(poses)}"
                                              + (f", the base turned {turn} x {math.degrees(self.s.search_turn_rad):.0f} deg" if turn else ""))
                await self.move(q, self.scale, "a search pose")
                await asyncio.sleep(self.s.search_settle_s)  # a frame from here, not from on the way
                found = await self._segment()
                if isinstance(found, str):
                    continue
                ref, at_edge = found
                if at_edge is not None:
                    log.info("grasp %s: look %d: a match cut by the image's border; looking on for one seen whole", self.ctx.goal_id, looked)
                    if np.isfinite(at_edge).all():
                        cut.append((q, looked, at_edge))
                    continue
                log.info("grasp %s: found on look %d (q %s)", self.ctx.goal_id, looked, np.round(q, 2).tolist())
                self.look_q = q  # a retry looks again from where it was found
                return ref
            for q, at, point in cut[:MAX_EDGE_LOOKS]:  # only seen at the edge of a view from here: looked at, it must be seen whole
                look = gaze(q, point, pan=True)
                await self.feedback("locate", f"searching for the prompt: looking at the match at the edge of look {at}")
                await self.move(look, self.scale, "a look at the match at the edge")
                await asyncio.sleep(self.s.search_settle_s)
                again = await self._segment()
                if not isinstance(again, str) and again[1] is None:
                    log.info("grasp %s: found whole, looked at from the edge of look %d (q %s)", self.ctx.goal_id, at, np.round(look, 2).tolist())
                    self.look_q = look
                    return again[0]
        raise GraspStop(LOST, f"{why}; not found in {looked} looks{' and a full turn of the base' if turns else ''}")

    async def turn_base(self, angle_rad: float, why: str) -> None:
        """Turn the base in place by ``angle_rad`` (the base's navigation, to its map pose turned)."""
        poses = self.bus.subscribe(keys.BASE_POSE, policy="latest")
        try:
            pose = await poses.recv(timeout_s=2.0)
        except TimeoutError:
            raise GraspStop(LOST, f"{why}; the base gives no pose to turn from") from None
        finally:
            poses.close()
        x, y, yaw = pose.pose.x_m, pose.pose.y_m, pose.pose.yaw_rad
        goal = NavigationGoal(mode="pose", pose=Pose2D(x_m=x, y_m=y, yaw_rad=math.atan2(math.sin(yaw + angle_rad), math.cos(yaw + angle_rad))),
                              position_tolerance_m=0.1, yaw_tolerance_rad=0.1, requester="motion")
        await self.feedback("locate", f"{why}: the base turns {math.degrees(angle_rad):.0f} deg to look further")
        await self.navigate(goal, "-turn", LOST)

    def solve(self, geometry: GraspGeometry, seed: np.ndarray | None = None, keep_mode: bool = False,
              approach: Approach | None = None) -> tuple[np.ndarray, list[np.ndarray]]:
        """(pre-grasp q, [approach waypoints..., grasp q]) for ``geometry``: with ``approach``,
        that; else the goal's (``auto``: top-down; with ``keep_mode``, the present plan's);
        GraspStop if out of reach."""
        if approach is None:
            approach = self.mode if keep_mode and self.goal.approach == "auto" else self.goal.approach
        keep_tilt = self.tilt_rad if keep_mode and approach == "oblique" else None  # the arm stands at the pre-grasp pose of that tilt
        with self.arm.computing():
            plan = plan_grasp(self.arm.ik, geometry, approach, self.s.pregrasp_distance_m, self.s.approach_steps, seed, keep_tilt)
        self.axis, self.pregrasp_distance_m, self.mode, self.tilt_rad = plan.axis, plan.distance_m, plan.mode, plan.tilt_rad
        self.planned = plan.geometry
        self.meets_up_m = max(plan.sweep_up_m, plan.geometry.palm_meets_m if plan.geometry is not None else 0.0)
        self.swept.extend(plan.swept)
        self.sweep_note = (f"; {len(plan.swept)} other closing way(s) passed over: the tilted fingers would sweep through something on the way down"
                           if plan.swept else "") + (f"; no closing clears the tilted approach: {plan.sweep}" if plan.sweep else "")
        return plan.pregrasp, plan.line

    def aimed(self, geometry: GraspGeometry) -> GraspGeometry:
        """``geometry`` as the present approach mode grasps it (an ``oblique`` grasp is raised:
        ``oblique_grasp``)."""
        if self.mode != "oblique":
            return geometry
        with self.arm.computing():
            return oblique_grasp(self.arm.ik, geometry, self.tilt_rad)

    async def solve_or_approach(self, target: GraspGeometry) -> tuple[np.ndarray, list[np.ndarray]]:
        """``solve``; out of the top-down reach by a few centimetres (the base would stand under
        ``TILT_INSTEAD_M`` from where it is), the grasp tilts (``oblique``) if that reaches: a
        base creeping up to a table often stops short. Else the base brings the target into reach
        (``approach_base``: the base's Approach action on this track, as often as
        ``max_base_approaches``, while each brings it nearer) and the grasp is solved again from
        views taken after the base stopped; where the base cannot (not allowed, none alive,
        stopped short, or blocked where it stands: the table's edge), the tilted grasp once more."""
        left, blocked = -1.0, False
        for attempt in range(self.s.max_base_approaches + 1):
            try:
                return self.solve(target)
            except GraspStop as stop:
                if stop.outcome != OUT_OF_REACH:
                    raise
                far = stop.standoff.distance_m if stop.standoff is not None else math.inf
                if far <= TILT_INSTEAD_M:
                    with contextlib.suppress(GraspStop):
                        return self.solve_tilted(target, stop)
                if (stop.standoff is None or not self.goal.allow_base_motion or attempt == self.s.max_base_approaches
                        or not self.alive["base"] or (left >= 0 and far > BASE_PROGRESS * left) or blocked):
                    return self.solve_tilted(target, stop)
                left = far
                blocked = await self.approach_base(target, stop.standoff)
                await self.feedback("ik", "from views after the base stopped")
                self.target = target = self.estimate()
        raise AssertionError("unreachable")  # the loop returns or raises

    def solve_tilted(self, target: GraspGeometry, stop: GraspStop) -> tuple[np.ndarray, list[np.ndarray]]:
        """The ``oblique`` grasp where the top-down one is out of reach; ``stop`` (the top-down
        one's) where that does not reach either."""
        if self.goal.approach != "auto":
            raise stop
        try:
            planned = self.solve(target, approach="oblique")
        except GraspStop:
            raise stop from None
        log.info("grasp %s: out of the top-down reach; tilted %.0f deg outwards", self.ctx.goal_id, math.degrees(self.tilt_rad))
        return planned

    async def approach_base(self, target: GraspGeometry, stand: Standoff) -> bool:
        """Drive the base until the target is ``stand`` away (the standoff ``ik.standoff`` gave, in
        the arm's base frame), guided by the track, the target kept where the camera looks (the
        arm's base yaw as the goal's bearing); then wait for fresh views from there. A target
        farther than ``far_view_m`` is first driven to that far (the camera keeps it in view from
        the pose it was found from), on a line where the base will have room to come into reach
        (the goal's ``reach_m``: the table's free side), then looked at from the near look pose,
        and the grasp is solved again from there (the next approach brings it into reach). True if the base ended
        blocked where it stands (not from far: the next approach would stop there too)."""
        grasp = target.grasp_m
        standoff_m = math.hypot(grasp[0] - stand.x_m, grasp[1] - stand.y_m) + ROBOT.base.arm_mount_xyz_m[0]
        distance_m = math.hypot(grasp[0], grasp[1])
        bearing = float(np.clip(self.arm.current_q()[0], -MAX_BEARING_RAD, MAX_BEARING_RAD))
        far = distance_m > self.s.far_view_m + 0.1
        reach_m = None
        if far:  # from a line on which the base will have room to come into reach (the base's choice)
            reach_m, standoff_m = standoff_m, self.s.far_view_m
            await self.feedback("approach_base", f"the target is {distance_m:.2f} m away: the base drives to {standoff_m:.2f} m from it to look closer")
        else:
            await self.feedback("approach_base", f"the target is out of reach: the base drives to {standoff_m:.2f} m from it")
        goal = NavigationGoal(mode="approach", track_id=self.track_id, standoff_m=standoff_m, standoff_bearing_rad=bearing, reach_m=reach_m,
                              position_tolerance_m=0.02, yaw_tolerance_rad=APPROACH_YAW_TOL_RAD, max_speed_m_s=self.s.base_approach_speed_m_s,
                              requester="motion")
        self._gazed_at = -math.inf
        outcome = await self.navigate(goal, "-base", OUT_OF_REACH, on_tick=self.keep_in_view)
        await self.wait(lambda: not self.arm.moving, self.s.move_timeout_s, "the look settling after the drive")
        # the points so far are in the arm's frame as it stood before the drive; the base reports
        # success only after standing still, so the views from here on are from where it stopped
        self.track.clear()
        if far:  # near enough to look down at it: the near look pose, turned to where the camera looked
            near = np.array(LOOK_NEAR_RAD)
            near[0] = self.arm.current_q()[0]
            await self.move(near, self.scale, "the near look pose")
            self.look_q = near
            await self.look_again()
            self.track.clear()
        await self.wait(lambda: len(self.track.updates) >= self.s.settle_updates, self.s.locate_timeout_s,
                        "fresh views of the target after the base stopped")
        return outcome == "blocked" and not far

    async def keep_in_view(self) -> None:
        """While the base drives up to the target: the arm turned and the wrist pitched to keep it
        mid-view (``gaze`` at the track's newest estimate), every ``GAZE_PERIOD_S``: closing in, a
        target seen level drops out of the bottom of the view, and a base going round a table to
        it turns it out of the side."""
        now = time.monotonic()
        latest = self.track.latest
        if now - self._gazed_at < GAZE_PERIOD_S or latest is None or latest.point_base_m is None:
            return
        self._gazed_at = now
        q = self.arm.current_q()
        want = gaze(q, latest.point_base_m, pan=True)
        if max(abs(want[3] - q[3]), abs(want[0] - q[0])) < GAZE_DEADBAND_RAD:
            return
        try:
            if self.arm.moving:
                self.arm.retarget(want)
            else:
                await self.arm.fresh_state()
                self.arm.start_move(want, self.scale)
        except PlanRejected as exc:
            log.info("grasp %s: the look kept as it is: %s", self.ctx.goal_id, exc)

    async def navigate(self, goal: NavigationGoal, suffix: str, failed: GraspOutcome,
                       on_tick: Callable[[], Awaitable[None]] | None = None) -> str:
        """Run a base navigation goal under the grasp's watch (a stop cancels it); a goal that ends
        without a result is ``failed``; one that lost the target, ``lost_target``; one canceled by
        someone else, ``failed``; one that stopped short (blocked, out of time) is logged, and
        what the views say from where it stopped decides."""
        client = ActionClient(self.bus, keys.NAVIGATE, clock_ns=self.now_ns)
        self.base_moved = True
        self.touched.clear()  # the directions were the base's before it moved
        self.swept.clear()
        try:
            handle = await client.send_goal(goal, goal_id=f"{self.ctx.goal_id}{suffix}")
        except (GoalRejected, BusError) as exc:
            raise GraspStop(failed, f"the base did not take the goal: {exc}") from None
        result = asyncio.ensure_future(handle.result(timeout_s=self.s.base_approach_timeout_s))
        try:
            try:
                while not result.done():
                    self.watch()
                    if on_tick is not None:
                        await on_tick()
                    await asyncio.sleep(1.0 / self.s.control_hz)
            except BaseException as exc:  # a stop, the goal canceled, or a fault of its own: the base's goal goes too
                # (a far pick's goal aborted on an error in the gaze's retarget left the base's
                # goal running, and the next goal's base refused to start over)
                with contextlib.suppress(BusError, TimeoutError):
                    await handle.cancel("the grasp stopped" if isinstance(exc, GraspStop) else f"the grasp ended: {type(exc).__name__}")
                raise
            try:
                outcome = result.result()
            except (GoalFailed, BusError, TimeoutError) as exc:
                raise GraspStop(failed, f"the base's goal ended without a result: {exc}") from None
        finally:
            result.cancel()
            handle.close()
        if outcome.outcome == "lost_target":  # a miss: the next attempt looks again (the track, else the prompt)
            raise GraspStop(LOST, f"the base lost the target on the way: {outcome.reason}", retry=True)
        if outcome.outcome == "canceled":  # by someone else: the operator's console, say
            raise GraspStop(FAILED, f"the base's goal was canceled: {outcome.reason}")
        if outcome.outcome != "succeeded":
            log.info("grasp %s: the base's goal %s (%s); going on from where it stopped", self.ctx.goal_id, outcome.outcome, outcome.reason)
        return outcome.outcome

    def precheck(self, pregrasp: np.ndarray, line: list[np.ndarray]) -> None:
        support = (self.target.support,) if self.target is not None else ()
        try:
            with self.arm.computing():
                check_motion(self.arm.current_q(), pregrasp, support, dt_s=1.0 / self.s.control_hz, speed_scale=self.scale)
                for a, b in zip([pregrasp, *line[:-1]], line):
                    check_motion(a, b, support, dt_s=1.0 / self.s.control_hz, speed_scale=self.scale * self.s.approach_speed_scale)
        except PlanRejected as exc:
            raise GraspStop(FAILED, f"the pre-execution check rejected the plan: {exc}") from None

    @property
    def aim_planned(self) -> GraspGeometry:
        """The grasp the newest plan is for (``planned``)."""
        if self.planned is None:  # a bug: the goal fails, nothing crashes
            raise GraspStop(FAILED, f"no grasp planned in {self.phase}")
        return self.planned

    @property
    def aim(self) -> GraspGeometry:
        """The present target (set from the first estimate on)."""
        if self.target is None:  # a bug: the goal fails, nothing crashes
            raise GraspStop(FAILED, f"no grasp target in {self.phase}")
        return self.target

    @property
    def contact_force_n(self) -> float:
        return self.s.contact_force_n

    @property
    def scale(self) -> float:
        return self.arm.speed_scale(self.goal.speed_scale)

    async def execute(self, pregrasp: np.ndarray) -> None:
        """To the pre-grasp pose, the ruckig target moved on every fresh track update."""
        seen = self.track.accepted
        target = [pregrasp]
        aimed = [self.aim.grasp_m - self.axis * self.pregrasp_distance_m]

        def retarget() -> None:
            nonlocal seen
            if not self.tracking_required:
                return  # handed off: the pose the arm is heading for stands
            if np.linalg.norm(self.arm.tcp_m() - aimed[0]) < self.s.handoff_m:
                self.tracking_required = False  # the camera is too close from here on: the views so far are final
                log.info("grasp %s: tracking handed off %.0f mm before the pre-grasp pose", self.ctx.goal_id, 1000 * self.s.handoff_m)
                return
            if self.track.accepted == seen:
                return
            seen = self.track.accepted
            try:  # the pre-grasp pose only (one IK from the present target): the line is planned again at the pose
                self.target = self.aimed(self.estimate())
                pre = self.target.grasp_m - self.axis * self.pregrasp_distance_m
                if np.linalg.norm(pre - aimed[0]) < RETARGET_DEADBAND_M:
                    return  # the same target, give or take the views' jitter
                q = self.arm.ik.solve(pre, self.mode, self.target.closing_yaw_rad, seed=target[0], tolerance_m=WAYPOINT_TOL_M,
                                      tilt_rad=self.tilt_rad).q
            except (GraspStop, IKError) as exc:
                log.info("retarget skipped: %s", exc)
                return
            target[0], aimed[0] = q, pre
            self.arm.retarget(q)

        await self.move(pregrasp, self.scale, "reaching the pre-grasp pose", on_tick=retarget)
        if not self.arm.at(target[0]):
            await self.move(target[0], self.scale, "reaching the pre-grasp pose")

    async def run(self) -> GraspResult:
        """The goal: attempts until one holds the object, one ends the goal (a stop that is not a
        miss: a cancel, the e-stop, a service gone, out of reach), or ``max_attempts`` are spent."""
        arm = self.arm
        tracker = asyncio.create_task(self.follow_track(), name=f"track-{self.track_id}")
        gripper = asyncio.create_task(self.follow_gripper(), name="gripper-state")
        attempts: list[GraspAttempt] = []
        try:
            self.vision_at_start = set(self.alive["vision"])
            self.base_at_start = set(self.alive["base"])
            if not self.vision_at_start:
                raise GraspStop(FAILED, "no vision service is alive")
            if not self.alive["gripper"]:
                raise GraspStop(FAILED, "no gripper service is alive")
            self.look_q = arm.current_q()  # where the camera first saw the target: a retry looks again from here
            await self.feedback("locate", f"track {self.track_id}" if self.goal.track_id else "segmenting the prompt")
            await self.locate()
            while True:
                try:
                    await self.attempt()
                except GraspStop as stop:
                    attempts.append(GraspAttempt(phase=self.phase, outcome=stop.outcome, reason=clip(stop.reason)))
                    if not stop.retry or len(attempts) >= self.s.max_attempts:
                        raise
                    log.warning("grasp %s: attempt %d ended in %s: %s; trying again", self.ctx.goal_id, len(attempts), self.phase, stop.reason)
                    await self.recover(f"attempt {len(attempts)} of {self.s.max_attempts} ended in {self.phase}: {stop.reason}")
                    continue
                attempts.append(GraspAttempt(phase="done", outcome=GraspOutcome.SUCCEEDED, reason="held"))
                await self.feedback("done", "held")
                return GraspResult(stamp_ns=self.now_ns(), outcome=GraspOutcome.SUCCEEDED, phase="done", held=True,
                                   reason=clip("held at " + ", ".join(f"{k} {v:.1f} s" for k, v in self.phase_s.items())),
                                   attempts=tuple(attempts))
        except GraspStop as stop:
            if arm.moving:
                arm.halt(f"grasp {self.ctx.goal_id}: {stop.reason}")
            log.warning("grasp %s ended in %s: %s", self.ctx.goal_id, self.phase, stop.reason)
            if not attempts or attempts[-1].reason != clip(stop.reason):  # a stop before or between attempts
                attempts.append(GraspAttempt(phase=self.phase, outcome=stop.outcome, reason=clip(stop.reason)))
            standoff = None
            if stop.standoff is not None:
                standoff = Pose2D(x_m=stop.standoff.x_m, y_m=stop.standoff.y_m, yaw_rad=stop.standoff.yaw_rad)
            held = bool(self.gripper is not None and self.gripper.holding)
            return GraspResult(stamp_ns=self.now_ns(), outcome=stop.outcome, phase=self.phase, reason=clip(stop.reason),
                               held=held, standoff=standoff, attempts=tuple(attempts[-self.s.max_attempts:]))
        finally:
            tracker.cancel()
            gripper.cancel()
            await self.stop_tracking()

    async def stop_tracking(self) -> None:
        """The goal over: the track it started (not one it was given) is stopped, so that vision
        does not go on following, or searching ever wider for, an object nobody waits for."""
        if self.track_id != self.ctx.goal_id or self.goal.prompt is None:
            return
        with contextlib.suppress(BusError):  # the bus closing at shutdown: vision's track goes with it
            await self.bus.publish(keys.OPERATOR_PROMPT, OperatorPrompt(stamp_ns=self.now_ns(), prompt_id=self.ctx.goal_id,
                                                                        source=self._prompt_kind(), intent="cancel"))

    async def attempt(self) -> None:
        """One attempt, from a located target to the object held and lifted (``GraspStop`` else)."""
        arm = self.arm
        await self.feedback("ik")
        self.target = self.estimate()
        pregrasp, line = await self.solve_or_approach(self.target)
        self.target = self.aim_planned
        await self.feedback("plan", f"grasp at {np.round(self.target.grasp_m, 3).tolist()}, open to {self.target.open_width_m * 1000:.0f} mm, "
                                    f"{self.target.fingers}{self.sweep_note}")
        await self.feedback("precheck")
        self.precheck(pregrasp, line)
        self.grip("position", width_m=self.target.open_width_m)
        await self.feedback("execute", "tracking the target while reaching the pre-grasp pose")
        await self.execute(pregrasp)
        self.tracking_required = False
        await self.until_still()
        await self.feedback("pregrasp", f"the final estimate from {self.s.settle_updates} of the newest views")
        self.target = self.estimate(self.s.settle_updates)
        try:
            try:
                pregrasp, line = self.solve(self.target, seed=arm.current_q(), keep_mode=True)
            except GraspStop as stop:  # the final estimate moved it just out of reach: tilted (or tilted more), if that reaches
                if stop.outcome != OUT_OF_REACH:
                    raise
                # an oblique plan at its tilt's edge (the line's start a few mm out of reach from
                # the final estimate) would miss so again on every retry, planned afresh at the
                # same least tilt: the next tilt that reaches, from here
                pregrasp, line = self.solve_tilted(self.target, stop)
        except GraspStop as stop:  # the final estimate moved it out of reach: from the look pose, the next attempt may go to the base
            raise GraspStop(stop.outcome, stop.reason, stop.standoff, retry=True) from None
        self.target = self.aim_planned
        log.info("grasp %s: the final estimate: grasp at %s, the object's top %.3f, bottom %.3f, open to %.0f mm, %s%s", self.ctx.goal_id,
                 np.round(self.target.grasp_m, 3).tolist(), self.target.top_z_m, self.target.bottom_z_m, self.target.open_width_m * 1000,
                 self.target.fingers, self.sweep_note)
        try:
            self.precheck(pregrasp, line)
        except GraspStop as stop:  # the plan from the final estimate: another attempt plans from a fresh view
            raise GraspStop(stop.outcome, stop.reason, retry=True) from None
        await self.move(pregrasp, self.scale, "the corrected pre-grasp pose")
        self.grip("position", width_m=self.target.open_width_m)
        width = self.target.open_width_m
        await self.wait(lambda: self.gripper is not None and self.gripper.phase == "idle" and self.gripper.width_m >= width - 0.004,
                        self.s.grip_timeout_s, "opening the gripper")
        await self.feedback("approach", f"open to {self.target.open_width_m * 1000:.0f} mm, down {self.pregrasp_distance_m * 1000:.0f} mm")
        await self.approach(line)
        await self.feedback("grasp", f"{self.goal.profile} profile")
        self.grip("grip", profile=self.goal.profile)
        await self.wait(lambda: self.gripper is not None and self.gripper.phase in ("closing", "contact", "holding"), 1.0,
                        "the gripper starting to close")
        grip = await self.wait(lambda: self.gripper if self.gripper is not None and (self.gripper.holding or self.gripper.phase in ("idle", "fault"))
                               else None, self.s.grip_timeout_s, "the grip", retry=True)  # one that never settles: another attempt
        await self.feedback("verify")
        self.verify(grip)
        await self.feedback("lift")
        try:
            lift = straight_lift(arm.ik, arm.tcp_m(), self.mode, self.target.closing_yaw_rad, arm.current_q(), self.goal.lift_height_m,
                                 self.tilt_rad)
        except IKError as exc:
            raise GraspStop(FAILED, f"cannot lift straight up: {exc}") from None
        if len(lift) > 1 or lift[-1][1] < self.goal.lift_height_m:
            log.info("grasp %s: the lift %s", self.ctx.goal_id, ", then ".join(
                f"{h * 1000:.0f} mm up" + (" with the hand as it grasped" if i == 0 else " as the arm reaches") for i, (_, h) in enumerate(lift)))
        self.target = None  # the object goes up with the fingers: no support surface under them now
        for q_lift, _ in lift:
            await self.move(q_lift, self.scale * self.s.approach_speed_scale, "the lift")
        await asyncio.sleep(self.s.settle_s)
        self.verify(self.gripper, "after the lift: it slipped")

    async def until_still(self) -> None:
        """At the pre-grasp pose, a target the newest views show moving (``MOVING_M_S``: pushed,
        carried on by a conveyor) is waited for, at most ``still_timeout_s``, to come to rest: an
        estimate of where it was when the fingers go down misses it. One the camera stops seeing
        meanwhile (``UNSEEN_MOVING_S``: pushed out of the view, or the tracker lost it) is looked
        for again (a retry), not grasped where it was; one still moving at the end is grasped
        where it is seen last (a miss is retried from a fresh view). Only views the camera still
        takes here decide: with none for ``UNSEEN_MOVING_S`` on arriving (the camera too close, the
        tracking handed off), the views so far are final, and their drift (the camera closing in
        sees more or less of the object's side) is no motion of the target."""
        if self.s.still_timeout_s <= 0.0 or time.monotonic() - self.track.fresh_at > UNSEEN_MOVING_S:
            return  # never waited for (the default), or not seen from here
        speed = self.track.speed_m_s(STILL_WINDOW_S)
        if speed is None or speed <= MOVING_M_S:
            return
        await self.feedback("pregrasp", f"the target moves at {speed * 100:.1f} cm/s: waiting for it to come to rest")

        def at_rest() -> bool | None:
            if time.monotonic() - self.track.fresh_at > UNSEEN_MOVING_S:  # moved on out of the view: where it was is no aim
                raise GraspStop(LOST, f"the target moved on out of the camera's view at the pre-grasp pose (no fresh view for "
                                      f"{UNSEEN_MOVING_S:g} s)", retry=True)
            v = self.track.speed_m_s(STILL_WINDOW_S)
            return True if v is None or v <= MOVING_M_S else None
        try:
            await self.wait(at_rest, self.s.still_timeout_s, "the target coming to rest")
        except GraspStop as stop:
            if stop.outcome != FAILED or "coming to rest" not in stop.reason:
                raise
            log.info("grasp %s: the target still moves after %.0f s: grasped where it was seen last", self.ctx.goal_id, self.s.still_timeout_s)

    async def approach(self, line: list[np.ndarray]) -> None:
        """Down the approach line, watching the tool force the joint torques give: a contact on the
        way (a finger on the object, the table) holds the arm where it is measured (the servos stop
        pressing at once) and ends the attempt, to be retried from a fresh view; one within
        ``CLOSE_ON_CONTACT_M`` of the grasp pose (and under half the way down the object's side
        from its top: not a finger on its top) is a pad on its side or the tips on something low,
        and the fingers close there. The setpoints go
        out with torque caps (``compliant_limits``): until the contact is sensed, a finger that
        lands on something presses about ``COMPLIANT_FACTOR`` times the threshold, no harder."""
        watch = ContactWatch(self.arm.contact, self.contact_force_n, axis=self.axis)
        seen: list[int] = [-1]
        n = len(ROBOT.joints)

        def at_rest() -> JointState | None:
            state = self.arm.state
            return state if state is not None and (not state.velocity or max(map(abs, state.velocity[:n])) < REST_RAD_S) else None

        start_z = float(self.arm.tcp_m()[2])

        def feel() -> None:
            state = self.arm.state
            if state is None or not state.effort or id(state) == seen[0]:
                return
            seen[0] = id(state)
            self.arm.limit_effort(tuple(self.arm.contact.compliant_limits(state.position[:n], COMPLIANT_FACTOR * self.contact_force_n)))
            onset = start_z - ONSET_M
            if watch.reference is not None and float(self.arm.tcp_m()[2]) > onset and self._commanded_z() > onset:
                return  # the arm getting under way (its own acceleration, a loaded machine's late setpoints): nothing to touch up here
            contact = watch.check(state.position[:n], state.effort[:n], state.velocity[:n] or None, state.stamp_ns * 1e-9)
            if contact is not None:
                self.arm.hold_measured(f"contact on the approach: {contact.magnitude_n:.1f} N "
                                       f"(the last states: {', '.join(f'{f:.1f}' for f in watch.history)} N)")
                above = float(self.arm.tcp_m()[2] - self.aim.grasp_m[2])
                if closes_at_contact(self.aim, above):
                    log.info("grasp %s: contact %.0f mm above the grasp pose (%.1f N), the fingers most of the way down its sides: "
                             "closing there", self.ctx.goal_id, above * 1000, contact.magnitude_n)
                    raise _CloseHere
                self.touched.append(self.aim.closing_yaw_rad)  # the next attempt closes another way
                raise GraspStop(FAILED, f"contact on the way down, {above * 1000:.0f} mm above the grasp pose: {contact.magnitude_n:.1f} N "
                                        f"(limit {self.contact_force_n:g} N); the arm stopped where it was", retry=True)
        await self._until_rest(at_rest, None, "the contact reference from the states as they are")
        while watch.reference is None:  # the reference from states at rest
            self.watch()
            feel()
            await asyncio.sleep(1.0 / self.s.control_hz)
        try:
            with contextlib.suppress(_CloseHere):  # a contact at the bottom: held where it is, and the fingers close there
                await self._down(line, feel, at_rest)
        finally:
            self.arm.limit_effort(None)
        log.info("grasp %s: approach done, peak tool force change %.1f N (%.1f N steady; the limit %g N)", self.ctx.goal_id,
                 watch.peak_n, watch.peak_steady_n, self.contact_force_n)

    def _commanded_z(self) -> float:
        """The TCP's height where the arm is heading now (the streamer's setpoint while it moves), m."""
        return float((T_base_arm() @ fk(self.arm.current_q(), "tcp"))[2, 3])

    async def _down(self, line: list[np.ndarray], feel: Callable[[], None], at_rest: Callable[[], JointState | None]) -> None:
        """The approach's motion: the line, then the arm settling at rest (``approach``). With
        the fragile profile, the part where the finger tips go down past the object's top (from
        ``SLOW_ABOVE_TOP_M`` above it) is at ``fragile_approach_scale`` of the approach's speed:
        a finger landing on a fragile object that moved (pushed after the final estimate) presses
        it harder the faster it comes down, before the contact is sensed. So is the part from
        ``SLOW_BEFORE_MEET_M`` before where the plan says the hand may meet a neighbour
        (``meets_up_m``), whatever the profile: the neighbour's fragility is not known (a cup
        beside a block was crushed at 15 N so)."""
        for q in line:  # each move is slowed where it ends in the slow part
            scale = self.scale * self.s.approach_speed_scale
            tcp = (T_base_arm() @ fk(q, "tcp"))[:3, 3]
            tips_z = float(tcp[2]) - ROBOT.gripper.finger_length_m / 2
            meets = self.meets_up_m > 0.0 and float(np.linalg.norm(tcp - self.aim.grasp_m)) < self.meets_up_m + SLOW_BEFORE_MEET_M
            if meets or (self.goal.profile == "fragile" and tips_z < self.aim.top_z_m + SLOW_ABOVE_TOP_M):
                scale *= self.s.fragile_approach_scale
            await self.move(q, scale, "the approach", on_tick=feel)
        # the setpoints are through, the servos are not: capped, they trail them by a centimetre or
        # two and go on down; the fingers close on an arm at rest, and until then it is capped and
        # felt (closing on an arm still settling dragged an egg down into the table at 6-7 N)
        await self._until_rest(at_rest, feel, "closing as it is")

    async def _until_rest(self, at_rest: Callable[[], JointState | None], on_tick: Callable[[], None] | None, otherwise: str) -> None:
        """Watched like any wait (and ``on_tick`` each period) until the arm is at rest; not at
        rest within ``REST_WAIT_S``, logged (``otherwise``: what is done instead) and on."""
        deadline = time.monotonic() + REST_WAIT_S
        while not at_rest():
            self.watch()
            if on_tick is not None:
                on_tick()
            if time.monotonic() > deadline:
                log.info("grasp %s: the arm not at rest after %g s: %s", self.ctx.goal_id, REST_WAIT_S, otherwise)
                return
            await asyncio.sleep(1.0 / self.s.control_hz)

    async def recover(self, why: str) -> None:
        """After a miss: the gripper opened, the arm up off the object and back to the look pose,
        the target seen afresh (the remembered track, else the prompt segmented again)."""
        arm = self.arm
        self.target = None
        self.tracking_required = False  # the miss is known: a lost track while the arm stops is not another stop
        if arm.moving:
            arm.halt(why)
            await self.wait(lambda: not arm.moving, 2.0, "the arm stopping")
        self.grip("position", width_m=ROBOT.gripper.max_width_m)
        await self.feedback("locate", f"{why}; backing off for another look")
        with contextlib.suppress(IKError):  # straight up first: the fingers may be around or on the object
            up = arm.tcp_m() + (0.0, 0.0, self.s.pregrasp_distance_m)
            q_up = arm.ik.solve(up, self.mode if self.mode in ("top", "oblique") else "top", None, seed=arm.current_q(),
                                tolerance_m=WAYPOINT_TOL_M, tilt_rad=self.tilt_rad).q
            await self.move(q_up, self.scale * self.s.approach_speed_scale, "backing off")
        if self.look_q is not None:
            if self.click_at_estimate(self.look_q) is None and (latest := self.track.latest) is not None and latest.point_base_m is not None:
                # the look pose does not show where the track places the target (the base moved on
                # since it was set, round a table's corner): the camera is turned to that place
                self.look_q = gaze(self.look_q, latest.point_base_m, pan=True)
                log.info("grasp %s: the look pose turned to where the track places the target (q %s)", self.ctx.goal_id,
                         np.round(self.look_q, 2).tolist())
            await self.move(self.look_q, self.scale, "back to the look pose")
        self.tracking_required = True
        self.track.clear()
        try:
            await self.wait(lambda: len(self.track.updates) >= self.s.settle_updates, self.s.locate_timeout_s, "fresh views of the target")
        except GraspStop:
            if self.goal.prompt is None:
                raise
            if not self.goal.prompt.text:  # a click, box or drawing: where the target was last seen, not where it was given
                if await self.click_where_last_seen():
                    return
                if await self.look_again():  # by its looks, near where the track places it
                    await self.wait(lambda: len(self.track.updates) >= self.s.settle_updates, self.s.locate_timeout_s,
                                    "fresh views of the target found again by its looks")
                    return
                if self.base_moved:  # its pixels point elsewhere from here: another object, or none
                    raise GraspStop(LOST, f"the track did not come back, nor was it found where it was last seen, and the "
                                          f"{self._prompt_kind()} was given on a view from where the base stood before it moved") from None
            await self.feedback("locate", "the track did not come back: segmenting the prompt again")
            await self.locate()

    async def click_where_last_seen(self) -> bool:
        """A click at the track's last estimate (carried by the base's odometry while unseen),
        projected into the wrist camera as the arm stands now, segmented and, if what it finds is
        within ``REFIND_M`` of that estimate (else it is another object: a neighbour the target
        stood beside, and the pick would take the wrong object), confirmed as the track again;
        whether it was found (a target the track lost after a push, a contact, or a drive, whose
        original pixels point elsewhere now)."""
        click = self.click_at_estimate()
        if click is None:
            return False
        await self.feedback("locate", "the track did not come back: a click where it was last seen")
        latest = self.track.latest
        last = np.asarray(latest.point_base_m) if latest is not None and latest.point_base_m is not None else None
        found = await self._segment(click, where=True)
        if isinstance(found, str):
            log.info("grasp %s: nothing where the target was last seen: %s", self.ctx.goal_id, found)
            return False
        ref, point = found
        off = float(np.linalg.norm(point - last)) if last is not None and point is not None else math.nan
        if not off <= REFIND_M:  # another object there now (the target fell, was pushed, or the estimate drifted), or no depth to tell
            log.info("grasp %s: what the click where the target was last seen found is %s from it (limit %.0f mm): not taken",
                     self.ctx.goal_id, f"{off * 1000:.0f} mm" if math.isfinite(off) else "at no depth", REFIND_M * 1000)
            return False
        await self.confirm(ref, click)
        await self.wait(lambda: len(self.track.updates) >= self.s.settle_updates, self.s.locate_timeout_s,
                        "fresh views of the target where it was last seen")
        return True

    def click_at_estimate(self, q: np.ndarray | None = None) -> SegmentationPrompt | None:
        """The track's newest estimate as a click in the wrist camera's image at the arm's present
        joints (or ``q``; the robot description's intrinsics); None without one, or where it
        falls off the image (within ``BORDER_PX`` of its border)."""
        latest = self.track.latest
        if latest is None or latest.point_base_m is None:
            return None
        T = np.linalg.inv(fk(self.arm.current_q() if q is None else q, "camera"))
        p = T[:3, :3] @ np.asarray(latest.point_base_m) + T[:3, 3]
        k = ROBOT.camera.intrinsics()
        if p[2] < 0.05:
            return None
        u, v = k.fx_px * p[0] / p[2] + k.cx_px, k.fy_px * p[1] / p[2] + k.cy_px
        if not (BORDER_PX <= u < k.width_px - BORDER_PX and BORDER_PX <= v < k.height_px - BORDER_PX):
            return None
        return SegmentationPrompt(points=(PromptPoint(x_px=float(u), y_px=float(v)),))

    def verify(self, state: GripperState | None, when: str = "") -> None:
        """``GraspStop`` (a miss, to retry) unless the gripper holds something between its fingers."""
        g = ROBOT.gripper
        prefix = f"{when}: " if when else ""
        if state is None or not state.holding:
            phase = state.phase if state is not None else "no state"
            raise GraspStop(FAILED, f"{prefix}the gripper is not holding ({phase}{', faults ' + ', '.join(state.faults) if state and state.faults else ''})",
                            retry=True)
        if state.width_m <= g.min_width_m + self.s.min_held_width_m:
            raise GraspStop(FAILED, f"{prefix}the fingers closed to {state.width_m * 1000:.0f} mm: nothing between them", retry=True)

    # ----------------------------------------------------------------------------- gripper
    def grip(self, mode: Literal["position", "grip"], **fields: Any) -> None:
        self._grips += 1  # ids are unique per sender: a second open in one goal is a new command
        self.send_gripper(GripperCommand(stamp_ns=self.now_ns(), command_id=f"{self.ctx.goal_id}-{mode}-{self._grips}",
                                         mode=mode, source="motion", **fields))
        self.gripper = None  # the verdict comes from states after the command

    async def follow_gripper(self) -> None:
        async for state in self.bus.subscribe(keys.GRIPPER_STATE, policy="latest"):
            self.gripper = state
