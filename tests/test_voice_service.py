"""Spoken commands, synthesized by espeak-ng (several voices and speeds, in sox's background
noise), through the recognizer, the voice process and, last, the whole stack in the twin."""

from __future__ import annotations

import asyncio
import itertools
import json
import subprocess
import sys
import wave

import numpy as np
import pytest

from common.audio import audio_chunks
from common.bus import keys, now_ns
from common.bus.action import ActionServer
from common.schemas import GraspResult
from services.voice.audio import send_paced
from services.voice.config import VoiceSettings
from services.voice.grammar import command_grammar, parse
from services.voice.recognizer import PocketSphinxRecognizer
from services.voice.synth import synthesize, with_noise
from tests.support.stack import ROOT, recv_until, wait_alive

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
async def _speak(bus, samples: np.ndarray, stream: str = "test", push_to_talk: bool | None = None) -> None:
    """Publish at the audio's own pace, as a microphone would."""
    await send_paced(bus.publisher(keys.VOICE_AUDIO, stream=stream), audio_chunks(samples, stream, push_to_talk=push_to_talk))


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

    # two consoles talking at once: each stream is cut into utterances on its own
    a = with_noise(synthesize("grab the blue ball", "en-us"), 25, lead_s=0.2, tail_s=0.2)
    b = with_noise(synthesize("cancel", "en-us+f2"), 25, lead_s=0.6, tail_s=0.2)
    pubs = {name: bus.publisher(keys.VOICE_AUDIO, stream=name) for name in ("a", "b")}
    for left, right in itertools.zip_longest(audio_chunks(a, "a"), audio_chunks(b, "b")):
        for chunk in (left, right):
            if chunk is not None:
                pubs[chunk.stream_id].put(chunk)
        await asyncio.sleep(0.04)
    both = [await recv_until(transcripts, lambda t: t.intent is not None, timeout_s=20) for _ in range(2)]
    assert sorted(t.intent.action for t in both) == ["cancel", "grasp"], [t.text for t in both]

    # the CLI speaks through the same key
    said = subprocess.run([sys.executable, "-m", "common.cli", "voice", "say", "grab the blue ball"], cwd=ROOT,
                          env=procs.env, capture_output=True, text=True, timeout=60)
    assert said.returncode == 0, said.stderr
    heard = await recv_until(transcripts, lambda t: t.intent is not None, timeout_s=20)
    assert heard.intent.action == "grasp" and heard.intent.object.colour == "blue" and heard.intent.object.kind == "ball"
    await server.close()


@pytest.mark.slow
async def test_a_spoken_command_picks_the_object_up_in_the_twin(bus, procs):
    """The whole stack in the twin, and voice: "pick up the purple block" spoken (espeak-ng, in
    noise) by ``mobigrasp voice say`` is picked up; "let go" opens the gripper."""
    from tests.support.stack import grasp_stack, object_truth

    await grasp_stack(bus, procs, seed=3)
    procs.start("-m", "services.voice", name="voice")
    await wait_alive(bus, "voice", timeout_s=30)
    await recv_until(bus.subscribe(keys.HEARTBEAT, service="voice", instance="*", policy="fifo"), lambda b: b.state == "ready", timeout_s=20)
    before = await object_truth(bus, "obj1_block")
    said = await asyncio.to_thread(subprocess.run, [sys.executable, "-m", "common.cli", "voice", "say", "pick up the purple block",
                                                   "--snr", "25", "--follow", "120"], cwd=ROOT, env=procs.env, capture_output=True,
                                   text=True, timeout=150)
    report = json.loads(said.stdout.strip().splitlines()[-1])
    assert said.returncode == 0 and report["held"], (report, said.stderr[-2000:])
    assert report["intent"] == {"action": "grasp", "object": {"kind": "block", "colour": "purple"}, "profile": "normal"}
    assert "locate" in said.stdout and "lift" in said.stdout  # the grasp's phases, printed as they came
    await asyncio.sleep(1.0)
    lifted = await object_truth(bus, "obj1_block")
    assert lifted.position_m[2] - before.position_m[2] > 0.07 and not lifted.crushed

    states = bus.subscribe(keys.GRIPPER_STATE, policy="latest")
    assert (await states.recv(timeout_s=2)).holding
    let_go = await asyncio.to_thread(subprocess.run, [sys.executable, "-m", "common.cli", "voice", "say", "let go", "--follow", "20"],
                                     cwd=ROOT, env=procs.env, capture_output=True, text=True, timeout=60)
    asked = json.loads(let_go.stdout.strip().splitlines()[-1])
    assert asked["intent"]["action"] == "release", let_go.stdout
    if asked["needs_confirmation"]:  # release needs more confidence than a grasp: voice asks, the operator says yes
        yes = await asyncio.to_thread(subprocess.run, [sys.executable, "-m", "common.cli", "voice", "say", "yes", "--follow", "20"],
                                      cwd=ROOT, env=procs.env, capture_output=True, text=True, timeout=60)
        assert json.loads(yes.stdout.strip().splitlines()[-1])["intent"]["action"] == "confirm", yes.stdout
    opened = await recv_until(states, lambda s: not s.holding and s.width_m > 0.06, timeout_s=10)
    assert opened.phase in ("releasing", "opening", "idle") and not opened.faults
