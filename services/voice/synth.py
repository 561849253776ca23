"""Spoken commands made on this machine: espeak-ng speaks, sox converts and makes the background
noise. For the tests, ``bench/voice.py`` and the demo (which speaks its command to the robot).

Debian's ``espeak-ng`` and ``sox`` packages (``deploy/setup`` installs both).
"""

from __future__ import annotations

import shutil
import subprocess
from functools import lru_cache

import numpy as np

from services.voice.audio import AudioError

VOICES = ("en-us", "en-us+f2", "en-gb", "en-us+m3", "en-gb-x-rp+f4", "en-029+f3")
"""espeak-ng voices of the test and benchmark corpus: accents and male/female variants."""

NOISES = ("whitenoise", "pinknoise", "brownnoise")


def _tool(name: str) -> str:
    path = shutil.which(name)
    if path is None:
        raise AudioError(f"{name} is not installed (Debian package {'espeak-ng' if name == 'espeak-ng' else 'sox'}; deploy/setup installs it)")
    return path


def _run(cmd: list[str], data: bytes | None = None) -> bytes:
    try:
        return subprocess.run(cmd, input=data, capture_output=True, check=True, timeout=30).stdout
    except subprocess.CalledProcessError as exc:
        raise AudioError(f"{cmd[0]} failed ({exc.returncode}): {exc.stderr.decode(errors='replace').strip()}") from exc


@lru_cache(maxsize=512)
def synthesize(text: str, voice: str = "en-us", speed_wpm: int = 150, sample_rate_hz: int = 16000) -> np.ndarray:
    """``text`` spoken by espeak-ng: int16 mono samples at ``sample_rate_hz`` (read-only)."""
    wav = _run([_tool("espeak-ng"), "-v", voice, "-s", str(speed_wpm), "--stdout", text])
    raw = _run([_tool("sox"), "-t", "wav", "-", "-t", "raw", "-r", str(sample_rate_hz), "-c", "1", "-b", "16", "-e", "signed", "-"], wav)
    samples = np.frombuffer(raw, dtype="<i2").astype(np.int16)
    samples.flags.writeable = False
    return samples


@lru_cache(maxsize=64)
def noise(kind: str, seconds: float, sample_rate_hz: int = 16000, seed: int = 0) -> np.ndarray:
    """sox's ``synth`` noise (``whitenoise``, ``pinknoise``, ``brownnoise``), unit RMS, float64."""
    if kind not in NOISES:
        raise AudioError(f"unknown noise {kind!r}: one of {NOISES}")
    raw = _run([_tool("sox"), "-R", "-n", "-t", "raw", "-r", str(sample_rate_hz), "-c", "1", "-b", "16", "-e", "signed", "-",
                "synth", f"{seconds:.3f}", kind, "vol", "0.5"])
    x = np.frombuffer(raw, dtype="<i2").astype(np.float64)
    if seed:  # sox -R is repeatable; other seeds circularly shift the same noise
        x = np.roll(x, int(seed * 7919) % max(1, len(x)))
    x = x - x.mean()
    return x / max(float(np.sqrt(np.mean(x * x))), 1e-9)


def with_noise(speech: np.ndarray, snr_db: float | None, kind: str = "pinknoise", *, lead_s: float = 0.5,
               tail_s: float = 0.5, seed: int = 0, sample_rate_hz: int = 16000) -> np.ndarray:
    """``speech`` with ``lead_s`` before and ``tail_s`` after it, in background noise ``snr_db``
    below the speech's active level (None: digital silence around it)."""
    lead, tail = int(lead_s * sample_rate_hz), int(tail_s * sample_rate_hz)
    x = np.concatenate([np.zeros(lead), speech.astype(np.float64), np.zeros(tail)])
    if snr_db is not None:
        active = np.abs(speech.astype(np.float64)) > 0.02 * 32768
        level = float(np.sqrt(np.mean(speech[active].astype(np.float64) ** 2))) if active.any() else 1000.0
        n = noise(kind, len(x) / sample_rate_hz + 0.01, sample_rate_hz, seed)[:len(x)]
        x[:len(n)] += n * level * 10 ** (-snr_db / 20)
    return np.clip(x, -32768, 32767).astype(np.int16)
