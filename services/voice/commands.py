"""From a recognized utterance to what the robot does: the voice service's only writer to the bus.

- ``stop`` (at ``stop_confidence`` or above): the e-stop at once, then the goals voice started
  are cancelled. Voice never releases the e-stop: that takes a deliberate act at the console or
  ``mobigrasp estop --release``.
- ``cancel``: the goals voice started are cancelled, the arm halts (a jerk-limited ramp) and
  vision stops tracking (an ``OperatorPrompt`` ``cancel``).
- ``grasp`` / ``bring``: an ``OperatorPrompt`` ``grasp`` with the object's phrase as vision's
  text prompt, and a ``GraspGoal`` to motion. ``bring`` is a grasp: the object is held lifted,
  since motion has no hand-over motion.
- ``release``: an ``OperatorPrompt`` ``release`` and the gripper's ``release``.
- ``goto``: a named place: a navigation goal to its pose. An object: vision tracks it (an
  ``OperatorPrompt`` ``confirm`` on the newest wrist frame) and the base approaches the track.
- Below its confidence threshold a command is not carried out: it is published with
  ``needs_confirmation`` and waits ``confirm_timeout_s`` for "yes" (as sure as a command must
  be), or a console's ``confirm`` of its prompt id; "no", a new command or the timeout drops it
  (an ``OperatorPrompt`` ``cancel`` of its id).

Stop and cancel never wait behind anything: the e-stop is published before any other message,
and the goals voice started are sent and cancelled from their own tasks. A stop or cancel heard
while a goal is still on its way (sent, not yet accepted) cancels it the moment it is accepted.
"""

from __future__ import annotations

import asyncio
import logging
import uuid
from dataclasses import dataclass

from common.bus import Bus, Subscription, keys
from common.bus.action import ActionClient, GoalHandle, StartedGoals
from common.bus.errors import BusError
from common.errors import MobigraspError
from common.schemas import ArmCommand, EStop, FrameRef, GraspGoal, GripperCommand, NavigationGoal, OperatorPrompt, Pose2D, RGBDFrame, SegmentationPrompt, VoiceIntent, VoiceTranscript
from common.schemas.types import clip
from services.voice.config import VoiceSettings
from services.voice.grammar import parse
from services.voice.recognizer import Recognition

log = logging.getLogger("mobigrasp.voice")

IMMEDIATE = ("stop", "cancel")


@dataclass
class Pending:
    """A command heard with too little confidence, waiting for the operator's yes or no."""

    prompt_id: str
    intent: VoiceIntent
    text: str
    until_ns: int


