"""Voice-activity detection: cuts a stream of :class:`~services.voice.audio.AudioBlock` into
utterances, by speech-band energy over an adaptive noise floor or by push-to-talk (numpy only, no
I/O, so tests and the service call it directly)."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Annotated, Literal, NamedTuple

import numpy as np
from pydantic import Field, model_validator

from common.runtime.settings import Params, Positive
from services.voice.audio import AudioBlock

UtteranceReason = Literal["vad", "push_to_talk", "max_length", "end_of_stream"]

SPEECH_BAND_HZ = (200.0, 4000.0)
"""The band whose energy the detector measures: voice lives there, rumble and hiss mostly not."""
_FLOOR_INIT_FRAMES = 10
"""The noise floor starts as the 20th percentile of this many first frames' energies."""
_SILENCE_DB = -120.0
"""The energy given to digital silence (log of zero)."""


@dataclass(frozen=True)
class Utterance:
    """One stretch of speech. ``samples`` (mono int16 at ``sample_rate_hz``) include the pre-roll
    and the post-roll; ``start_ns`` is the time of ``samples[0]`` (pre-roll included), ``end_ns``
    the end of the speech: of the last voiced frame (the hangover and post-roll excluded), of the
    last held block for push-to-talk (the release block's stamp)."""

    samples: np.ndarray
    sample_rate_hz: int
    start_ns: int
    end_ns: int
    reason: UtteranceReason

    @property
    def duration_s(self) -> float:
        """Length of ``samples`` in seconds."""
        return self.samples.shape[0] / self.sample_rate_hz


class VadSettings(Params):
    """Settings of :class:`UtteranceSegmenter`; every duration is rounded to whole frames."""

    frame_ms: Positive = 20.0
    threshold_db: Positive = 9.0
    """A frame is voiced when its speech-band energy is this far above the noise floor."""
    min_speech_ms: Positive = 120.0
    """Onset: this much voiced time within a window of twice as long."""
    hangover_ms: Positive = 400.0
    """This much unvoiced time ends an utterance (pauses between words are shorter)."""
    pre_roll_ms: Positive = 250.0
    """Audio kept before the first voiced frame (soft onsets the energy misses)."""
    post_roll_ms: Positive = 150.0
    """Audio kept after the last voiced frame (soft endings)."""
    max_utterance_s: Positive = 8.0
    """Longer utterances are cut (reason ``max_length``): a recognizer's window, and a stuck VAD."""
    min_level_dbfs: float = -55.0
    """Frames quieter than this are never speech (digital silence, a muted microphone)."""
    noise_adapt: Annotated[float, Field(gt=0.0, le=1.0)] = 0.05
    """Fraction a non-speech frame moves the noise floor towards its energy (about 20 frames)."""
    floor_window_s: Positive = 1.5
    """The floor rises to the quietest frame of this window when that is above it, speech or not
    (minimum statistics): speech dips to the noise between its words well within it, so noise that
    got louder for good (a motor started) ends an utterance within about this, not at its
    maximum length."""

    @model_validator(mode="after")
    def _fits(self) -> VadSettings:
        if self.max_utterance_s * 1000 < self.pre_roll_ms + 2 * self.min_speech_ms:
            raise ValueError("max_utterance_s must exceed pre_roll_ms + 2 * min_speech_ms")
        return self


class _Frame(NamedTuple):
    samples: np.ndarray
    start_ns: int
    voiced: bool
    level_db: float
    """Speech-band energy as the noise floor sees it (dB re full scale)."""


@dataclass
class _Speech:
    """A VAD utterance in progress: its frames (pre-roll first), where the last voiced one is, and
    how many unvoiced frames followed it."""

    frames: list[_Frame] = field(default_factory=list)
    n_samples: int = 0
    last_voiced: int | None = None
    unvoiced_run: int = 0

    def add(self, frame: _Frame) -> None:
        self.frames.append(frame)
        self.n_samples += frame.samples.shape[0]
        if frame.voiced:
            self.last_voiced = len(self.frames) - 1
            self.unvoiced_run = 0
        else:
            self.unvoiced_run += 1


@dataclass
class _PushToTalk:
    """A push-to-talk utterance in progress; ``next_ns`` is the time just after its last sample."""

    start_ns: int
    next_ns: int
    chunks: list[np.ndarray] = field(default_factory=list)
    n_samples: int = 0


