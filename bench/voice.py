"""Voice: spoken commands synthesized here (espeak-ng, six voices, 130-175 words a minute, in
sox's white, pink or brown noise at 10-30 dB SNR), cut by the voice service's own voice-activity
detection, recognized and parsed.

- ``intent_accuracy``: the share of utterances whose parsed intent (action, object words, place,
  grip profile) equals the one of the text spoken.
- ``acted_accuracy``: among the utterances sure enough to act on without asking, the share right
  (what an operator sees the robot do); ``asked_rate``: the share voice asked to confirm.
- ``wer``: word error rate of the transcripts against the text spoken.
- ``latency_ms``: through the voice process, end of speech (the last speech sample put on
  ``voice/audio``, audio sent at its own pace, voice activity deciding) to the prompt, the
  e-stop or the transcript on the bus; ``ptt_latency_ms`` the same with the talk button
  (release to prompt), without the 400 ms hang-over that voice activity waits.

Baseline, in the same run: PocketSphinx as it comes (its free language model, no grammar, no
noise floor), parsed the same way: ``intent_accuracy_ratio`` and ``wer_ratio`` compare.

Usage: ``.venv/bin/python bench/voice.py [--per-command 6] [--latency 24]``. Last line: one JSON
object.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import json
import random
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from common.audio import audio_chunks  # noqa: E402
from services.voice.audio import send_paced  # noqa: E402
from services.voice.config import VoiceSettings  # noqa: E402
from services.voice.grammar import command_grammar, parse, words_of  # noqa: E402
from services.voice.recognizer import PocketSphinxRecognizer  # noqa: E402
from services.voice.service import vad_settings  # noqa: E402
from services.voice.synth import NOISES, VOICES, synthesize, with_noise  # noqa: E402
from services.voice.vad import split  # noqa: E402
from tests.support.stack import wait_alive  # noqa: E402

COMMANDS = [
    "pick up the red cup", "grab the blue ball", "take the yellow cube", "pick up the black block", "grab the orange can",
    "pick up the purple ball", "take the egg", "grab the cup", "pick up the cup on the left", "grab the biggest box",
    "take the leftmost cube", "pick up the small green ball", "grab gently the egg", "pick up the blue bottle",
    "grab the nearest block", "bring me the green can", "give me the white egg", "hand me the red can",
    "put it down", "let go", "release it", "go to the table", "go to home",
    "stop", "emergency stop", "halt", "cancel", "never mind", "yes", "no",
]
PLACES = ("home", "table")
SNRS_DB = (10, 15, 20, 30)
SPEEDS_WPM = (130, 150, 175)
RATE_HZ = 16000


def corpus(per_command: int, seed: int = 1) -> list[dict]:
    """Each command in ``per_command`` conditions drawn from the voices, speeds, noises and SNRs."""
    rng = random.Random(seed)
    items = []
    for text in COMMANDS:
        for voice in rng.sample(VOICES, min(per_command, len(VOICES))):
            items.append({"text": text, "voice": voice, "speed": rng.choice(SPEEDS_WPM), "snr_db": rng.choice(SNRS_DB),
                          "noise": rng.choice(NOISES), "seed": rng.randrange(1000)})
    return items


def audio(item: dict, lead_s: float = 0.8, tail_s: float = 0.8) -> np.ndarray:
    return with_noise(synthesize(item["text"], item["voice"], item["speed"]), item["snr_db"], item["noise"], lead_s=lead_s,
                      tail_s=tail_s, seed=item["seed"])


def utterance_of(samples: np.ndarray, settings: VoiceSettings) -> np.ndarray:
    """What the service's voice activity hands the recognizer: the longest utterance found."""
    found = split(samples, RATE_HZ, vad_settings(settings))  # 20 ms blocks, as a microphone delivers them
    return max(found, key=lambda u: len(u.samples)).samples if found else samples


def edits(ref: list[str], hyp: list[str]) -> int:
    d = list(range(len(hyp) + 1))
    for i, r in enumerate(ref, 1):
        prev, d[0] = d[0], i
        for j, h in enumerate(hyp, 1):
            prev, d[j] = d[j], min(d[j] + 1, d[j - 1] + 1, prev + (r != h))
    return d[-1]


