"""The command grammar, intent parsing, and the commander on a real bus: what each utterance
publishes, in which order, and what waits for a confirmation."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from common.bus import keys, now_ns
from common.bus.action import ActionServer
from common.schemas import GraspResult, NavigationResult, ObjectDescription
from services.vision import grounding
from services.voice.commands import Commander
from services.voice.config import VoiceSettings
from services.voice.grammar import COLOURS, KINDS, POSITIONS_BEFORE, SIZES, Grammar, GrammarError, command_grammar, parse, words_of
from services.voice.recognizer import PocketSphinxRecognizer, Recognition, RecognizerError
from tests.support.stack import drain, recv_until

GRAMMAR = command_grammar(("home", "table"))


@pytest.mark.parametrize("text", [
    "pick up the red cup", "grab gently the egg", "pick the blue ball up", "bring me the big green can", "put it down",
    "stop", "emergency stop", "never mind", "go to the table", "go to home", "yes", "no", "take the egg firmly",
    "grab the leftmost block", "pick up the cup on the left", "hand me that small yellow box",
])
def test_sentences_of_the_grammar_match(text):
    assert GRAMMAR.matches(text)


@pytest.mark.parametrize("text", ["pick up the red", "pick up", "the red cup", "stop it now", "go to the kitchen", "", "grab the the cup"])
def test_partial_or_foreign_sentences_do_not(text):
    assert not GRAMMAR.matches(text)


def test_jsgf_is_accepted_by_pocketsphinx():
    recognizer = PocketSphinxRecognizer(GRAMMAR, language_model=False)  # add_jsgf_string raises on a syntax error
    recognizer.decoder.activate_search("commands")
    assert recognizer.decoder.current_search() == "commands"


def test_a_place_the_dictionary_lacks_is_named():
    with pytest.raises(RecognizerError, match="zorblax"):
        PocketSphinxRecognizer(command_grammar(("zorblax",)), language_model=False)


def test_the_recognizer_takes_int16_mono_only():
    recognizer = PocketSphinxRecognizer(GRAMMAR, language_model=False)
    with pytest.raises(RecognizerError, match="int16"):
        recognizer.recognize(np.zeros(1600, dtype=np.float32))
    with pytest.raises(RecognizerError, match="shape"):
        recognizer.recognize(np.zeros((1600, 2), dtype=np.int16))
    assert recognizer.recognize(np.zeros(0, dtype=np.int16)).text == ""


def test_an_undefined_rule_is_a_grammar_error():
    bad = Grammar(rules={"command": (("<nothing>",),)})
    with pytest.raises(GrammarError, match="<nothing>"):
        bad.matches("anything")


@pytest.mark.parametrize("text, action, obj, extra", [
    ("pick up the red cup", "grasp", {"kind": "cup", "colour": "red"}, {}),
    ("please pick the blue ball up now", "grasp", {"kind": "ball", "colour": "blue"}, {}),
    ("grab gently the egg", "grasp", {"kind": "egg"}, {"profile": "fragile"}),
    ("take the biggest box firmly", "grasp", {"kind": "box", "size": "biggest"}, {"profile": "firm"}),
    ("bring me the cup on the left", "bring", {"kind": "cup", "position": "left"}, {}),
    ("give me the nearest green can", "bring", {"kind": "can", "colour": "green", "position": "nearest"}, {}),
    ("put it down", "release", None, {}),
    ("let go", "release", None, {}),
    ("go to the table", "goto", None, {"place": "table"}),
    ("go to the red cup", "goto", {"kind": "cup", "colour": "red"}, {}),
    ("yes please", "confirm", None, {}),
    ("no", "reject", None, {}),
    ("cancel that", "cancel", None, {}),
    ("pick up the cup no stop", "stop", None, {}),  # a stop anywhere is a stop
])
def test_parse(text, action, obj, extra):
    intent = parse(text, ("home", "table"))
    assert intent is not None and intent.action == action
    assert (intent.object.model_dump(exclude_none=True) if intent.object else None) == obj
    for field, value in extra.items():
        assert getattr(intent, field) == value


@pytest.mark.parametrize("text", ["", "hello there", "take", "get going", "and the you follow", "go to the kitchen"])
def test_no_command_is_none(text):
    assert parse(text, ("home", "table")) is None


def test_recognizer_marks_are_not_words():
    assert words_of("<s> pick(2) up [noise] the <sil> red cup </s>") == ["pick", "up", "the", "red", "cup"]


def test_the_object_words_are_the_ones_vision_grounds():
    """Every colour, size and position word voice puts in a text prompt is one vision's text
    grounding resolves; every kind is one of its shape words or a generic noun."""
    assert set(COLOURS) <= set(grounding.COLOUR_WORDS)
    assert set(SIZES) <= grounding.SMALL | grounding.BIG
    assert set(POSITIONS_BEFORE) <= grounding.ORDERING
    assert set(KINDS) - (grounding.TALL | grounding.FLAT | grounding.BLOCK | grounding.ROUND) <= {"object", "thing"}
    assert ObjectDescription(kind="cup", colour="red", position="left").phrase == "the red cup on the left"
    assert ObjectDescription(kind="block", position="nearest").phrase == "the nearest block"


# ------------------------------------------------------------------------------------ the commander
def heard(text: str, confidence: float) -> Recognition:
    return Recognition(text=text, confidence=confidence, backend="test", grammar_match=GRAMMAR.matches(text))


class Goals:
    """Grasp and navigate action servers that record their goals and wait to be cancelled."""

    def __init__(self, bus) -> None:
        self.grasps: list = []
        self.navigations: list = []
        self.cancelled = asyncio.Event()

        async def grasp(ctx):
            self.grasps.append(ctx.goal)
            await asyncio.wait_for(ctx.cancel_requested.wait(), 30)
            self.cancelled.set()
            return GraspResult(stamp_ns=now_ns(), outcome="canceled", phase="locate")

        async def navigate(ctx):
            self.navigations.append(ctx.goal)
            return NavigationResult(stamp_ns=now_ns(), outcome="succeeded", pose=ctx.goal.pose)

        self.servers = [ActionServer(bus, keys.GRASP, grasp), ActionServer(bus, keys.NAVIGATE, navigate)]

    async def __aenter__(self) -> "Goals":
        return self

    async def __aexit__(self, *exc) -> None:
        for server in self.servers:  # also when the test failed: no goal outlives the bus
            await server.close()


def settings(**extra) -> VoiceSettings:
    return VoiceSettings(places={"home": (0.0, 0.0, 0.0), "table": (1.5, 0.5, 1.57)}, **extra)


async def test_a_sure_grasp_prompts_vision_and_sends_motion_a_goal(bus):
    async with Goals(bus) as goals:
        prompts = bus.subscribe(keys.OPERATOR_PROMPT, policy="fifo")
        transcripts = bus.subscribe(keys.VOICE_TRANSCRIPT, policy="fifo")
        async with asyncio.TaskGroup() as tasks:
            commander = Commander(bus, settings(), now_ns, tasks)
            await asyncio.sleep(0.3)
            transcript = await commander.heard("u1", heard("pick up the red cup gently", 0.9), speech_end_ns=5)
            assert transcript.intent.action == "grasp" and not transcript.needs_confirmation and transcript.speech_end_ns == 5
            prompt = await prompts.recv(timeout_s=3)
            assert (prompt.intent, prompt.source, prompt.prompt.text, prompt.profile) == ("grasp", "voice", "the red cup", "fragile")
            assert (await transcripts.recv(timeout_s=3)).text == "pick up the red cup gently"
            await recv_until_true(lambda: goals.grasps)
            assert goals.grasps[0].prompt.text == "the red cup" and goals.grasps[0].profile == "fragile"
            await commander.heard("u2", heard("stop", 0.95))
            await asyncio.wait_for(goals.cancelled.wait(), 5)  # the goal voice started is cancelled
            await recv_until_true(lambda: not commander.goals)  # and forgotten once it ended


async def recv_until_true(predicate, timeout_s: float = 5.0) -> bool:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while not predicate():
        if loop.time() > deadline:
            raise TimeoutError("condition not met")
        await asyncio.sleep(0.02)
    return True


async def test_stop_publishes_the_estop_before_anything_else(bus):
    """The e-stop goes out before the transcript, whatever the confidence above the stop floor."""
    estops = bus.subscribe(keys.ESTOP, policy="fifo")
    transcripts = bus.subscribe(keys.VOICE_TRANSCRIPT, policy="fifo")
    order: list[str] = []

    async def watch(sub, name):
        await sub.recv(timeout_s=5)
        order.append(name)

    async with asyncio.TaskGroup() as tasks:
        commander = Commander(bus, settings(), now_ns, tasks)
        await asyncio.sleep(0.3)
        watchers = [tasks.create_task(watch(estops, "estop")), tasks.create_task(watch(transcripts, "transcript"))]
        await commander.heard("u1", heard("emergency stop", 0.3))
        await asyncio.gather(*watchers)
    assert order == ["estop", "transcript"]


async def test_an_unsure_command_waits_for_yes(bus):
    async with Goals(bus) as goals:
        prompts = bus.subscribe(keys.OPERATOR_PROMPT, policy="fifo")
        async with asyncio.TaskGroup() as tasks:
            commander = Commander(bus, settings(), now_ns, tasks)
            await asyncio.sleep(0.3)
            transcript = await commander.heard("u1", heard("grab the blue ball", 0.3))
            assert transcript.needs_confirmation
            asked = await prompts.recv(timeout_s=3)
            assert asked.needs_confirmation and asked.prompt.text == "the blue ball" and asked.prompt_id == "u1"
            await asyncio.sleep(0.5)
            assert goals.grasps == []  # nothing moves before the yes
            await commander.heard("u2", heard("yes", 0.9))
            await recv_until_true(lambda: goals.grasps)
            assert goals.grasps[0].prompt.text == "the blue ball"
            acted = await recv_until(prompts, lambda p: p.intent == "grasp" and not p.needs_confirmation)
            assert acted.prompt_id == "u1"
            await commander.heard("u3", heard("cancel", 0.9))
            await asyncio.wait_for(goals.cancelled.wait(), 5)


async def test_a_cancel_heard_while_the_goal_is_on_its_way_still_cancels_it(bus):
    """"Cancel" right after the command, before motion has accepted the goal (the voice goal
    was not among the running goals yet): the goal is cancelled the moment it is accepted."""
    async with Goals(bus) as goals:
        async with asyncio.TaskGroup() as tasks:
            commander = Commander(bus, settings(), now_ns, tasks)
            await asyncio.sleep(0.3)
            await commander.heard("u1", heard("grab the blue ball", 0.9))
            assert commander.goals.running == {} and len(commander.goals.sending) == 1  # sent from its task, not yet accepted
            await commander.heard("u2", heard("cancel", 0.9))
            await asyncio.wait_for(goals.cancelled.wait(), 5)
            assert [g.prompt.text for g in goals.grasps] == ["the blue ball"]
            await recv_until_true(lambda: not commander.goals)


async def test_no_or_a_late_yes_drops_the_unsure_command(bus):
    async with Goals(bus) as goals:
        prompts = bus.subscribe(keys.OPERATOR_PROMPT, policy="fifo")
        now = [0]
        async with asyncio.TaskGroup() as tasks:
            commander = Commander(bus, settings(confirm_timeout_s=5.0), lambda: now[0], tasks)
            await asyncio.sleep(0.3)
            await commander.heard("u1", heard("take the egg", 0.3))
            await commander.heard("u2", heard("no", 0.9))
            dropped = await recv_until(prompts, lambda p: p.intent == "cancel")
            assert dropped.prompt_id == "u1" and commander.pending is None
            await commander.heard("u3", heard("take the egg", 0.3))
            assert (await commander.heard("u4", heard("yes", 0.3))).needs_confirmation  # an unsure yes carries nothing out
            assert commander.pending is not None and commander.pending.prompt_id == "u3"
            now[0] = 6_000_000_000  # past the confirmation timeout
            await commander.expire()
            expired = await recv_until(prompts, lambda p: p.intent == "cancel")
            assert expired.prompt_id == "u3" and commander.pending is None
            await commander.heard("u5", heard("take the egg", 0.3))
            now[0] = 12_000_000_000
            assert not await commander.confirm(None)  # too late, even before expire() ran
            await commander.heard("u6", heard("yes", 0.9))  # nothing pending: nothing happens
            await asyncio.sleep(0.5)
            assert goals.grasps == []


async def test_release_needs_more_confidence_and_opens_the_gripper(bus):
    grips = bus.subscribe(keys.GRIPPER_COMMAND, policy="fifo")
    async with asyncio.TaskGroup() as tasks:
        commander = Commander(bus, settings(), now_ns, tasks)
        await asyncio.sleep(0.3)
        assert (await commander.heard("u1", heard("let go", 0.7))).needs_confirmation  # below release_confidence 0.75
        assert await drain(grips, 0.3) == []
        await commander.heard("u2", heard("let go", 0.9))
        command = await grips.recv(timeout_s=3)
        assert command.mode == "release" and command.command_id == "u2"


async def test_go_to_a_place_sends_a_navigation_goal_and_unknown_words_do_nothing(bus):
    async with Goals(bus) as goals:
        transcripts = bus.subscribe(keys.VOICE_TRANSCRIPT, policy="fifo")
        async with asyncio.TaskGroup() as tasks:
            commander = Commander(bus, settings(), now_ns, tasks)
            await asyncio.sleep(0.3)
            await commander.heard("u1", heard("go to the table", 0.9))
            await recv_until_true(lambda: goals.navigations)
            pose = goals.navigations[0].pose
            assert goals.navigations[0].mode == "pose" and (pose.x_m, pose.y_m, pose.yaw_rad) == (1.5, 0.5, 1.57)
            transcript = await commander.heard("u2", heard("and the you follow", 0.9))
            assert transcript.intent is None and commander.counts["ignored"] == 1
            assert [t.text for t in await drain(transcripts, 0.3)][-1] == "and the you follow"


# ------------------------------------------------------------------------------------ whisper
class _Segment:
    def __init__(self, text: str, avg_logprob: float, no_speech_prob: float) -> None:
        self.text, self.avg_logprob, self.no_speech_prob = text, avg_logprob, no_speech_prob


def _fake_faster_whisper(segments: list[_Segment]):
    """A stand-in for the faster_whisper package (no weights here): records what it is given."""
    import types

    module = types.ModuleType("faster_whisper")
    calls: dict = {}

    class WhisperModel:
        def __init__(self, path, **kwargs):
            calls["init"] = (path, kwargs)

        def transcribe(self, audio, **kwargs):
            calls["transcribe"] = (audio, kwargs)
            return iter(segments), None

    module.WhisperModel = WhisperModel
    return module, calls


def test_whisper_needs_a_converted_model_folder(tmp_path):
    from services.voice.recognizer import WhisperRecognizer

    with pytest.raises(RecognizerError, match="model.bin missing"):
        WhisperRecognizer(GRAMMAR, model_path=tmp_path)


def test_whisper_without_its_package_names_it(tmp_path, monkeypatch):
    from services.voice.recognizer import WhisperRecognizer

    (tmp_path / "model.bin").write_bytes(b"\0")
    monkeypatch.setitem(__import__("sys").modules, "faster_whisper", None)  # import fails
    with pytest.raises(RecognizerError, match="faster-whisper"):
        WhisperRecognizer(GRAMMAR, model_path=tmp_path)


def test_whisper_transcripts_are_checked_against_the_grammar(tmp_path, monkeypatch):
    from services.voice.recognizer import WhisperRecognizer

    (tmp_path / "model.bin").write_bytes(b"\0")
    module, calls = _fake_faster_whisper([_Segment(" Pick up the red cup.", -0.1, 0.02)])
    monkeypatch.setitem(__import__("sys").modules, "faster_whisper", module)
    recognizer = WhisperRecognizer(GRAMMAR, model_path=tmp_path)
    assert calls["init"] == (str(tmp_path), {"device": "cpu", "compute_type": "int8", "local_files_only": True})
    samples = (np.sin(np.arange(16000) / 5) * 16000).astype(np.int16)
    rec = recognizer.recognize(samples)
    audio, kwargs = calls["transcribe"]
    assert audio.dtype == np.float32 and np.abs(audio).max() <= 1.0 and kwargs["language"] == "en"
    assert "cup" in kwargs["initial_prompt"] and "purple" in kwargs["initial_prompt"]  # biased towards the commands
    assert rec.text == "pick up the red cup" and rec.grammar_match and rec.backend == "whisper"
    assert rec.confidence == pytest.approx(np.exp(-0.1) * 0.98)
    module2, _ = _fake_faster_whisper([_Segment("pick up the read cap", -0.1, 0.02)])
    monkeypatch.setitem(__import__("sys").modules, "faster_whisper", module2)
    off = WhisperRecognizer(GRAMMAR, model_path=tmp_path).recognize(samples)
    assert not off.grammar_match and off.confidence == pytest.approx(np.exp(-0.1) * 0.98 * 0.5)


def test_whisper_without_a_model_path_is_a_config_error():
    from common.errors import ConfigError
    from services.voice.service import make_recognizer

    with pytest.raises(ConfigError, match="whisper_model_path"):
        make_recognizer(VoiceSettings(recognizer="whisper"))
