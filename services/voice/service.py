"""The voice service process: speech in, transcripts, prompts and goals out.

audio sources (``audio.py``: the bus's ``voice/audio/*``, a microphone, a WAV file) -> voice
activity and push-to-talk (``vad.py``) -> utterances, queued -> the recognizer in a worker thread
(``recognizer.py``) -> the commander (``commands.py``), which publishes ``voice/transcript`` and
acts. A console's ``confirm`` of a prompt voice asked about carries it out, like a spoken "yes".
"""

from __future__ import annotations

import asyncio
import logging
import uuid

from common.bus import keys
from common.errors import ConfigError, MobigraspError
from common.runtime.driver import load_driver
from common.runtime.service import Service
from services.voice.audio import AUDIO_BACKENDS, AudioSource, resample
from services.voice.commands import Commander
from services.voice.config import VoiceSettings
from services.voice.grammar import command_grammar
from services.voice.recognizer import RECOGNIZERS, Recognizer
from services.voice.vad import Utterance, UtteranceSegmenter, VadSettings

log = logging.getLogger("mobigrasp.voice")

RETRY_S = 2.0
"""A failed audio source is opened again after this long."""

MAX_STREAMS = 16
"""Audio streams segmented at once per source (consoles, remote microphones)."""


def make_recognizer(s: VoiceSettings) -> Recognizer:
    """The configured recognizer over the command grammar (with the configured places)."""
    grammar = command_grammar(tuple(s.places))
    if s.recognizer == "whisper":
        if s.whisper_model_path is None:
            raise ConfigError("recognizer whisper needs whisper_model_path (a CTranslate2 Whisper model folder)")
        return load_driver(RECOGNIZERS, "whisper", grammar, model_path=s.whisper_model_path)
    return load_driver(RECOGNIZERS, s.recognizer, grammar, language_model=s.fallback_lm)


def vad_settings(s: VoiceSettings) -> VadSettings:
    return VadSettings(threshold_db=s.vad_threshold_db, hangover_ms=s.vad_hangover_ms, pre_roll_ms=s.vad_pre_roll_ms,
                       post_roll_ms=s.vad_post_roll_ms, max_utterance_s=s.max_utterance_s)


class VoiceService(Service[VoiceSettings]):
    """Voice: speech to operator prompts."""

    name = "voice"
    settings_type = VoiceSettings

    async def run(self) -> None:
        s = self.settings
        self.recognizer = await asyncio.to_thread(make_recognizer, s)
        self.commander = Commander(self.bus, s, self.clock.now_ns, self.tasks)
        self.queue: asyncio.Queue[Utterance] = asyncio.Queue(maxsize=s.utterance_queue)
        self.dropped = 0
        for name in s.audio_sources:
            if name == "bus":
                source = load_driver(AUDIO_BACKENDS, "bus", self.bus)
            elif name == "microphone":
                source = load_driver(AUDIO_BACKENDS, "microphone", device=s.microphone_device, sample_rate_hz=s.microphone_rate_hz,
                                     now_ns=self.clock.now_ns)
            elif name == "file":
                if s.audio_file is None:
                    raise ConfigError("audio source file needs audio_file (a WAV file)")
                source = load_driver(AUDIO_BACKENDS, "file", s.audio_file, realtime=True, now_ns=self.clock.now_ns)
            else:
                raise ConfigError(f"audio_sources: unknown source {name!r}; one of bus, microphone, file")
            self.resources.push_async_callback(source.close)
            self.tasks.create_task(self._listen(name, source), name=f"listen-{name}")
        self.tasks.create_task(self._recognize(), name="recognize")
        self.tasks.create_task(self._console_confirms(), name="confirms")
        self.tasks.create_task(self._expire(), name="expire")
        self.set_health("ready", f"{self.recognizer.name} on {', '.join(s.audio_sources)}")

    async def _listen(self, name: str, source: AudioSource) -> None:
        """One source, opened again ``RETRY_S`` after it fails (a microphone unplugged), until it
        ends (a file played out)."""
        while True:
            try:
                await source.open()
                self.device_health(f"audio-{name}", True)
                await self._segment(source)
                log.info("audio source ended", extra={"source": name})
                return
            except MobigraspError as exc:
                self.device_health(f"audio-{name}", False, f"audio source {name}: {exc}")
                log.error("audio source failed", extra={"source": name, "reason": str(exc)})
            if name == "file":
                return
            await source.close()
            await asyncio.sleep(RETRY_S)

    async def _segment(self, source: AudioSource) -> None:
        """Blocks -> utterances on the queue (the oldest dropped when it is full); each stream of
        the source (each console's microphone) has its own segmenter."""
        segmenters: dict[str, UtteranceSegmenter] = {}
        async for block in source.blocks():
            segmenter = segmenters.get(block.stream_id)
            if segmenter is None:
                if len(segmenters) >= MAX_STREAMS:  # forget the longest-quiet stream
                    del segmenters[next(iter(segmenters))]
                segmenter = segmenters[block.stream_id] = UtteranceSegmenter(vad_settings(self.settings))
            else:  # most recently heard last
                segmenters[block.stream_id] = segmenters.pop(block.stream_id)
            for utterance in segmenter.feed(block):
                self._enqueue(utterance)
        for segmenter in segmenters.values():
            if (last := segmenter.flush()) is not None:
                self._enqueue(last)

    def _enqueue(self, utterance: Utterance) -> None:
        if self.queue.full():
            self.queue.get_nowait()
            self.dropped += 1
            log.warning("utterance dropped: the recognizer is behind", extra={"dropped": self.dropped})
        self.queue.put_nowait(utterance)

    async def _recognize(self) -> None:
        rate = self.recognizer.sample_rate_hz
        while True:
            utterance = await self.queue.get()
            samples = utterance.samples if utterance.sample_rate_hz == rate else resample(utterance.samples, utterance.sample_rate_hz, rate)
            try:
                recognition = await asyncio.to_thread(self.recognizer.recognize, samples)
            except MobigraspError as exc:
                log.error("recognition failed", extra={"reason": str(exc)})
                continue
            utterance_id = uuid.uuid4().hex[:12]
            transcript = await self.commander.heard(utterance_id, recognition, utterance.end_ns)
            c = self.commander.counts
            self.set_health("ready", f"{self.recognizer.name} on {', '.join(self.settings.audio_sources)}; heard {c['heard']}, "
                                     f"acted {c['acted']}, asked {c['asked']}, ignored {c['ignored']}, failed {c['failed']}, "
                                     f"dropped {self.dropped}")
            log.info("heard", extra={"utterance_id": utterance_id, "text": transcript.text, "confidence": round(transcript.confidence, 3),
                                     "action": transcript.intent.action if transcript.intent else None,
                                     "needs_confirmation": transcript.needs_confirmation, "decode_s": round(recognition.decode_s, 3)})

    async def _expire(self) -> None:
        while True:
            await asyncio.sleep(0.5)
            await self.commander.expire()

    async def _console_confirms(self) -> None:
        """A console's ``confirm`` of the prompt voice asked about (same prompt id) carries it out."""
        async for prompt in self.bus.subscribe(keys.OPERATOR_PROMPT, policy="fifo"):
            if prompt.source != "voice" and prompt.intent == "confirm" and self.commander.pending is not None:
                await self.commander.confirm(prompt.prompt_id)