class UtteranceSegmenter:
    """Feeds on blocks of any size and returns the utterances they complete.

    Blocks with ``push_to_talk`` None go through the VAD, in frames of ``frame_ms`` (at the
    block's rate: resample before, if needed; a rate change flushes and resets). True blocks are
    speech whatever their energy; the first block after them that is not True ends the utterance
    at its stamp (reason ``push_to_talk``). False blocks (the button up) are never speech."""

    def __init__(self, settings: VadSettings = VadSettings()) -> None:
        self.settings = settings
        self.reset()

    @property
    def in_speech(self) -> bool:
        """An utterance has begun (onset found, or the button held) and not ended."""
        return self._speech is not None or self._ptt is not None

    @property
    def noise_floor_db(self) -> float | None:
        """The speech-band noise floor in dB re full scale (None before the first frame)."""
        return self._floor_db

    def reset(self) -> None:
        """Forget everything: the stream, the noise floor, an utterance in progress."""
        self._rate_hz: int | None = None
        self._pending = np.zeros(0, np.int16)
        self._pending_ns = 0
        self._floor_db: float | None = None
        self._first_db: list[float] = []
        self._history: deque[_Frame] = deque()
        self._speech: _Speech | None = None
        self._ptt: _PushToTalk | None = None

    def feed(self, block: AudioBlock) -> list[Utterance]:
        """Take the next block of the stream; the utterances it ends, oldest first."""
        out: list[Utterance] = []
        if self._rate_hz is not None and block.sample_rate_hz != self._rate_hz:
            self._append(out, self.flush())
        if self._rate_hz is None:
            self._configure(block.sample_rate_hz)
        if block.push_to_talk is True:
            out.extend(self._held(block))
            return out
        if self._ptt is not None:  # released (or the sender stopped doing push-to-talk)
            self._append(out, self._end_push_to_talk(block.stamp_ns, "push_to_talk"))
        out.extend(self._vad(block, may_speak=block.push_to_talk is None))
        return out

    def flush(self) -> Utterance | None:
        """End of stream: the utterance in progress (reason ``end_of_stream``), if any; then reset."""
        utterance = None
        if self._ptt is not None:
            utterance = self._end_push_to_talk(self._ptt.next_ns, "end_of_stream")
        elif self._speech is not None:
            utterance = self._end_speech("end_of_stream")
        self.reset()
        return utterance

    # ------------------------------------------------------------------------------- framing
    def _configure(self, rate_hz: int) -> None:
        s = self.settings
        self._rate_hz = rate_hz
        self._frame_len = max(1, int(round(rate_hz * s.frame_ms / 1000.0)))
        frame_ms = self._frame_len * 1000.0 / rate_hz
        self._window_frames = max(1, int(round(2 * s.min_speech_ms / frame_ms)))
        self._onset_frames = min(self._window_frames, max(1, math.ceil(s.min_speech_ms / frame_ms - 1e-9)))
        self._hangover_frames = max(1, int(round(s.hangover_ms / frame_ms)))
        self._pre_roll_frames = math.ceil(s.pre_roll_ms / frame_ms - 1e-9)
        self._post_roll_frames = math.ceil(s.post_roll_ms / frame_ms - 1e-9)
        self._max_samples = int(round(s.max_utterance_s * rate_hz))
        self._history = deque(maxlen=self._window_frames + self._pre_roll_frames)
        self._recent_db: deque[float] = deque(maxlen=max(2, int(round(s.floor_window_s * 1000.0 / frame_ms))))
        self._hann = np.hanning(self._frame_len)
        freqs_hz = np.fft.rfftfreq(self._frame_len, 1.0 / rate_hz)
        self._band = (freqs_hz >= SPEECH_BAND_HZ[0]) & (freqs_hz <= SPEECH_BAND_HZ[1])
        self._power_scale = 2.0 / (self._frame_len * float(np.sum(self._hann**2)))

    @property
    def _rate(self) -> int:
        """The stream's sample rate, Hz (set by the first block)."""
        if self._rate_hz is None:
            raise RuntimeError("UtteranceSegmenter: no sample rate before the first block")
        return self._rate_hz

    def _floor(self) -> float:
        """The noise floor, dB (set by the first frame)."""
        if self._floor_db is None:
            raise RuntimeError("UtteranceSegmenter: no noise floor before the first frame")
        return self._floor_db

    def _ns(self, n_samples: int) -> int:
        """Duration of ``n_samples`` in ns."""
        return round(n_samples * 1e9 / self._rate)

    def _vad(self, block: AudioBlock, may_speak: bool) -> list[Utterance]:
        """Cut the pending samples plus ``block`` into whole frames and run each through the VAD;
        each frame is stamped from the block its first sample came in."""
        out: list[Utterance] = []
        held = self._pending.shape[0]
        data = np.concatenate([self._pending, block.samples]) if held else block.samples
        n = self._frame_len

        def start_ns(i: int) -> int:
            return self._pending_ns + self._ns(i) if i < held else block.stamp_ns + self._ns(i - held)

        whole = data.shape[0] // n
        for k in range(whole):
            out.extend(self._frame(data[k * n : (k + 1) * n], start_ns(k * n), may_speak))
        self._pending_ns = start_ns(whole * n)
        self._pending = data[whole * n :].copy()
        return out

    def _energy_db(self, samples: np.ndarray) -> float:
        """Mean power of the speech band in dB re full scale (a full-scale sine in it: -3 dB)."""
        spectrum = np.fft.rfft(samples * (self._hann / 32768.0))
        power = self._power_scale * float(np.sum(np.abs(spectrum[self._band]) ** 2))
        return max(_SILENCE_DB, 10.0 * math.log10(power + 1e-30))

    def _frame(self, samples: np.ndarray, start_ns: int, may_speak: bool) -> list[Utterance]:
        s = self.settings
        out: list[Utterance] = []
        if self._speech is not None and self._speech.n_samples + samples.shape[0] > self._max_samples:
            out.extend(self._cut_max_length())  # first: it may raise the floor this frame is judged by
        energy_db = self._energy_db(samples)
        # for the floor, a frame below the minimum level counts as just below it: what is quieter
        # is never speech anyway, and digital silence (-120 dB) must not become the floor
        level_db = max(energy_db, s.min_level_dbfs - s.threshold_db)
        if len(self._first_db) < _FLOOR_INIT_FRAMES:
            self._first_db.append(level_db)
            self._floor_db = float(np.percentile(self._first_db, 20))
        self._recent_db.append(level_db)
        floor_db = min(self._floor(), level_db)  # a floor above a quiet frame is wrong: follow it down
        if len(self._recent_db) == self._recent_db.maxlen:  # louder for a whole window: the noise rose
            floor_db = max(floor_db, min(self._recent_db))
        loud = energy_db >= s.min_level_dbfs and energy_db - floor_db >= s.threshold_db
        if not loud and self._speech is None:
            floor_db += s.noise_adapt * (level_db - floor_db)
        self._floor_db = floor_db
        frame = _Frame(samples, start_ns, may_speak and loud, level_db)

        if self._speech is None:
            self._history.append(frame)
            if frame.voiced:
                self._start_if_onset()
            return out
        self._speech.add(frame)
        if self._speech.unvoiced_run >= self._hangover_frames:
            self._append(out, self._end_speech("vad"))
        return out

    # ---------------------------------------------------------------------------- utterances
    def _start_if_onset(self) -> None:
        """Begin an utterance when the recent window holds enough voiced frames; it starts at the
        window's first voiced frame, with up to ``pre_roll`` before it."""
        history = list(self._history)
        window = history[-self._window_frames :]
        if sum(f.voiced for f in window) < self._onset_frames:
            return
        first = len(history) - len(window) + next(i for i, f in enumerate(window) if f.voiced)
        speech = _Speech()
        for f in history[max(0, first - self._pre_roll_frames) :]:
            speech.add(f)
        self._speech = speech
        self._history.clear()

    def _utterance(self, frames: list[_Frame], last_voiced: int, reason: UtteranceReason) -> Utterance:
        voiced = frames[last_voiced]
        return Utterance(
            samples=np.concatenate([f.samples for f in frames]),
            sample_rate_hz=self._rate,
            start_ns=frames[0].start_ns,
            end_ns=voiced.start_ns + self._ns(voiced.samples.shape[0]),
            reason=reason,
        )

    def _end_speech(self, reason: UtteranceReason) -> Utterance | None:
        """End the VAD utterance: keep its frames up to the last voiced one plus the post-roll; the
        frames after them go back to the history (pre-roll of the next)."""
        speech, self._speech = self._speech, None
        if speech is None:
            raise RuntimeError("UtteranceSegmenter: no VAD utterance to end")
        if speech.last_voiced is None:  # only what followed a max_length cut, and no speech in it
            self._history.extend(speech.frames)
            return None
        cut = min(len(speech.frames), speech.last_voiced + 1 + self._post_roll_frames)
        self._history.extend(speech.frames[cut:])
        return self._utterance(speech.frames[:cut], speech.last_voiced, reason)

    def _cut_max_length(self) -> list[Utterance]:
        """Emit the VAD utterance at its maximum length; a new one continues from the next frame.

        Speech that long without a pause more likely means the noise got louder (a motor started,
        a muted microphone came on) than that the floor is right: it is raised to the quiet end of
        the utterance, so that the detector does not stay stuck in speech."""
        speech = self._speech
        if speech is None:
            raise RuntimeError("UtteranceSegmenter: no VAD utterance to cut")
        self._speech = _Speech(unvoiced_run=speech.unvoiced_run)
        quiet_db = float(np.percentile([f.level_db for f in speech.frames], 20))
        self._floor_db = max(self._floor(), quiet_db)
        if speech.last_voiced is None:
            return []
        return [self._utterance(speech.frames, speech.last_voiced, "max_length")]

    def _held(self, block: AudioBlock) -> list[Utterance]:
        """A block with the talk button held: all speech, cut at the maximum length."""
        out: list[Utterance] = []
        if self._ptt is None:
            ptt = _PushToTalk(start_ns=block.stamp_ns, next_ns=block.stamp_ns)
            if self._speech is not None:  # speech the VAD had found goes on as push-to-talk
                ptt.start_ns = self._speech.frames[0].start_ns
                ptt.chunks = [f.samples for f in self._speech.frames] + [self._pending]
                ptt.n_samples = sum(c.shape[0] for c in ptt.chunks)
            self._ptt = ptt
            self._speech = None
            self._history.clear()
            self._pending = np.zeros(0, np.int16)
        samples, offset = block.samples, 0
        while True:
            if self._ptt.n_samples >= self._max_samples:  # the button is still held: go on in a new one
                cut_ns = self._ptt.next_ns
                self._append(out, self._end_push_to_talk(cut_ns, "max_length"))
                self._ptt = _PushToTalk(start_ns=cut_ns, next_ns=cut_ns)
            if offset == samples.shape[0]:
                return out
            take = min(samples.shape[0] - offset, self._max_samples - self._ptt.n_samples)
            self._ptt.chunks.append(samples[offset : offset + take])
            self._ptt.n_samples += take
            offset += take
            self._ptt.next_ns = block.stamp_ns + self._ns(offset)

    def _end_push_to_talk(self, end_ns: int, reason: UtteranceReason) -> Utterance | None:
        ptt, self._ptt = self._ptt, None
        if ptt is None:
            raise RuntimeError("UtteranceSegmenter: no push-to-talk utterance to end")
        if ptt.n_samples == 0:
            return None
        return Utterance(np.concatenate(ptt.chunks), self._rate, ptt.start_ns, end_ns, reason)

    @staticmethod
    def _append(out: list[Utterance], utterance: Utterance | None) -> None:
        if utterance is not None:
            out.append(utterance)


def split(samples: np.ndarray, sample_rate_hz: int, settings: VadSettings = VadSettings(), block_samples: int = 320) -> list[Utterance]:
    """Every utterance of a recording (stamped from 0 ns), the one still open at its end included:
    fed in ``block_samples`` blocks, as a microphone delivers them."""
    segmenter = UtteranceSegmenter(settings)
    found = [u for i in range(0, len(samples), block_samples)
             for u in segmenter.feed(AudioBlock(samples=samples[i:i + block_samples], sample_rate_hz=sample_rate_hz,
                                                stamp_ns=round(i * 1e9 / sample_rate_hz)))]
    if (last := segmenter.flush()) is not None:
        found.append(last)
    return found
