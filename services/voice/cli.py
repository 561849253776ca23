"""``mobigrasp voice``: speech tools.

  mobigrasp voice transcribe FILE.wav [--places a,b]   one JSON line: transcript, confidence, intent,
                                                       object description (offline: no bus)
  mobigrasp voice say "pick up the red cup" [--voice V] [--snr DB] [--follow S]
                                                       espeak-ng speaks it to the voice service over the
                                                       bus (push-to-talk); --follow: print what voice
                                                       heard and the grasp it started, up to S seconds
                                                       (exit 0: held)
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from pathlib import Path

import numpy as np

from common.audio import audio_chunks
from common.bus import Bus, BusConfig, keys
from common.bus.errors import BusError
from common.bus.options import bus_config, bus_options
from common.errors import MobigraspError
from services.voice.audio import read_wav, resample, send_paced
from services.voice.config import VoiceSettings
from services.voice.grammar import parse
from services.voice.service import make_recognizer, vad_settings
from services.voice.vad import split


def speech_span(samples: np.ndarray, rate_hz: int, settings: VoiceSettings) -> np.ndarray:
    """The file's speech, from the first utterance's start to the last one's end (the whole file
    when voice activity finds none): a file is one push-to-talk utterance."""
    found = split(samples, rate_hz, vad_settings(settings))
    if not found:
        return samples
    start = max(0, round(found[0].start_ns * rate_hz / 1e9))
    end = min(len(samples), round(found[-1].end_ns * rate_hz / 1e9) + int(0.15 * rate_hz))
    return samples[start:end]


def transcribe(path: Path, settings: VoiceSettings) -> dict:
    samples, rate = read_wav(path)
    recognizer = make_recognizer(settings)
    speech = speech_span(samples, rate, settings)
    if rate != recognizer.sample_rate_hz:
        speech = resample(speech, rate, recognizer.sample_rate_hz)
    recognition = recognizer.recognize(speech)
    intent = parse(recognition.text, tuple(settings.places))
    return {"transcript": recognition.text, "confidence": round(recognition.confidence, 3), "grammar_match": recognition.grammar_match,
            "intent": intent.action if intent else None,
            "object": intent.object.model_dump(exclude_none=True) if intent and intent.object else None,
            "object_phrase": intent.object.phrase if intent and intent.object else None,
            "place": intent.place if intent else None, "profile": intent.profile if intent else None,
            "backend": recognition.backend, "decode_ms": round(1000 * recognition.decode_s, 1), "speech_s": round(len(speech) / recognizer.sample_rate_hz, 2)}


async def say(config: BusConfig, text: str, voice: str, snr_db: float | None, stream: str, follow_s: float = 0.0,
              chunk_ms: float = 40.0) -> dict:
    """Speak ``text`` into ``voice/audio/<stream>`` as push-to-talk chunks at the audio's pace;
    with ``follow_s``, wait that long for what voice heard and the grasp goal it started."""
    from services.voice.synth import synthesize, with_noise

    samples = with_noise(synthesize(text, voice), snr_db, lead_s=0.2, tail_s=0.2)
    report: dict = {"said": text}
    async with await Bus.open(config, retry_until_s=10.0) as bus:
        transcripts = bus.subscribe(keys.VOICE_TRANSCRIPT, policy="fifo")
        results = bus.subscribe(keys.GRASP.result_topic, goal_id="*", policy="fifo")
        feedback = bus.subscribe(keys.GRASP.feedback_topic, goal_id="*", policy="fifo")
        t0 = time.monotonic()
        report["chunks"] = await send_paced(bus.publisher(keys.VOICE_AUDIO, stream=stream), audio_chunks(samples, stream, chunk_ms=chunk_ms))
        if follow_s <= 0:
            await asyncio.sleep(0.2)
            return report
        async with asyncio.timeout(follow_s):
            heard = await transcripts.recv()
            report.update(heard=heard.text, confidence=round(heard.confidence, 3), needs_confirmation=heard.needs_confirmation,
                          intent=heard.intent.model_dump(mode="json", exclude_none=True) if heard.intent else None)
            print(f"heard: {heard.text!r} ({heard.confidence:.2f}) -> {report['intent']}", flush=True)
            if heard.intent is None or heard.intent.action not in ("grasp", "bring") or heard.needs_confirmation:
                return report
            mine = f"{heard.utterance_id}-"

            async def phases() -> None:
                async for f in feedback:
                    if (feedback.last_key or "").rsplit("/", 1)[-1].startswith(mine):
                        print(f"[{time.monotonic() - t0:6.2f} s] {f.phase:<13} {f.detail}", flush=True)

            printer = asyncio.create_task(phases())
            try:
                while True:
                    result = await results.recv()
                    if (results.last_key or "").rsplit("/", 1)[-1].startswith(mine):
                        report.update(outcome=result.outcome, held=result.held, reason=result.reason)
                        return report
            finally:
                printer.cancel()


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="mobigrasp voice", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="action", required=True)
    tr = sub.add_parser("transcribe", help="transcribe a WAV file and parse its command (one JSON line)")
    tr.add_argument("file", type=Path)
    tr.add_argument("--recognizer", default="pocketsphinx", choices=("pocketsphinx", "whisper"))
    tr.add_argument("--whisper-model", type=Path, help="whisper: a CTranslate2 model folder")
    tr.add_argument("--places", default="", help="comma-separated place names 'go to' knows")
    tr.add_argument("--no-fallback", action="store_true", help="grammar only, no free language model fallback")
    sy = sub.add_parser("say", help="speak a command to the voice service over the bus")
    sy.add_argument("text")
    sy.add_argument("--voice", default="en-us", help="espeak-ng voice")
    sy.add_argument("--snr", type=float, default=None, help="mix pink noise this many dB below the speech")
    sy.add_argument("--stream", default="cli")
    sy.add_argument("--follow", type=float, default=0.0, metavar="S", help="wait up to S seconds for the transcript and the grasp it starts")
    bus_options(sy)
    args = parser.parse_args(argv)
    try:
        if args.action == "transcribe":
            places = {p: (0.0, 0.0, 0.0) for p in args.places.split(",") if p}
            settings = VoiceSettings(recognizer=args.recognizer, whisper_model_path=args.whisper_model, places=places,
                                     fallback_lm=not args.no_fallback)
            print(json.dumps(transcribe(args.file, settings)))
            return 0
        report = asyncio.run(say(bus_config(args), args.text, args.voice, args.snr, args.stream, args.follow))
        print(json.dumps(report))
        if args.follow and "outcome" in report:
            return 0 if report["held"] else 1
        return 0 if not args.follow or report.get("heard") is not None else 1
    except (MobigraspError, BusError, TimeoutError) as exc:
        print(f"mobigrasp voice {args.action}: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
