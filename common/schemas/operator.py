"""Operator-facing messages: speech transcripts, operator prompts, the e-stop."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from common.schemas.camera import FrameRef
from common.schemas.message import Message, Struct
from common.schemas.types import Fraction, GripProfile, Identifier, PcmSamples, Sequence, ShortText, Stamp, Text
from common.schemas.vision import SegmentationPrompt


class AudioChunk(Message):
    """A piece of an audio stream for the voice service (the console's push-to-talk microphone,
    a remote microphone): mono 16-bit PCM.

    ``push_to_talk`` None lets the voice service's voice-activity detection find the utterances;
    True says the talk button is held (all of it is speech); the first chunk with False after
    True ends the utterance at once. ``sequence`` rises by one per chunk of a stream: a gap is
    counted and logged, and the samples go on."""

    SCHEMA = "AudioChunk"
    VERSION = 1

    stamp_ns: Stamp
    """Capture time of the first sample."""
    stream_id: Identifier
    sequence: Sequence
    sample_rate_hz: int = Field(ge=8000, le=48000)
    samples: PcmSamples
    push_to_talk: bool | None = None

    @model_validator(mode="after")
    def _size(self) -> "AudioChunk":
        if self.samples.shape[0] > self.sample_rate_hz:  # at most one second a chunk
            raise ValueError(f"{self.samples.shape[0]} samples is more than one second at {self.sample_rate_hz} Hz")
        return self


class ObjectDescription(Struct):
    """The object an utterance names, word by word: what vision's text grounding understands."""

    kind: str | None = Field(default=None, max_length=32)
    colour: str | None = Field(default=None, max_length=32)
    size: str | None = Field(default=None, max_length=32)
    position: str | None = Field(default=None, max_length=32)

    @property
    def phrase(self) -> str:
        """The description as a text prompt for vision (``"the big red cup on the left"``)."""
        words = [w for w in (self.size, self.colour, self.kind or "object") if w]
        tail = f" on the {self.position}" if self.position in ("left", "right") else ""
        head = f"{self.position} " if self.position and not tail else ""
        return f"the {head}{' '.join(words)}{tail}"


VoiceAction = Literal["grasp", "bring", "release", "stop", "cancel", "goto", "confirm", "reject"]


class VoiceIntent(Struct):
    """What an utterance asks for: an ``action``, the object it names, a place (``goto``) and the
    grip profile its manner words ask for ("gently": fragile)."""

    action: VoiceAction
    object: ObjectDescription | None = None
    place: str | None = Field(default=None, max_length=64)
    profile: GripProfile = "normal"


class VoiceTranscript(Message):
    """What the voice service heard: the text, the recognizer's confidence, whether the text was a
    sentence of the command grammar, and the intent parsed from it (None: no command understood).
    ``needs_confirmation``: too unsure to act; the operator is asked first.
    Version 2 added ``grammar_match``, ``intent`` and ``needs_confirmation``."""

    SCHEMA = "VoiceTranscript"
    VERSION = 2

    stamp_ns: Stamp
    utterance_id: Identifier
    text: Text
    confidence: Fraction
    is_final: bool = True
    backend: ShortText = ""
    speech_end_ns: Stamp | None = None
    grammar_match: bool = False
    intent: VoiceIntent | None = None
    needs_confirmation: bool = False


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
    operator_id: ShortText = ""
    needs_confirmation: bool = False

    @model_validator(mode="after")
    def _prompt(self) -> "OperatorPrompt":
        if self.intent in ("select", "grasp") and self.prompt is None:
            raise ValueError(f"intent '{self.intent}' needs a prompt")
        return self


class EStop(Message):
    """Emergency stop. ``engaged`` True latches it in the safety service and halts every actuator
    at once; ``engaged`` False releases nothing (the release is a ``safety/release`` request)."""

    SCHEMA = "EStop"
    VERSION = 1

    stamp_ns: Stamp
    engaged: bool
    source: ShortText
    """Who engaged it (``console:<viewer>``, ``voice``, ``cli:<user>``...)."""
    reason: Text = ""
