"""Operator-facing messages: speech transcripts, operator prompts, the e-stop."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from common.schemas.camera import FrameRef
from common.schemas.message import Message
from common.schemas.types import Fraction, GripProfile, Identifier, Stamp
from common.schemas.vision import SegmentationPrompt


class VoiceTranscript(Message):
    """What the voice service heard: the text, the recognizer's confidence, and whether the text
    is final (an utterance ended) or partial."""

    SCHEMA = "VoiceTranscript"
    VERSION = 1

    stamp_ns: Stamp
    utterance_id: Identifier
    text: str = Field(max_length=1024)
    confidence: Fraction
    is_final: bool = True
    backend: str = ""
    speech_end_ns: Stamp | None = None


class OperatorPrompt(Message):
    """An operator's request, from the console (click, box, drawing, text) or from voice.

    ``intent`` ``select`` asks vision to segment; ``confirm`` accepts the shown outline and starts
    the grasp; ``cancel`` aborts what runs; ``release`` opens the gripper. ``needs_confirmation`` is
    set when a low-confidence recognition must be confirmed before anything moves.
    """

    SCHEMA = "OperatorPrompt"
    VERSION = 1

    stamp_ns: Stamp
    prompt_id: Identifier
    source: Literal["click", "box", "draw", "text", "voice"]
    intent: Literal["select", "confirm", "cancel", "release", "grasp", "goto"]
    prompt: SegmentationPrompt | None = None
    frame_ref: FrameRef | None = None
    profile: GripProfile = "normal"
    operator_id: str = ""
    needs_confirmation: bool = False

    @model_validator(mode="after")
    def _prompt(self) -> "OperatorPrompt":
        if self.intent in ("select", "grasp") and self.prompt is None:
            raise ValueError(f"intent '{self.intent}' needs a prompt")
        return self


class EStop(Message):
    """Emergency stop. ``engaged`` True halts every actuator at once; only an explicit message with
    ``engaged`` False releases it."""

    SCHEMA = "EStop"
    VERSION = 1

    stamp_ns: Stamp
    engaged: bool
    source: str
    reason: str = ""
