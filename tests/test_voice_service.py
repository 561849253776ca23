"""Spoken commands, synthesized by espeak-ng (several voices and speeds, in sox's background
noise), through the recognizer, the voice process and, last, the whole stack in the twin."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import time
import wave

import numpy as np
import pytest

from common.bus import keys, now_ns
from common.bus.action import ActionServer
from common.schemas import AudioChunk, GraspResult
from services.voice.config import VoiceSettings
from services.voice.grammar import command_grammar, parse
from services.voice.recognizer import PocketSphinxRecognizer
from services.voice.synth import synthesize, with_noise
from tests.conftest import ROOT, recv_until, wait_alive

COMMANDS = ["pick up the red cup", "grab the blue ball", "stop", "bring me the green can", "take the yellow cube", "cancel",
            "give me the white egg", "pick up the cup on the left", "put it down", "yes", "grab the biggest box", "never mind"]


@pytest.fixture(scope="module")
def recognizer():
    return PocketSphinxRecognizer(command_grammar())


@pytest.mark.parametrize("voice, speed, snr_db, floor", [("en-us", 150, 25, 11), ("en-us+f2", 170, 20, 11), ("en-us+m3", 140, 15, 8)])
def test_synthesized_commands_are_understood(recognizer, voice, speed, snr_db, floor):
    """The spoken intent and object come out of the recognizer for ``floor`` of the 12 commands
    or more (measured: 12, 12 and 9, in pink noise at the SNR given), and at most one wrong one
    is sure enough to be acted on without asking."""
    right, acted_wrong = 0, []
    for i, text in enumerate(COMMANDS):
        rec = recognizer.recognize(with_noise(synthesize(text, voice, speed), snr_db, "pinknoise", seed=i))
        if parse(rec.text) == parse(text):
            right += 1
        elif rec.confidence >= VoiceSettings().act_confidence and parse(rec.text) is not None:
            acted_wrong.append((text, rec.text, round(rec.confidence, 2)))
    assert right >= floor, f"{right}/12 right"
    assert len(acted_wrong) <= 1, acted_wrong


def test_stop_is_heard_in_every_voice(recognizer):
    for voice in ("en-us", "en-us+f2", "en-gb", "en-us+m3", "en-gb-x-rp+f4"):
        rec = recognizer.recognize(with_noise(synthesize("stop", voice), 20, "brownnoise"))
        intent = parse(rec.text)
        assert intent is not None and intent.action == "stop" and rec.confidence >= 0.2, (voice, rec)


def test_noise_alone_is_no_command(recognizer):
    for kind in ("whitenoise", "pinknoise", "brownnoise"):
        rec = recognizer.recognize(with_noise(np.zeros(16000, np.int16), 0, kind))
        intent = parse(rec.text)
        assert intent is None or rec.confidence < 0.6 or intent.action in ("stop", "cancel"), (kind, rec)


def test_transcribe_cli_prints_one_json_line(tmp_path):
    path = tmp_path / "cmd.wav"
    samples = with_noise(synthesize("pick up the red cup", "en-us", 150, sample_rate_hz=22050), 25, sample_rate_hz=22050)
    with wave.open(str(path), "wb") as w:  # 22.05 kHz: resampled to the recognizer's 16 kHz
        w.setnchannels(1), w.setsampwidth(2), w.setframerate(22050)
        w.writeframes(samples.tobytes())
    out = subprocess.run([sys.executable, "-m", "common.cli", "voice", "transcribe", str(path)], cwd=ROOT, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    assert len(lines) == 1
    report = json.loads(lines[0])
    assert report["transcript"] == "pick up the red cup" and report["intent"] == "grasp"
    assert report["object"] == {"kind": "cup", "colour": "red"} and report["object_phrase"] == "the red cup"
    assert 0.0 < report["confidence"] <= 1.0
    bad = subprocess.run([sys.executable, "-m", "common.cli", "voice", "transcribe", str(tmp_path / "none.wav")], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 1 and "no such file" in bad.stderr


# ------------------------------------------------------------------------------------ the process
def _chunks(samples: np.ndarray, stream: str, push_to_talk: bool | None, chunk_ms: int = 40, start_seq: int = 0):
    step = 16 * chunk_ms
    parts = list(range(0, len(samples), step))
    for n, i in enumerate(parts):
        ptt = None if push_to_talk is None else (n < len(parts) - 1)
        yield AudioChunk(stamp_ns=now_ns(), stream_id=stream, sequence=start_seq + n, sample_rate_hz=16000,
                         samples=samples[i:i + step], push_to_talk=ptt)


async def _speak(bus, samples: np.ndarray, stream: str = "test", push_to_talk: bool | None = None, pace: float = 1.0) -> float:
    """Publish at ``pace`` times real time; returns the wall time the last chunk went out."""
    pub = bus.publisher(keys.VOICE_AUDIO, stream=stream)
    t0 = time.monotonic()
    for n, chunk in enumerate(_chunks(samples, stream, push_to_talk)):
        pub.put(chunk)
        await asyncio.sleep(max(0.0, t0 + (n + 1) * 0.04 / pace - time.monotonic()))
    return time.monotonic()


@pytest.mark.slow
async def test_the_voice_process_turns_speech_into_prompts_goals_and_the_estop(bus, procs):
    grasps: list = []

    async def grasp(ctx):
        grasps.append(ctx.goal)
        await asyncio.wait_for(ctx.cancel_requested.wait(), 60)
        return GraspResult(stamp_ns=now_ns(), outcome="canceled", phase="locate")

    server = ActionServer(bus, keys.GRASP, grasp)
    prompts = bus.subscribe(keys.OPERATOR_PROMPT, policy="fifo")
    transcripts = bus.subscribe(keys.VOICE_TRANSCRIPT, policy="fifo")
    estops = bus.subscribe(keys.ESTOP, policy="fifo")
    procs.start("-m", "services.voice", "--set", "heartbeat_period_s=0.2", name="voice")
    await wait_alive(bus, "voice", timeout_s=30)
    beats = bus.subscribe(keys.HEARTBEAT, service="voice", instance="*", policy="fifo")
    await recv_until(beats, lambda b: b.state == "ready", timeout_s=20)

    # voice activity: a command in background noise, no talk button
    await _speak(bus, with_noise(synthesize("pick up the red cup", "en-us"), 20, "pinknoise", lead_s=1.0, tail_s=1.0))
    prompt = await recv_until(prompts, lambda p: p.source == "voice", timeout_s=20)
    assert (prompt.intent, prompt.prompt.text, prompt.needs_confirmation) == ("grasp", "the red cup", False)
    transcript = await transcripts.recv(timeout_s=5)
    assert transcript.intent.action == "grasp" and transcript.speech_end_ns is not None
    async with asyncio.timeout(10):
        while not grasps:
            await asyncio.sleep(0.05)
    assert grasps[0].prompt.text == "the red cup"

    # garbage on the audio key changes nothing
    bus.publisher(keys.VOICE_AUDIO, stream="junk").put_bytes(b"\x93garbage")

    # push-to-talk: "stop" engages the e-stop and cancels the grasp voice started
    await _speak(bus, with_noise(synthesize("stop", "en-us+f2"), 25, lead_s=0.2, tail_s=0.2), stream="console", push_to_talk=True)
    estop = await estops.recv(timeout_s=15)
    assert estop.engaged and estop.source == "voice"
    assert (await recv_until(transcripts, lambda t: t.intent is not None, timeout_s=5)).intent.action == "stop"
    async with asyncio.timeout(10):
        while server.active_goals:
            await asyncio.sleep(0.05)

    # the CLI speaks through the same key
    said = subprocess.run([sys.executable, "-m", "common.cli", "voice", "say", "grab the blue ball"], cwd=ROOT,
                          env=procs.env, capture_output=True, text=True, timeout=60)
    assert said.returncode == 0, said.stderr
    heard = await recv_until(transcripts, lambda t: t.intent is not None, timeout_s=20)
    assert heard.intent.action == "grasp" and heard.intent.object.colour == "blue" and heard.intent.object.kind == "ball"
    await server.close()
