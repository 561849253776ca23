"""Speech recognition behind one interface: an utterance's samples in, a ``Recognition`` out.

``pocketsphinx`` is the embedded default: its PyPI wheel ships the US English acoustic model,
dictionary and language model, so it needs no download. It decodes with the command grammar
first; a hypothesis that is no whole sentence of the grammar (the grammar search can end on a
partial path) is decoded again with the free language model, whose text ``grammar.parse`` still
reads, at a lower confidence. ``whisper`` (faster-whisper, CTranslate2 weights by path) plugs in
behind the same interface.

Both are blocking and CPU-heavy: the service calls them in a worker thread.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from common.errors import MobigraspError
from services.voice.grammar import Grammar, words_of


class RecognizerError(MobigraspError, RuntimeError):
    """A recognizer that cannot be set up (a missing package, model file or dictionary word) or
    samples it cannot take; the message names what."""


@dataclass(frozen=True)
class Recognition:
    """One utterance's transcript. ``confidence`` in [0, 1]; ``grammar_match``: the text is a whole
    sentence of the command grammar; ``words``: each word with its posterior probability."""

    text: str
    confidence: float
    backend: str
    grammar_match: bool
    words: tuple[tuple[str, float], ...] = ()
    decode_s: float = 0.0


class Recognizer(Protocol):
    name: str
    sample_rate_hz: int

    def recognize(self, samples: np.ndarray) -> Recognition:
        """Transcribe one utterance: int16 mono samples at ``sample_rate_hz``."""


RECOGNIZERS = {"pocketsphinx": "services.voice.recognizer:PocketSphinxRecognizer", "whisper": "services.voice.recognizer:WhisperRecognizer"}
"""Recognizer name -> ``module:Class``: ``pocketsphinx`` is the embedded default, ``whisper`` needs weights."""

EXTRA_PRONUNCIATIONS = {
    "leftmost": "L EH F T M OW S T", "rightmost": "R AY T M OW S T",
    # British and non-rhotic variants CMUdict (US English) lacks: the LOT vowel, final schwa,
    # the GOAT diphthong. Measured on the synthesized corpus: 35 -> 40 of 90 commands right in
    # the British and Caribbean voices, 80 -> 81 of 90 in the US ones.
    "stop(2)": "S T AO P", "block(2)": "B L AO K", "box(2)": "B AO K S", "bottle(2)": "B AO T AH L",
    "never(2)": "N EH V AH", "yellow(2)": "Y EH L AH", "orange(3)": "AA R IH N JH", "halt(2)": "HH AA L T",
    "go(2)": "G AH OW", "no(2)": "N AH OW", "home(2)": "HH AH OW M", "biggest(2)": "B IH G IH S T",
    "smallest(2)": "S M AO L IH S T", "cancel(2)": "K AE N S EH L", "release(2)": "R IH L IY S", "farthest(2)": "F AA DH IH S T",
}
"""Pronunciations added to the dictionary where it lacks them: grammar words CMUdict does not
have, and accent variants (``word(2)``) of words it has."""

OUT_OF_GRAMMAR_SCALE = 0.5
"""A transcript that is no grammar sentence keeps at most this share of its confidence."""


def _check_samples(samples: np.ndarray) -> np.ndarray:
    if not isinstance(samples, np.ndarray) or samples.ndim != 1 or samples.dtype != np.int16:
        raise RecognizerError(f"a recognizer takes 1-D int16 samples, got {getattr(samples, 'dtype', type(samples))} "
                              f"with shape {getattr(samples, 'shape', None)}")
    return samples


class PocketSphinxRecognizer:
    """CMU PocketSphinx 5 with the command grammar, and its language model as the fallback.

    ``decoder_options`` go to PocketSphinx's ``Config`` as they are (``beam``, ``cmn``...).
    ``noise_floor_dbfs``: white noise at this level is added before decoding (seeded, so a decode
    is repeatable). Synthetic or gated audio with stretches of digital silence throws the acoustic
    front end's normalization off (measured: 55 % of synthesized commands right without, 88 %
    with a -50 dBFS floor); a real microphone's own noise is at or above it.
    """

    name = "pocketsphinx"
    sample_rate_hz = 16000

    def __init__(self, grammar: Grammar, *, model_dir: str | Path | None = None, dictionary: str | Path | None = None,
                 language_model: bool = True, noise_floor_dbfs: float | None = -50.0, **decoder_options: object) -> None:
        try:
            from pocketsphinx import Decoder, get_model_path
        except ImportError as exc:
            raise RecognizerError(f"the pocketsphinx recognizer needs the pocketsphinx package ({exc})") from exc
        options: dict[str, object] = {"loglevel": "FATAL", **decoder_options}
        if model_dir is not None:
            model = Path(model_dir)
            if not (model / "mdef").exists():
                raise RecognizerError(f"no PocketSphinx acoustic model in {model} (mdef missing)")
            options["hmm"] = str(model)
        if dictionary is not None:
            if not Path(dictionary).exists():
                raise RecognizerError(f"no pronunciation dictionary at {dictionary}")
            options["dict"] = str(dictionary)
        if not language_model:
            options["lm"] = None
        try:
            self.decoder = Decoder(**options)
        except (RuntimeError, ValueError, KeyError) as exc:
            raise RecognizerError(f"PocketSphinx could not start (model {options.get('hmm', get_model_path())}): {exc}") from exc
        words = grammar.words()
        for word, phones in EXTRA_PRONUNCIATIONS.items():  # "stop(2)": a second pronunciation of "stop"
            if word.split("(")[0] in words and self.decoder.lookup_word(word) is None:
                self.decoder.add_word(word, phones, True)
        missing = sorted(w for w in words if self.decoder.lookup_word(w) is None)
        if missing:
            raise RecognizerError(f"the pronunciation dictionary lacks the grammar words {missing}: add them or rename the places")
        self.grammar = grammar
        self.lm_search = self.decoder.current_search() if language_model else None
        self.decoder.add_jsgf_string("commands", grammar.to_jsgf())
        self.noise_floor_dbfs = noise_floor_dbfs

    def _decode(self, search: str, pcm: bytes) -> tuple[str, float, tuple[tuple[str, float], ...]]:
        d = self.decoder
        d.activate_search(search)
        d.start_utt()
        d.process_raw(pcm, full_utt=True)
        d.end_utt()
        hyp = d.hyp()
        if hyp is None or not hyp.hypstr.strip():
            return "", 0.0, ()
        words = tuple((w, float(s.prob)) for s in d.seg() if (w := " ".join(words_of(s.word))))
        return " ".join(words_of(hyp.hypstr)), float(hyp.prob), words

    def recognize(self, samples: np.ndarray) -> Recognition:
        samples = _check_samples(samples)
        t0 = time.perf_counter()
        if len(samples) < self.sample_rate_hz // 10:  # under 0.1 s: no word fits (and the decoder needs a frame)
            return Recognition(text="", confidence=0.0, backend=self.name, grammar_match=False)
        x = samples.astype(np.float64)
        if self.noise_floor_dbfs is not None:
            x = x + np.random.default_rng(len(x)).standard_normal(len(x)) * (32768.0 * 10 ** (self.noise_floor_dbfs / 20))
        pcm = np.clip(x, -32768, 32767).astype("<i2").tobytes()
        text, _, words = self._decode("commands", pcm)
        match = self.grammar.matches(text)
        confidence = _confidence(words)
        if not match and self.lm_search is not None:
            lm_text, _, lm_words = self._decode(self.lm_search, pcm)
            if lm_text and self.grammar.matches(lm_text):
                text, words, match, confidence = lm_text, lm_words, True, _confidence(lm_words)
            elif lm_text:
                # keep the grammar's partial path if the free model heard no more of a command
                text, words, confidence = lm_text, lm_words, _confidence(lm_words)
        if not match:
            confidence *= OUT_OF_GRAMMAR_SCALE
        return Recognition(text=text, confidence=confidence, backend=self.name, grammar_match=match, words=words,
                           decode_s=time.perf_counter() - t0)


FUNCTION_WORDS = frozenset({"the", "a", "that", "this", "me", "it", "on", "in", "to"})


def _confidence(words: tuple[tuple[str, float], ...]) -> float:
    """The weakest content word's posterior: a grammar search scores most of its words near 1,
    and one shaky colour or kind is what tells a guess (on the synthesized corpus this ranked right
    against wrong transcripts better than the utterance posterior or the mean: AUC 0.88 vs 0.86)."""
    content = [p for w, p in words if w not in FUNCTION_WORDS] or [p for _, p in words]
    return float(min(1.0, max(0.0, min(content)))) if content else 0.0


class WhisperRecognizer:
    """Whisper through faster-whisper (CTranslate2): ``model_path`` is a converted model folder
    (``model.bin``, ``config.json``, ``tokenizer.json``, ``vocabulary.*``), never downloaded.

    The grammar's words go in as the initial prompt, which biases Whisper's decoding towards the
    commands; the transcript is then checked against the grammar like PocketSphinx's. Confidence
    is the mean token probability times the probability that the segment is speech.
    """

    name = "whisper"
    sample_rate_hz = 16000

    def __init__(self, grammar: Grammar, *, model_path: str | Path, device: str = "cpu", compute_type: str = "int8",
                 beam_size: int = 3) -> None:
        path = Path(model_path)
        if not (path / "model.bin").exists():
            raise RecognizerError(f"no CTranslate2 Whisper model in {path} (model.bin missing); convert one with "
                                  f"ct2-transformers-converter and give its folder as whisper_model_path")
        try:
            from faster_whisper import WhisperModel
        except ImportError as exc:
            raise RecognizerError(f"the whisper recognizer needs the faster-whisper package ({exc}); "
                                  f"install mobigrasp[whisper]") from exc
        self.model = WhisperModel(str(path), device=device, compute_type=compute_type, local_files_only=True)
        self.grammar = grammar
        self.beam_size = beam_size
        self.prompt = "Robot commands: " + ", ".join(sorted(grammar.words())) + "."

    def recognize(self, samples: np.ndarray) -> Recognition:
        samples = _check_samples(samples)
        t0 = time.perf_counter()
        segments, _ = self.model.transcribe(samples.astype(np.float32) / 32768.0, language="en", beam_size=self.beam_size,
                                            initial_prompt=self.prompt, vad_filter=False, condition_on_previous_text=False)
        segments = list(segments)
        text = " ".join(words_of(" ".join(s.text for s in segments)))
        if not segments or not text:
            return Recognition(text="", confidence=0.0, backend=self.name, grammar_match=False, decode_s=time.perf_counter() - t0)
        token_p = float(np.mean([math.exp(s.avg_logprob) for s in segments]))
        speech_p = float(np.mean([1.0 - s.no_speech_prob for s in segments]))
        match = self.grammar.matches(text)
        confidence = token_p * speech_p * (1.0 if match else OUT_OF_GRAMMAR_SCALE)
        return Recognition(text=text, confidence=min(1.0, confidence), backend=self.name, grammar_match=match,
                           decode_s=time.perf_counter() - t0)
