"""CLIP's byte-level BPE tokenizer, written for mobigrasp, reading OpenAI's merges file
(``bpe_simple_vocab_16e6.txt.gz``, released with the weights) by path.

Text is unescaped (HTML entities), NFC-normalized, its curly quotes straightened,
whitespace-collapsed and lower-cased, split into words, digits and punctuation runs, mapped byte
by byte to printable characters, and merged by rank. Ids: the 256 byte characters, the same with
the end-of-word mark ``</w>``, one per merge, then ``<|startoftext|>`` and ``<|endoftext|>``.
Differences from OpenAI's: of ``ftfy``'s repairs only NFC and quote straightening (no mojibake,
ligature or full-width repair), and "number" means a decimal digit (Python's ``\\d``) where
OpenAI's pattern takes any Unicode number. Prompts for a robot ("the red cup") are unaffected.
"""

from __future__ import annotations

import gzip
import html
import re
import unicodedata
from functools import lru_cache
from pathlib import Path

import torch

from common.errors import ConfigError

MERGES = 49152 - 256 - 2  # the released vocabulary: 49408 ids
SOT, EOT = "<|startoftext|>", "<|endoftext|>"
_QUOTES = str.maketrans({"\u2018": "'", "\u2019": "'", "\u201c": '"', "\u201d": '"'})
_WORDS = re.compile(r"<\|startoftext\|>|<\|endoftext\|>|'s|'t|'re|'ve|'m|'ll|'d|[^\W\d_]+|\d|(?:[^\s\w]|_)+", re.IGNORECASE)


@lru_cache(maxsize=1)
def byte_alphabet() -> dict[int, str]:
    """Each byte as one printable character: printable Latin-1 bytes as themselves, the others
    (controls, space) shifted above U+0100. The order of the entries is the order of the first
    512 ids: the printable bytes, then the shifted ones."""
    keep = [*range(ord("!"), ord("~") + 1), *range(ord("¡"), ord("¬") + 1), *range(ord("®"), ord("ÿ") + 1)]
    rest = [b for b in range(256) if b not in keep]
    return {**{b: chr(b) for b in keep}, **{b: chr(256 + i) for i, b in enumerate(rest)}}


class Tokenizer:
    def __init__(self, merges_path: Path) -> None:
        path = Path(merges_path)
        if not path.is_file():
            raise ConfigError(f"grounder_vocab: no such file {path} (CLIP's bpe_simple_vocab_16e6.txt.gz)")
        try:
            lines = gzip.open(path).read().decode("utf-8").split("\n")[1 : MERGES + 1]
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{path} is not CLIP's gzipped merges file: {exc}") from exc
        merges = [tuple(line.split()) for line in lines]
        if len(merges) != MERGES or any(len(m) != 2 for m in merges):
            raise ConfigError(f"{path} is not CLIP's merges file: expected {MERGES} merge pairs")
        chars = list(byte_alphabet().values())
        vocab = chars + [c + "</w>" for c in chars] + ["".join(m) for m in merges] + [SOT, EOT]
        self.ids = {token: i for i, token in enumerate(vocab)}
        self.ranks = {m: i for i, m in enumerate(merges)}
        self.sot, self.eot = self.ids[SOT], self.ids[EOT]
        self._cache: dict[str, list[str]] = {}

    def _bpe(self, word: str) -> list[str]:
        if word in (SOT, EOT):
            return [word]
        if word in self._cache:
            return self._cache[word]
        parts = [*word[:-1], word[-1] + "</w>"]
        while len(parts) > 1:
            pairs = {(a, b) for a, b in zip(parts, parts[1:])}
            best = min(pairs, key=lambda p: self.ranks.get(p, MERGES))
            if best not in self.ranks:
                break
            merged, i = [], 0
            while i < len(parts):
                if i + 1 < len(parts) and (parts[i], parts[i + 1]) == best:
                    merged.append(parts[i] + parts[i + 1])
                    i += 2
                else:
                    merged.append(parts[i])
                    i += 1
            parts = merged
        self._cache[word] = parts
        return parts

    def encode(self, text: str) -> list[int]:
        text = unicodedata.normalize("NFC", html.unescape(html.unescape(text))).translate(_QUOTES)
        text = re.sub(r"\s+", " ", text).strip().lower()
        alphabet = byte_alphabet()
        out: list[int] = []
        for word in _WORDS.findall(text):
            out.extend(self.ids[t] for t in self._bpe("".join(alphabet[b] for b in word.encode("utf-8"))))
        return out

    def __call__(self, texts: list[str], context_length: int = 77) -> torch.Tensor:
        """(len(texts), context_length) ids: ``<sot> tokens <eot>`` then zeros; too long a text is
        cut and ends with ``<eot>``."""
        rows = torch.zeros(len(texts), context_length, dtype=torch.long)
        for i, text in enumerate(texts):
            ids = [self.sot, *self.encode(text), self.eot]
            if len(ids) > context_length:
                ids = ids[: context_length - 1] + [self.eot]
            rows[i, : len(ids)] = torch.tensor(ids)
        return rows