class Commander:
    """Turns each recognition into a transcript and, when sure enough, into prompts and goals."""

    def __init__(self, bus: Bus, settings: VoiceSettings, now_ns, tasks: asyncio.TaskGroup) -> None:
        self.bus, self.s, self.now_ns, self.tasks = bus, settings, now_ns, tasks
        self.places = tuple(settings.places)
        self.pending: Pending | None = None
        self.goals = StartedGoals()
        """Goals voice started and not yet finished."""
        self.counts = {"heard": 0, "acted": 0, "asked": 0, "ignored": 0, "failed": 0}
        self._grasp = ActionClient(bus, keys.GRASP, clock_ns=now_ns)
        self._navigate = ActionClient(bus, keys.NAVIGATE, clock_ns=now_ns)
        self._wrist: Subscription[RGBDFrame] | None = None

    def needs_confirmation(self, intent: VoiceIntent, confidence: float) -> bool:
        if intent.action in IMMEDIATE:
            return confidence < self.s.stop_confidence
        if intent.action == "reject":  # a no is always safe to act on
            return False
        if intent.action == "confirm":  # a yes carries out a command: it must be as sure as one
            return confidence < self.s.act_confidence
        threshold = self.s.release_confidence if intent.action == "release" else self.s.act_confidence
        return confidence < threshold

    async def heard(self, utterance_id: str, recognition: Recognition, speech_end_ns: int | None = None) -> VoiceTranscript:
        """Publish what was heard and act on it; returns the transcript published."""
        self.counts["heard"] += 1
        intent = parse(recognition.text, self.places)
        unsure = intent is not None and self.needs_confirmation(intent, recognition.confidence)
        if intent is not None and intent.action in IMMEDIATE and not unsure:
            await self._immediate(intent, utterance_id, recognition.text)  # before the transcript: nothing goes first
        transcript = VoiceTranscript(stamp_ns=self.now_ns(), utterance_id=utterance_id, text=clip(recognition.text),
                                     confidence=recognition.confidence, backend=recognition.backend, speech_end_ns=speech_end_ns,
                                     grammar_match=recognition.grammar_match, intent=intent, needs_confirmation=unsure)
        await self.bus.publish(keys.VOICE_TRANSCRIPT, transcript)
        if intent is None or intent.action in IMMEDIATE:
            if intent is None or unsure:
                self.counts["ignored"] += 1
            return transcript
        if intent.action == "confirm":
            if not unsure:
                await self.confirm(None)
        elif intent.action == "reject":
            await self._drop_pending("the operator said no")
        elif unsure:
            await self._ask(utterance_id, intent, recognition.text)
        else:
            await self._drop_pending("a new command came")
            await self._act(utterance_id, intent)
        return transcript

    async def confirm(self, prompt_id: str | None) -> bool:
        """Carry out the pending command (``prompt_id`` None: whichever is pending); False if none
        is pending, it expired, or the id is another's."""
        pending = self.pending
        if pending is None or (prompt_id is not None and prompt_id != pending.prompt_id):
            return False
        self.pending = None
        if self.now_ns() > pending.until_ns:
            log.info("confirmation came too late", extra={"prompt_id": pending.prompt_id, "text": pending.text})
            return False
        await self._act(pending.prompt_id, pending.intent)
        return True

    async def expire(self) -> None:
        """Drop the pending command once its confirmation time is up (the console clears it)."""
        if self.pending is not None and self.now_ns() > self.pending.until_ns:
            await self._drop_pending("no confirmation in time")

    async def _drop_pending(self, why: str) -> None:
        if self.pending is not None:
            log.info("unconfirmed command dropped", extra={"prompt_id": self.pending.prompt_id, "reason": why})
            await self._prompt(self.pending.prompt_id, "cancel")
            self.pending = None

    async def _ask(self, prompt_id: str, intent: VoiceIntent, text: str) -> None:
        await self._drop_pending("a new command came")
        self.pending = Pending(prompt_id, intent, text, self.now_ns() + int(self.s.confirm_timeout_s * 1e9))
        self.counts["asked"] += 1
        kind = {"grasp": "grasp", "bring": "grasp", "release": "release", "goto": "goto"}[intent.action]
        await self._prompt(prompt_id, kind, intent, needs_confirmation=True)
        log.info("asking for confirmation", extra={"prompt_id": prompt_id, "text": text})

    async def _prompt(self, prompt_id: str, intent: str, voice: VoiceIntent | None = None, *, needs_confirmation: bool = False,
                      frame_ref: FrameRef | None = None) -> None:
        prompt = SegmentationPrompt(text=voice.object.phrase) if voice is not None and voice.object is not None else None
        await self.bus.publish(keys.OPERATOR_PROMPT, OperatorPrompt(
            stamp_ns=self.now_ns(), prompt_id=prompt_id, source="voice", intent=intent, prompt=prompt, frame_ref=frame_ref,  # type: ignore[arg-type]
            profile=voice.profile if voice is not None else "normal", needs_confirmation=needs_confirmation))

    # ------------------------------------------------------------------------------------ acting
    async def _immediate(self, intent: VoiceIntent, utterance_id: str, text: str) -> None:
        if intent.action == "stop":
            await self.bus.publish(keys.ESTOP, EStop(stamp_ns=self.now_ns(), engaged=True, source="voice", reason=clip(f"heard {text!r}")))
            log.warning("e-stop engaged by voice", extra={"text": text})
        else:
            await self.bus.publish(keys.ARM_COMMAND, ArmCommand(stamp_ns=self.now_ns(), command_id=utterance_id, mode="halt", source="voice"))
            await self._prompt(utterance_id, "cancel")
        self.pending = None
        self.counts["acted"] += 1
        reason = f"voice: {intent.action}"
        for goal_id, handle in list(self.goals.running.items()):
            self.tasks.create_task(self._cancel(goal_id, handle, reason), name=f"cancel-{goal_id}")
        self.goals.cancel_sending(reason)  # those not accepted yet: cancelled as soon as they are

    async def _cancel(self, goal_id: str, handle: GoalHandle, reason: str) -> None:
        try:
            await handle.cancel(reason)
        except (BusError, TimeoutError) as exc:
            log.warning("could not cancel a goal", extra={"goal_id": goal_id, "reason": str(exc)})

    async def _act(self, prompt_id: str, intent: VoiceIntent) -> None:
        self.counts["acted"] += 1
        if intent.action in ("grasp", "bring"):
            assert intent.object is not None
            await self._prompt(prompt_id, "grasp", intent)
            goal = GraspGoal(prompt=SegmentationPrompt(text=intent.object.phrase), profile=intent.profile)
            self._start(self._grasp, goal, prompt_id, "grasp")
        elif intent.action == "release":
            await self._prompt(prompt_id, "release", intent)
            await self.bus.publish(keys.GRIPPER_COMMAND, GripperCommand(stamp_ns=self.now_ns(), command_id=prompt_id, mode="release", source="voice"))
        elif intent.action == "goto" and intent.place is not None:
            x, y, yaw = self.s.places[intent.place]
            await self._prompt(prompt_id, "goto", intent)
            trip = NavigationGoal(mode="pose", pose=Pose2D(x_m=x, y_m=y, yaw_rad=yaw))
            self._start(self._navigate, trip, prompt_id, "goto")
        elif intent.action == "goto" and intent.object is not None:
            ref = await self._wrist_frame()
            if ref is None:
                self.counts["failed"] += 1
                log.warning("no wrist camera frame: cannot go to an object", extra={"prompt_id": prompt_id})
                return
            await self._prompt(prompt_id, "goto", intent)
            await self._prompt(prompt_id, "confirm", intent, frame_ref=ref)  # vision tracks it as track prompt_id
            trip = NavigationGoal(mode="approach", track_id=prompt_id)
            self._start(self._navigate, trip, prompt_id, "goto")

    async def _wrist_frame(self) -> FrameRef | None:
        if self._wrist is None:
            self._wrist = self.bus.subscribe(keys.CAMERA_RGBD, camera="wrist", policy="latest")
        try:
            frame = await self._wrist.recv(timeout_s=2.0)
        except TimeoutError:
            return None
        return frame.ref()

    def _start(self, client: ActionClient, goal, prompt_id: str, what: str) -> None:
        """Send ``goal`` from its own task; from this moment a stop or cancel reaches it."""
        goal_id = self.goals.reserve(f"{prompt_id}-{uuid.uuid4().hex[:6]}")
        self.tasks.create_task(self._run_goal(client, goal, goal_id, prompt_id), name=f"{what}-{prompt_id}")

    async def _run_goal(self, client: ActionClient, goal, goal_id: str, prompt_id: str) -> None:
        try:
            handle = await self.goals.send(client, goal, goal_id)
        except (MobigraspError, TimeoutError) as exc:
            self.counts["failed"] += 1
            log.warning("the goal was not accepted", extra={"prompt_id": prompt_id, "reason": str(exc) or type(exc).__name__})
            return
        try:
            result = await handle.result()
            log.info("voice goal finished", extra={"goal_id": goal_id, "result": result.model_dump(mode="json", exclude_none=True)})
        except (MobigraspError, TimeoutError) as exc:
            log.info("voice goal ended", extra={"goal_id": goal_id, "reason": str(exc) or type(exc).__name__})
        finally:
            self.goals.forget(goal_id)
            handle.close()
