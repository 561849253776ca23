"""The commands the robot understands: one grammar, written once here, that is both the
recognizer's JSGF (``to_jsgf``) and the check of what the recognizer returns (``matches``).

PocketSphinx's grammar search can end on a partial path ("pick up the red" for "pick up the red
cup") when the last word scores badly: a hypothesis is a sentence of the grammar only if
``matches`` says so, and the service treats anything else as unsure.

``parse`` is separate and tolerant: it reads an intent out of any text (a grammar sentence, the
free language model's fallback transcript, typed text) by its verbs and object words.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from functools import lru_cache

from common.errors import MobigraspError
from common.schemas import ObjectDescription, VoiceIntent
from common.schemas.operator import VoiceAction
from common.schemas.types import GripProfile


class GrammarError(MobigraspError):
    """A grammar that cannot be built: an unknown rule, or a word the dictionary lacks."""


# ------------------------------------------------------------------------------------ vocabulary
# The object words are the ones vision's text grounding understands (tests hold the two together).
COLOURS = ("red", "green", "blue", "yellow", "orange", "purple", "white", "black")
KINDS = ("cup", "mug", "can", "cube", "block", "box", "ball", "egg", "bottle", "object", "thing")
SIZES = ("big", "small", "large", "little", "biggest", "smallest")
POSITIONS_BEFORE = ("left", "right", "leftmost", "rightmost", "nearest", "closest", "farthest", "middle")
POSITIONS_AFTER = ("left", "right", "middle")  # "on the left", "in the middle"
MANNER: dict[str, GripProfile] = {"gently": "fragile", "carefully": "fragile", "firmly": "firm"}

# Verb phrases of each action, longest first where one is a prefix of another.
ACTIONS: dict[VoiceAction, tuple[str, ...]] = {
    "stop": ("emergency stop", "stop", "halt", "freeze"),
    "cancel": ("never mind", "cancel", "abort"),
    "bring": ("bring me", "give me", "hand me", "bring"),
    "release": ("put down", "put it down", "let go", "let it go", "drop it", "release", "open the gripper"),
    "goto": ("go to", "drive to"),
    "grasp": ("pick up", "grab", "take", "get", "lift", "fetch", "pick"),
    "confirm": ("yes", "yeah", "confirm", "correct", "go ahead", "do it", "okay"),
    "reject": ("no", "wrong", "not that one"),
}
"""Action -> its phrases. ``parse`` looks for them in this order: a stop anywhere in an utterance
is a stop, whatever else was said."""


# ------------------------------------------------------------------------------------ the grammar
@dataclass(frozen=True)
class Grammar:
    """Rules as alternatives of sequences; an item is a word, ``<rule>``, or ``[optional]`` of
    either written as a tuple ``("opt", item...)``."""

    rules: dict[str, tuple[tuple[object, ...], ...]]
    public: str = "command"
    name: str = "mobigrasp"
    places: tuple[str, ...] = field(default=())

    def words(self) -> set[str]:
        out: set[str] = set()

        def visit(item: object) -> None:
            if isinstance(item, tuple):
                for sub in item[1:]:
                    visit(sub)
            elif isinstance(item, str) and not item.startswith("<"):
                out.update(item.split())

        for alternatives in self.rules.values():
            for seq in alternatives:
                for item in seq:
                    visit(item)
        return out

    def to_jsgf(self) -> str:
        def item_text(item: object) -> str:
            if isinstance(item, tuple):
                return "[" + " ".join(item_text(i) for i in item[1:]) + "]"
            return str(item)

        lines = ["#JSGF V1.0;", f"grammar {self.name};"]
        for name, alternatives in self.rules.items():
            body = " | ".join(" ".join(item_text(i) for i in seq) for seq in alternatives)
            lines.append(f"{'public ' if name == self.public else ''}<{name}> = {body};")
        return "\n".join(lines) + "\n"

    def matches(self, text: str) -> bool:
        """Whether ``text`` is a whole sentence of the grammar."""
        tokens = tuple(words_of(text))
        return bool(tokens) and len(tokens) in self._ends(f"<{self.public}>", tokens, 0)

    def _ends(self, item: object, tokens: tuple[str, ...], start: int) -> set[int]:
        """Every position where ``item`` can end when it starts at ``start``."""
        if isinstance(item, tuple):  # optional sequence
            return {start} | self._seq_ends(item[1:], tokens, start)
        text = str(item)
        if text.startswith("<"):
            name = text[1:-1]
            if name not in self.rules:
                raise GrammarError(f"grammar rule <{name}> is used but not defined")
            return set().union(*(self._seq_ends(seq, tokens, start) for seq in self.rules[name]))
        words = text.split()
        return {start + len(words)} if tokens[start:start + len(words)] == tuple(words) else set()

    def _seq_ends(self, seq: tuple[object, ...], tokens: tuple[str, ...], start: int) -> set[int]:
        positions = {start}
        for item in seq:
            positions = set().union(*(self._ends(item, tokens, p) for p in positions)) if positions else set()
        return positions


def _alts(*phrases: str) -> tuple[tuple[object, ...], ...]:
    return tuple((p,) for p in phrases)


def command_grammar(places: tuple[str, ...] = ()) -> Grammar:
    """The robot's commands; ``places`` are the named places ``go to`` knows (one or more words
    each, every word in the recognizer's dictionary)."""
    rules: dict[str, tuple[tuple[object, ...], ...]] = {
        "command": (("<stop>",), ("<cancel>",), ("<grasp>",), ("<bring>",), ("<release>",), ("<confirm>",), ("<reject>",))
        + ((("<goto>",),) if places else ()),
        "stop": _alts(*ACTIONS["stop"]),
        "cancel": _alts("never mind", "cancel", "cancel that", "abort"),
        "grasp": (("<grasp_verb>", ("opt", "<manner>"), "<object>", ("opt", "<manner>")), ("pick", "<object>", "up")),
        # not "lift": heard for "let go" (a release) too often; "pick" is "pick <object> up"
        "grasp_verb": _alts("pick up", "grab", "take", "get", "fetch"),
        "bring": (("<bring_verb>", "<object>"),),
        "bring_verb": _alts("bring me", "give me", "hand me"),
        # not "drop it": in British voices it was heard for "grab the ..." at high confidence
        "release": _alts("put it down", "put down", "let go", "let it go", "release", "release it", "open the gripper"),
        "confirm": _alts("yes", "yeah", "yes please", "confirm", "correct", "go ahead", "do it", "okay"),
        "reject": _alts("no", "wrong", "not that one"),
        "manner": _alts(*MANNER),
        "object": (("<det>", ("opt", "<size>"), ("opt", "<colour>"), "<kind>", ("opt", "<after>")),
                   ("<det>", "<before>", ("opt", "<colour>"), "<kind>")),
        "det": _alts("the", "a", "that", "this"),
        "size": _alts(*SIZES),
        "colour": _alts(*COLOURS),
        "kind": _alts(*KINDS),
        "before": _alts(*POSITIONS_BEFORE),
        "after": _alts("on the left", "on the right", "in the middle"),
    }
    if places:
        rules["goto"] = (("<goto_verb>", ("opt", "the"), "<place>"),)
        rules["goto_verb"] = _alts(*ACTIONS["goto"])
        rules["place"] = _alts(*places)
    return Grammar(rules=rules, places=tuple(places))