def accuracy(items: list[dict], recognize, settings: VoiceSettings) -> dict:
    rows = []
    for item in items:
        utterance = utterance_of(audio(item), settings)
        t0 = time.perf_counter()
        rec = recognize(utterance)
        decode_ms = 1000 * (time.perf_counter() - t0)
        intent, truth = parse(rec.text, PLACES), parse(item["text"], PLACES)
        threshold = (settings.stop_confidence if truth and truth.action in ("stop", "cancel")
                     else settings.release_confidence if truth and truth.action == "release" else settings.act_confidence)
        rows.append({**item, "heard": rec.text, "right": intent == truth, "acted": intent is not None and rec.confidence >= threshold,
                     "errors": edits(words_of(item["text"]), words_of(rec.text)), "words": len(words_of(item["text"])),
                     "decode_ms": decode_ms})

    def rate(rs: list[dict]) -> float | None:
        return round(float(np.mean([r["right"] for r in rs])), 3) if rs else None

    acted = [r for r in rows if r["acted"]]
    by = {key: {str(k): rate(v) for k, v in sorted(_group(rows, key).items())} for key in ("voice", "snr_db", "noise")}
    return {
        "n": len(rows), "intent_accuracy": rate(rows), "acted_accuracy": rate(acted),
        "asked_rate": round(1 - len(acted) / len(rows), 3),
        "wer": round(sum(r["errors"] for r in rows) / sum(r["words"] for r in rows), 3),
        "decode_ms": round(float(np.median([r["decode_ms"] for r in rows])), 1),
        "decode_ms_p95": round(float(np.percentile([r["decode_ms"] for r in rows], 95)), 1),
        "by": by, "wrong": [(r["text"], r["heard"], r["voice"], r["snr_db"], "acted" if r["acted"] else "asked or ignored")
                            for r in rows if not r["right"]],
    }


def _group(rows: list[dict], key: str) -> dict:
    out = collections.defaultdict(list)
    for r in rows:
        out[r[key]].append(r)
    return out


class LanguageModelOnly:
    """The baseline: PocketSphinx's defaults, its free language model."""

    def __init__(self) -> None:
        from pocketsphinx import Decoder

        self.decoder = Decoder(loglevel="FATAL")

    def __call__(self, samples: np.ndarray):
        from services.voice.recognizer import Recognition

        d = self.decoder
        d.start_utt()
        d.process_raw(samples.astype("<i2").tobytes(), full_utt=True)
        d.end_utt()
        hyp = d.hyp()
        return Recognition(text=" ".join(words_of(hyp.hypstr)) if hyp else "", confidence=1.0, backend="lm", grammar_match=False)


