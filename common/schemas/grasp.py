"""The grasp action: goal, feedback and result (served by the motion service)."""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated, Literal

from pydantic import BeforeValidator, Field, model_validator

from common.schemas.message import Message, Struct
from common.schemas.types import Fraction, GripProfile, Identifier, Pose2D, Stamp, Text, Vec3
from common.schemas.vision import SegmentationPrompt

GraspPhase = Literal[
    "locate", "approach_base", "ik", "plan", "precheck", "execute",
    "pregrasp", "approach", "grasp", "verify", "lift", "done",
]


class GraspOutcome(StrEnum):
    """How a grasp ended (``GraspResult.outcome``; the motion service's ``GraspStop`` carries one)."""

    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELED = "canceled"
    OUT_OF_REACH = "out_of_reach"
    LOST_TARGET = "lost_target"


class GraspGoal(Message):
    """Pick up an object: the one tracked as ``track_id``, or the one ``prompt`` points out."""

    SCHEMA = "GraspGoal"
    VERSION = 2

    track_id: Identifier | None = None
    prompt: SegmentationPrompt | None = None
    profile: GripProfile = "normal"
    approach: Literal["auto", "top", "front"] = "auto"
    lift_height_m: float = Field(default=0.10, ge=0.0, le=0.5)
    allow_base_motion: bool = True
    speed_scale: Fraction = 1.0
    deadline_ns: Stamp | None = None
    """The goal is refused if it reaches the server after this (robot clock); ``ActionClient``
    sets it to the send time plus its timeout."""

    @model_validator(mode="after")
    def _target(self) -> "GraspGoal":
        if (self.track_id is None) == (self.prompt is None):
            raise ValueError("give exactly one of track_id and prompt")
        return self


class GraspFeedback(Message):
    """Progress of a grasp: the phase it is in and how far the gripper is from the target."""

    SCHEMA = "GraspFeedback"
    VERSION = 1

    stamp_ns: Stamp
    phase: GraspPhase
    detail: Text = ""
    target_base_m: Vec3 | None = None
    distance_to_target_m: float | None = Field(default=None, ge=0.0)


class GraspAttempt(Struct):
    """How one attempt of a grasp ended: the phase, the outcome, why."""

    phase: GraspPhase
    outcome: Annotated[GraspOutcome, BeforeValidator(GraspOutcome)]
    reason: Text = ""


class GraspResult(Message):
    """How a grasp ended. ``out_of_reach`` comes with the ``standoff`` pose where the base should
    stand (in ``base_link`` as it stood when the goal ran); ``held`` is verified from the
    gripper's state (holding at the target current, the fingers apart). ``attempts``: how each
    attempt ended, the last one included (a miss is retried from a fresh view, up to the motion
    service's ``max_attempts``). Version 2 added ``attempts``."""

    SCHEMA = "GraspResult"
    VERSION = 2

    stamp_ns: Stamp
    outcome: Annotated[GraspOutcome, BeforeValidator(GraspOutcome)]  # the wire's string, also under strict decoding
    phase: GraspPhase
    reason: Text = ""
    held: bool = False
    standoff: Pose2D | None = None
    attempts: tuple[GraspAttempt, ...] = Field(default=(), max_length=10)