# ------------------------------------------------------------------------------------ parsing
def words_of(text: str) -> list[str]:
    """Lower-case words; a recognizer's alternate-pronunciation marks (``can(2)``) and fillers
    (``<sil>``, ``[noise]``) dropped."""
    text = re.sub(r"<[^>]*>|\[[^\]]*\]|\(\d+\)", " ", text.lower())
    return re.findall(r"[a-z]+", text)


def _find(words: list[str], phrase: str) -> int:
    """Index of ``phrase`` (one or more words) in ``words``; -1 if absent."""
    p = phrase.split()
    for i in range(len(words) - len(p) + 1):
        if words[i:i + len(p)] == p:
            return i
    return -1


def describe(words: list[str]) -> ObjectDescription | None:
    """The object named by ``words``: kind, colour, size and position words (None if none)."""
    def first(vocab: tuple[str, ...]) -> str | None:
        return next((w for w in words if w in vocab), None)

    description = ObjectDescription(kind=first(KINDS), colour=first(COLOURS), size=first(SIZES), position=first(POSITIONS_BEFORE))
    return description if any((description.kind, description.colour, description.size, description.position)) else None


@lru_cache(maxsize=1024)
def _parse(text: str, places: tuple[str, ...]) -> VoiceIntent | None:
    words = words_of(text)
    if not words:
        return None
    for action, phrases in ACTIONS.items():
        hits = [(_find(words, p), p) for p in phrases]
        hits = [(i, p) for i, p in hits if i >= 0]
        if not hits:
            continue
        i, phrase = min(hits)
        rest = words[i + len(phrase.split()):]
        profile: GripProfile = next((MANNER[w] for w in words if w in MANNER), "normal")
        if action == "goto":
            tail = " ".join(w for w in rest if w != "the")
            place = next((p for p in places if p == tail), None)
            if place is not None:
                return VoiceIntent(action="goto", place=place)
            obj = describe(rest)
            return VoiceIntent(action="goto", object=obj) if obj else None
        if action in ("grasp", "bring"):
            obj = describe(rest if action == "bring" else words)
            if obj is None:
                continue  # "get" / "take" without an object is no command: look further
            return VoiceIntent(action=action, object=obj, profile=profile)
        if action == "release":
            return VoiceIntent(action="release", object=describe(words))
        return VoiceIntent(action=action)
    return None


def parse(text: str, places: tuple[str, ...] = ()) -> VoiceIntent | None:
    """The intent in ``text`` (None: no command in it). Tolerant of words around the command and
    of text that is no grammar sentence (the language model's fallback, typed text)."""
    return _parse(text, tuple(places))