async def latency(items: list[dict], push_to_talk: bool, missed: list[str], extra: tuple[str, ...] = ()) -> list[float]:
    """End of speech to the first prompt, e-stop or transcript voice publishes, through the
    voice process, audio sent in 20 ms chunks at its own pace; what voice published nothing for
    within 10 s goes to ``missed``."""
    from bench.stack import router_and
    from common.bus import Bus, BusConfig, keys

    out: list[float] = []
    places = json.dumps({p: [0.0, 0.0, 0.0] for p in PLACES})
    with router_and(["services.voice", "--set", f"places={places}", *extra]) as (port, _):
        async with await Bus.open(BusConfig(robot="bench", connect=(f"tcp/127.0.0.1:{port}",)), retry_until_s=10) as bus:
            await wait_alive(bus, "voice", timeout_s=60)
            beats = bus.subscribe(keys.HEARTBEAT, service="voice", instance="*", policy="fifo")
            while (await beats.recv(timeout_s=30)).state != "ready":
                pass
            got: asyncio.Queue[float] = asyncio.Queue()
            subs = [bus.subscribe(k, policy="fifo") for k in (keys.OPERATOR_PROMPT, keys.ESTOP, keys.VOICE_TRANSCRIPT)]

            async def first_of(sub) -> None:
                async for _ in sub:
                    got.put_nowait(time.monotonic())

            watchers = [asyncio.create_task(first_of(s)) for s in subs]
            pub = bus.publisher(keys.VOICE_AUDIO, stream="bench")
            for n, item in enumerate(items):
                speech = synthesize(item["text"], item["voice"], item["speed"])
                lead = 0.2 if push_to_talk else 0.8
                samples = with_noise(speech, item["snr_db"], item["noise"], lead_s=lead, tail_s=0.0 if push_to_talk else 1.2, seed=item["seed"])
                voiced = np.flatnonzero(np.abs(speech.astype(np.int32)) > 0.02 * 32768)
                end_sample = int(lead * RATE_HZ) + (int(voiced[-1]) if len(voiced) else len(speech))
                t0 = time.monotonic()
                await send_paced(pub, audio_chunks(samples, "bench", chunk_ms=20.0, push_to_talk=True if push_to_talk else None))
                if push_to_talk:  # the button goes up right after the speech
                    end_sample = len(samples)
                spoken_end = t0 + end_sample / RATE_HZ
                try:
                    ms = round(1000 * (await asyncio.wait_for(got.get(), 10) - spoken_end), 1)
                    out.append(ms)
                except TimeoutError:
                    ms = None
                    missed.append(item["text"])
                await asyncio.sleep(0.8)
                while not got.empty():
                    got.get_nowait()
                print(json.dumps({"latency": n, "ptt": push_to_talk, "text": item["text"], "ms": ms}), flush=True)
            for w in watchers:
                w.cancel()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--per-command", type=int, default=6, help="conditions per command (voices drawn without repeats)")
    parser.add_argument("--latency", type=int, default=24, help="utterances sent through the voice process (each way)")
    parser.add_argument("--fallback-lm", choices=("true", "false"), default=None, help="override the service's fallback_lm default")
    args = parser.parse_args()
    extra = {} if args.fallback_lm is None else {"fallback_lm": args.fallback_lm == "true"}
    settings = VoiceSettings(places={p: (0.0, 0.0, 0.0) for p in PLACES}, **extra)
    items = corpus(args.per_command)
    ours = accuracy(items, PocketSphinxRecognizer(command_grammar(PLACES), language_model=settings.fallback_lm).recognize, settings)
    print(json.dumps({"ours": {k: v for k, v in ours.items() if k != "wrong"}}), flush=True)
    for wrong in ours["wrong"]:
        print(json.dumps({"wrong": wrong}), flush=True)
    base = accuracy(items, LanguageModelOnly(), settings)
    print(json.dumps({"baseline": {k: v for k, v in base.items() if k not in ("wrong", "by")}}), flush=True)
    rng = random.Random(7)
    sample = rng.sample(items, min(args.latency, len(items)))
    vad_missed: list[str] = []
    ptt_missed: list[str] = []
    service_set = (f"--set=fallback_lm={'true' if settings.fallback_lm else 'false'}",)
    vad_ms = asyncio.run(latency(sample, False, vad_missed, service_set)) if args.latency else []
    ptt_ms = asyncio.run(latency(sample, True, ptt_missed, service_set)) if args.latency else []

    def pct(xs: list[float], q: float) -> float | None:
        return round(float(np.percentile(xs, q)), 1) if xs else None

    report = {
        "utterances": ours["n"], "intent_accuracy": ours["intent_accuracy"], "acted_accuracy": ours["acted_accuracy"],
        "asked_rate": ours["asked_rate"], "wer": ours["wer"], "decode_ms": ours["decode_ms"], "decode_ms_p95": ours["decode_ms_p95"],
        "latency_ms": pct(vad_ms, 50), "latency_ms_p95": pct(vad_ms, 95), "ptt_latency_ms": pct(ptt_ms, 50),
        "ptt_latency_ms_p95": pct(ptt_ms, 95), "latency_n": len(vad_ms) + len(vad_missed),
        "latency_missed": len(vad_missed), "ptt_latency_missed": len(ptt_missed),
        "accuracy_by_voice": ours["by"]["voice"], "accuracy_by_snr_db": ours["by"]["snr_db"], "accuracy_by_noise": ours["by"]["noise"],
        "baseline_intent_accuracy": base["intent_accuracy"], "baseline_wer": base["wer"],
        "intent_accuracy_ratio": round(ours["intent_accuracy"] / max(base["intent_accuracy"], 1e-3), 2),
        "wer_ratio": round(ours["wer"] / max(base["wer"], 1e-3), 3),
        "intent_accuracy_target": 0.9, "fallback_lm": settings.fallback_lm,
    }
    print(json.dumps(report))


if __name__ == "__main__":
    main()
