"""The voice service's audio input and utterance segmentation: WAV reading, resampling, the file,
microphone and bus sources (no sound card: PortAudio's callback is driven by hand), and the VAD on
speech synthesized by espeak-ng with noise added."""

from __future__ import annotations

import asyncio
import functools
import logging
import shutil
import struct
import subprocess
import sys
import threading
import types
import wave
from pathlib import Path

import numpy as np
import pytest

from common.bus import keys
from common.bus.keys import InvalidKeyError
from common.errors import ConfigError
from common.schemas import AudioChunk
from services.voice.audio import (
    AudioBlock,
    AudioError,
    BusAudioSource,
    MicrophoneSource,
    WavFileSource,
    read_wav,
    resample,
    to_int16,
)
from services.voice.vad import Utterance, UtteranceSegmenter, VadSettings

RATE_HZ = 16000
NS_PER_SAMPLE = 1_000_000_000 // RATE_HZ  # 62500 ns: stamps at 16 kHz are exact integers
TOLERANCE_NS = 150_000_000
rng = np.random.default_rng(7)


# ------------------------------------------------------------------------------------ helpers
def _write_wav(path: Path, frames: bytes, width: int, channels: int = 1, rate_hz: int = RATE_HZ) -> Path:
    with wave.open(str(path), "wb") as w:
        w.setnchannels(channels)
        w.setsampwidth(width)
        w.setframerate(rate_hz)
        w.writeframes(frames)
    return path


def _riff(tag: int, bits: int, data: bytes, channels: int = 1, rate_hz: int = RATE_HZ, extensible_of: int | None = None) -> bytes:
    """A WAV file by hand, for the formats the stdlib writer cannot make."""
    align = channels * ((bits + 7) // 8)
    fmt = struct.pack("<HHLLHH", tag, channels, rate_hz, rate_hz * align, align, bits)
    if extensible_of is not None:
        guid = struct.pack("<H", extensible_of) + b"\x00\x00\x00\x00\x10\x00\x80\x00\x00\xaa\x00\x38\x9b\x71"
        fmt += struct.pack("<HHL", 22, bits, 0x4) + guid
    body = b"WAVE" + b"fmt " + struct.pack("<L", len(fmt)) + fmt + b"data" + struct.pack("<L", len(data)) + data
    return b"RIFF" + struct.pack("<L", len(body)) + body


def _int24(values: np.ndarray) -> bytes:
    """int32 values in 24-bit range as little-endian 3-byte PCM."""
    return np.asarray(values, "<i4").view(np.uint8).reshape(-1, 4)[:, :3].tobytes()


def _blocks(x: np.ndarray, block_len: int, t0_ns: int = 0, ptt: bool | None = None) -> list[AudioBlock]:
    return [AudioBlock(x[o : o + block_len], RATE_HZ, t0_ns + o * NS_PER_SAMPLE, ptt) for o in range(0, x.shape[0], block_len)]


def _segment(x: np.ndarray, block_len: int = 320, settings: VadSettings = VadSettings()) -> list[Utterance]:
    """Every utterance of ``x`` (stamped from 0 ns), the end-of-stream one included."""
    seg = UtteranceSegmenter(settings)
    out = [u for block in _blocks(x, block_len) for u in seg.feed(block)]
    last = seg.flush()
    return out + ([last] if last is not None else [])


def _noise(n: int, rms: float, seed: int = 0) -> np.ndarray:
    """White Gaussian noise, the same for the same arguments whatever ran before."""
    return np.random.default_rng(seed).normal(0.0, rms, n)


def _pcm(x: np.ndarray) -> np.ndarray:
    return np.clip(np.round(x), -32768, 32767).astype(np.int16)


needs_espeak = pytest.mark.skipif(shutil.which("espeak-ng") is None or shutil.which("sox") is None, reason="needs espeak-ng and sox")


@functools.lru_cache(maxsize=None)
def _speech(text: str) -> np.ndarray:
    """``text`` spoken by espeak-ng at 16 kHz, trimmed to its first and last sample above 2 % of
    the peak: the clip's true speech boundaries are then its ends."""
    wav = subprocess.run(["espeak-ng", "-v", "en-us", "-s", "150", "--stdout", text], capture_output=True, check=True).stdout
    raw = subprocess.run(
        ["sox", "-t", "wav", "-", "-t", "raw", "-r", str(RATE_HZ), "-c", "1", "-b", "16", "-e", "signed", "-"],
        input=wav, capture_output=True, check=True,
    ).stdout
    x = np.frombuffer(raw, "<i2")
    loud = np.flatnonzero(np.abs(x.astype(np.int32)) > 0.02 * np.abs(x.astype(np.int32)).max())
    return x[loud[0] : loud[-1] + 1].copy()


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.asarray(x, np.float64) ** 2)))


def _two_commands() -> tuple[np.ndarray, list[tuple[int, int]]]:
    """0.5 s lead, command, 1.0 s silence, command, 0.5 s tail, white noise 20 dB below the
    speech; and each command's true (start, end) in samples."""
    a, b = _speech("pick up the red ball"), _speech("bring it to the kitchen table")
    lead, gap = RATE_HZ // 2, RATE_HZ
    clean = np.concatenate([np.zeros(lead), a, np.zeros(gap), b, np.zeros(lead)])
    speech_rms = _rms(np.concatenate([a, b]))
    noisy = _pcm(clean + _noise(clean.shape[0], speech_rms / 10))
    start_b = lead + a.shape[0] + gap
    return noisy, [(lead, lead + a.shape[0]), (start_b, start_b + b.shape[0])]


# ----------------------------------------------------------------------------------- read_wav
def test_read_wav_16_bit_is_exact(tmp_path: Path) -> None:
    ref = rng.integers(-32768, 32768, 1000).astype(np.int16)
    ref[:2] = (-32768, 32767)
    samples, rate_hz = read_wav(_write_wav(tmp_path / "a.wav", ref.astype("<i2").tobytes(), 2))
    assert rate_hz == RATE_HZ and samples.dtype == np.int16
    np.testing.assert_array_equal(samples, ref)


def test_read_wav_8_bit_unsigned_is_scaled_to_16_bit(tmp_path: Path) -> None:
    ref8 = np.arange(256, dtype=np.uint8)  # 128 is zero
    samples, _ = read_wav(_write_wav(tmp_path / "a.wav", ref8.tobytes(), 1))
    np.testing.assert_array_equal(samples, (ref8.astype(np.int32) - 128) * 256)


@pytest.mark.parametrize("width", [3, 4])
def test_read_wav_24_and_32_bit_round_to_within_one_lsb(tmp_path: Path, width: int) -> None:
    ref = rng.integers(-32768, 32767, 1000)
    shift = 8 * (width - 2)
    wide = (ref << shift) + rng.integers(0, 1 << shift, ref.shape[0])  # random bits below 16-bit
    data = _int24(wide) if width == 3 else wide.astype("<i4").tobytes()
    samples, _ = read_wav(_write_wav(tmp_path / "a.wav", data, width))
    assert np.abs(samples.astype(np.int32) - ref).max() <= 1


def test_read_wav_mixes_stereo_down_to_the_mean(tmp_path: Path) -> None:
    left = rng.integers(-20000, 20000, 500)
    right = rng.integers(-20000, 20000, 500)
    frames = np.stack([left, right], axis=1).astype("<i2").tobytes()
    samples, _ = read_wav(_write_wav(tmp_path / "s.wav", frames, 2, channels=2))
    assert samples.shape == (500,)
    assert np.abs(samples - (left + right) / 2).max() <= 0.5


def test_read_wav_reads_extensible_24_bit(tmp_path: Path) -> None:
    ref = rng.integers(-32768, 32767, 300)
    path = tmp_path / "x.wav"
    path.write_bytes(_riff(0xFFFE, 24, _int24(ref << 8), extensible_of=1))
    samples, _ = read_wav(path)
    np.testing.assert_array_equal(samples, ref)


@pytest.mark.parametrize(
    ("content", "problem"),
    [
        (None, "no such file"),
        (b"ID3\x03 this is an mp3, not a wav", "not a WAV"),
        (_riff(1, 16, b"\x00\x00" * 10)[:30], "truncated header"),
        (_riff(1, 16, b""), "zero-length"),
        (_riff(1, 16, b"\x00\x00" * 10, rate_hz=96000), "96000 Hz is outside 8000..48000"),
        (_riff(3, 32, b"\x00" * 40), "compressed or non-PCM"),
        (_riff(0xFFFE, 32, b"\x00" * 40, extensible_of=3), "non-PCM format \\(unknown format: 3\\)"),
        (_riff(1, 40, b"\x00" * 50), "unsupported sample width of 40 bits"),
    ],
)
def test_read_wav_names_the_path_and_the_problem(tmp_path: Path, content: bytes | None, problem: str) -> None:
    path = tmp_path / "bad.wav"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(AudioError, match=problem) as info:
        read_wav(path)
    assert str(path) in str(info.value) and info.value.source == str(path)


# ----------------------------------------------------------------------------------- resample
def _peak_hz(x: np.ndarray, rate_hz: int) -> float:
    spectrum = np.abs(np.fft.rfft(x * np.hanning(x.shape[0])))
    return float(np.fft.rfftfreq(x.shape[0], 1.0 / rate_hz)[np.argmax(spectrum)])


def test_resample_keeps_a_1khz_sine_frequency_and_amplitude() -> None:
    t = np.arange(44100) / 44100
    out = resample(_pcm(10000 * np.sin(2 * np.pi * 1000 * t)), 44100, 16000)
    assert out.dtype == np.int16 and out.shape == (16000,)
    assert abs(_peak_hz(out, 16000) - 1000.0) <= 16000 / out.shape[0]  # within one bin
    middle = out[1000:-1000]  # away from the filter's edge effects
    assert np.sqrt(2) * _rms(middle) == pytest.approx(10000, rel=0.10)


def test_resample_attenuates_what_would_alias() -> None:
    t = np.arange(48000) / 48000
    tone = _pcm(10000 * np.sin(2 * np.pi * 7000 * t))  # above 8 kHz's Nyquist: would fold to 1 kHz
    out = resample(tone, 48000, 8000)
    attenuation_db = 20 * np.log10(_rms(tone) / _rms(out[200:-200]))
    assert attenuation_db >= 20.0


@pytest.mark.parametrize(("n", "src_hz", "dst_hz"), [(44100, 44100, 16000), (4800, 48000, 16000), (1000, 8000, 16000), (333, 22050, 16000)])
def test_resample_scales_the_length_by_the_ratio(n: int, src_hz: int, dst_hz: int) -> None:
    out = resample(rng.integers(-1000, 1000, n).astype(np.int16), src_hz, dst_hz)
    assert out.shape == (round(n * dst_hz / src_hz),) and out.dtype == np.int16


def test_resample_is_the_identity_at_equal_rates_and_to_int16_clips() -> None:
    x = rng.integers(-32768, 32767, 100).astype(np.int16)
    np.testing.assert_array_equal(resample(x, 16000, 16000), x)
    np.testing.assert_array_equal(to_int16(np.array([-2.0, -1.0, 0.0, 0.5, 1.0, 3.0])), [-32767, -32767, 0, 16384, 32767, 32767])
    assert to_int16(x) is x
    with pytest.raises(AudioError, match="int32"):
        to_int16(np.zeros(3, np.int32))


# ------------------------------------------------------------------------------ WavFileSource
async def test_wav_file_source_covers_the_file_with_stamped_blocks(tmp_path: Path) -> None:
    ref = rng.integers(-32768, 32767, 1000).astype(np.int16)
    path = _write_wav(tmp_path / "a.wav", ref.tobytes(), 2)
    source = WavFileSource(path, block_ms=20.0, now_ns=lambda: 5_000_000_000, push_to_talk=True)
    await source.open()
    blocks = [b async for b in source.blocks()]
    await source.close()
    assert [b.samples.shape[0] for b in blocks] == [320, 320, 320, 40]
    np.testing.assert_array_equal(np.concatenate([b.samples for b in blocks]), ref)
    assert [b.stamp_ns for b in blocks] == [5_000_000_000 + i * 20_000_000 for i in range(4)]
    assert [b.push_to_talk for b in blocks] == [True, True, True, False]


async def test_wav_file_source_open_reports_a_missing_file(tmp_path: Path) -> None:
    with pytest.raises(AudioError, match="no such file"):
        await WavFileSource(tmp_path / "none.wav").open()


# ---------------------------------------------------------------------------- MicrophoneSource
class _FakeStream:
    """Stands in for ``sounddevice.InputStream``: records its settings and its lifecycle."""

    made: list["_FakeStream"] = []

    def __init__(self, **kwargs: object) -> None:
        self.kwargs = kwargs
        self.started = self.stopped = self.closed = False
        _FakeStream.made.append(self)

    def start(self) -> None:
        self.started = True

    def stop(self) -> None:
        self.stopped = True

    def close(self) -> None:
        self.closed = True


@pytest.fixture
def fake_sounddevice(monkeypatch: pytest.MonkeyPatch) -> type[_FakeStream]:
    _FakeStream.made = []
    module = types.SimpleNamespace(InputStream=_FakeStream, PortAudioError=type("PortAudioError", (Exception,), {}))
    monkeypatch.setitem(sys.modules, "sounddevice", module)
    return _FakeStream


def _callbacks_from_a_thread(mic: MicrophoneSource, values: range, status: object = None) -> threading.Thread:
    def run() -> None:
        for v in values:
            mic._on_audio(np.full((320, 1), v, np.int16), 320, None, status)

    thread = threading.Thread(target=run)
    thread.start()
    return thread


async def test_microphone_blocks_arrive_in_order_from_portaudio_s_thread(fake_sounddevice: type[_FakeStream]) -> None:
    mic = MicrophoneSource(device=3, sample_rate_hz=16000, block_ms=20.0, now_ns=lambda: 1_000_000_000)
    await mic.open()
    stream = fake_sounddevice.made[0]
    assert stream.started
    assert stream.kwargs == {"samplerate": 16000, "channels": 1, "dtype": "int16", "blocksize": 320, "device": 3, "callback": mic._on_audio}

    thread = _callbacks_from_a_thread(mic, range(50))
    got: list[AudioBlock] = []

    async def take() -> None:
        async for block in mic.blocks():
            got.append(block)
            if len(got) == 50:
                return

    await asyncio.wait_for(take(), timeout=5.0)
    thread.join()
    assert [int(b.samples[0]) for b in got] == list(range(50))
    assert all(b.samples.shape == (320,) and b.samples.dtype == np.int16 for b in got)
    assert {b.stamp_ns for b in got} == {1_000_000_000 - 20_000_000}  # callback time minus the block
    assert mic.overflows == 0

    await mic.close()
    assert stream.stopped and stream.closed
    assert [b async for b in mic.blocks()] == []  # closed: the iterator ends


async def test_microphone_full_queue_drops_and_counts_overflows(fake_sounddevice: type[_FakeStream]) -> None:
    mic = MicrophoneSource(queue_blocks=3)
    await mic.open()
    thread = _callbacks_from_a_thread(mic, range(5))
    await asyncio.to_thread(thread.join)  # resumes after the thread's hand-offs ran on the loop
    assert mic.overflows == 2
    overrun = _callbacks_from_a_thread(mic, range(1), status=types.SimpleNamespace(input_overflow=True))
    await asyncio.to_thread(overrun.join)
    assert mic.overflows == 4  # PortAudio's overrun, and the block found the queue still full
    await mic.close()
    assert [int(b.samples[0]) async for b in mic.blocks()] == [0, 1, 2]  # the first ones were kept


async def test_a_microphone_gone_quiet_is_an_audio_error_and_it_opens_again(fake_sounddevice: type[_FakeStream]) -> None:
    mic = MicrophoneSource(stall_s=0.2)
    await mic.open()
    _callbacks_from_a_thread(mic, range(2)).join()
    got = []
    with pytest.raises(AudioError, match="no audio for 0.2 s"):
        async for block in mic.blocks():  # two blocks, then nothing: unplugged
            got.append(int(block.samples[0]))
    assert got == [0, 1]
    await mic.close()
    await mic.open()  # the service opens it again: a fresh stream, and blocks flow
    assert len(fake_sounddevice.made) == 2 and fake_sounddevice.made[1].started
    _callbacks_from_a_thread(mic, range(7, 8)).join()
    assert int((await anext(mic.blocks())).samples[0]) == 7
    await mic.close()


async def test_microphone_that_does_not_exist_is_an_audio_error() -> None:
    mic = MicrophoneSource(device="no such device")
    with pytest.raises(AudioError, match="no such device"):
        await mic.open()


# ------------------------------------------------------------------------------ BusAudioSource
class _FakeSubscription:
    def __init__(self, chunks: list[AudioChunk]) -> None:
        self._chunks = list(chunks)
        self.closed = False

    def __aiter__(self) -> "_FakeSubscription":
        return self

    async def __anext__(self) -> AudioChunk:
        if not self._chunks:
            raise StopAsyncIteration
        return self._chunks.pop(0)

    def close(self) -> None:
        self.closed = True


class _FakeBus:
    robot = "r1"

    def __init__(self, chunks: list[AudioChunk]) -> None:
        self.sub = _FakeSubscription(chunks)
        self.calls: list[tuple[object, dict[str, object]]] = []

    def subscribe(self, topic: object, **kwargs: object) -> _FakeSubscription:
        self.calls.append((topic, kwargs))
        return self.sub


def _chunk(stream_id: str, sequence: int, ptt: bool | None = None) -> AudioChunk:
    samples = np.full(160, sequence, np.int16)
    return AudioChunk(stamp_ns=sequence * 10_000_000, stream_id=stream_id, sequence=sequence, sample_rate_hz=16000, samples=samples, push_to_talk=ptt)


async def test_bus_source_converts_chunks_and_counts_sequence_gaps(caplog: pytest.LogCaptureFixture) -> None:
    chunks = [_chunk("console", 0, True), _chunk("remote", 5), _chunk("console", 1, True), _chunk("console", 3, False), _chunk("remote", 6),
              _chunk("console", 0, True)]  # a new push-to-talk session of the console: no gap
    bus = _FakeBus(chunks)
    source = BusAudioSource(bus)
    await source.open()
    with caplog.at_level(logging.WARNING, logger="mobigrasp.voice.audio"):
        blocks = [b async for b in source.blocks()]
    await source.close()
    assert bus.calls == [(keys.VOICE_AUDIO, {"policy": "fifo"})]
    assert bus.sub.closed
    assert [(int(b.samples[0]), b.stamp_ns, b.push_to_talk, b.stream_id) for b in blocks] == [
        (0, 0, True, "console"), (5, 50_000_000, None, "remote"), (1, 10_000_000, True, "console"), (3, 30_000_000, False, "console"),
        (6, 60_000_000, None, "remote"), (0, 0, True, "console"),
    ]
    assert source.gaps == 1  # console 1 -> 3; the samples of 3 still came
    [record] = [r for r in caplog.records if r.name == "mobigrasp.voice.audio"]
    assert record.stream_id == "console" and record.expected == 2 and record.sequence == 3


async def test_bus_source_subscribes_one_stream_and_rejects_bad_names() -> None:
    bus = _FakeBus([])
    source = BusAudioSource(bus, stream="console")
    await source.open()
    assert bus.calls == [(keys.VOICE_AUDIO, {"policy": "fifo", "stream": "console"})]
    with pytest.raises(InvalidKeyError):
        BusAudioSource(bus, stream="a/b")


# ------------------------------------------------------------------------ UtteranceSegmenter
@needs_espeak
def test_two_commands_in_noise_give_two_utterances_at_the_true_boundaries() -> None:
    x, truth = _two_commands()
    settings = VadSettings()
    utterances = _segment(x, settings=settings)
    assert [u.reason for u in utterances] == ["vad", "vad"]
    pre_roll_ns = 13 * 20_000_000  # 250 ms rounded up to whole frames
    for u, (start, end) in zip(utterances, truth):
        assert abs(u.start_ns + pre_roll_ns - start * NS_PER_SAMPLE) <= TOLERANCE_NS
        assert abs(u.end_ns - end * NS_PER_SAMPLE) <= TOLERANCE_NS
        first = u.start_ns // NS_PER_SAMPLE  # the samples are the stream's, from start_ns on
        np.testing.assert_array_equal(u.samples, x[first : first + u.samples.shape[0]])
        post_roll_ns = 8 * 20_000_000  # 150 ms rounded up to whole frames
        assert u.samples.shape[0] * NS_PER_SAMPLE == u.end_ns - u.start_ns + post_roll_ns


def test_white_noise_alone_is_no_speech() -> None:
    x = _pcm(_noise(5 * RATE_HZ, 300.0))  # about -41 dBFS: above the minimum level, so the VAD decides
    seg = UtteranceSegmenter()
    assert [u for b in _blocks(x, 320) for u in seg.feed(b)] == []
    band_db = 10 * np.log10((300.0 / 32768) ** 2 * (4000 - 200) / 8000)  # the noise in the speech band
    assert band_db - 3.0 <= seg.noise_floor_db <= band_db + 1.0  # following the quiet frames down: a bit low
    assert not seg.in_speech and seg.flush() is None


def test_digital_silence_is_no_speech() -> None:
    assert _segment(np.zeros(5 * RATE_HZ, np.int16)) == []


@needs_espeak
def test_continuous_babble_is_cut_at_max_length() -> None:
    talk = _speech("bring it to the kitchen table and pick up the red ball then put it down gently")
    n = 12 * RATE_HZ
    one = np.resize(talk, n).astype(np.float64)
    babble = one + 0.7 * np.roll(one, int(1.3 * RATE_HZ))  # a second talker fills the pauses
    x = _pcm(babble + _noise(n, _rms(babble) / 10))
    utterances = _segment(x)
    first = utterances[0]
    assert first.reason == "max_length"
    assert 7.9 <= first.duration_s <= 8.0
    assert first.end_ns - first.start_ns <= 8_000_000_000


def test_noise_that_starts_after_digital_silence_does_not_keep_the_vad_in_speech() -> None:
    x = np.concatenate([np.zeros(RATE_HZ, np.int16), _pcm(_noise(20 * RATE_HZ, 300.0))])  # a muted microphone comes on
    seg = UtteranceSegmenter()
    out = [u for b in _blocks(x, 320) for u in seg.feed(b)]
    # once, ended by the floor rising to the noise within its window (not held to the maximum length)
    assert [u.reason for u in out] == ["vad"]
    assert out[0].duration_s < seg.settings.floor_window_s + 1.0
    assert not seg.in_speech


@needs_espeak
def test_noise_that_gets_louder_ends_a_false_utterance_and_the_next_command_is_found() -> None:
    """A motor starts: the noise steps up 20 dB and stays. The detector is out of speech within the
    floor window, and a command spoken 3 s later is one utterance at its true boundaries."""
    speech = _speech("pick up the red cup")
    quiet, loud = _pcm(_noise(2 * RATE_HZ, _rms(speech) / 100)), _noise(6 * RATE_HZ, _rms(speech) / 10)
    loud[3 * RATE_HZ:3 * RATE_HZ + len(speech)] += speech
    x = np.concatenate([quiet, _pcm(loud)])
    seg = UtteranceSegmenter()
    out = [u for b in _blocks(x, 320) for u in seg.feed(b)]
    assert all(u.duration_s < seg.settings.floor_window_s + 1.0 for u in out[:-1])
    command = out[-1]
    assert abs(command.start_ns / 1e9 + seg.settings.pre_roll_ms / 1000 - 5.0) < 0.2  # the speech starts at 5 s
    assert abs(command.end_ns / 1e9 - (5.0 + len(speech) / RATE_HZ)) < 0.2


def test_push_to_talk_is_one_utterance_ending_at_the_release_block() -> None:
    noise = _pcm(_noise(RATE_HZ // 2, 300.0))
    held = np.zeros(RATE_HZ, np.int16)  # silence while the button is held is still the utterance
    blocks = (
        _blocks(noise, 320)
        + _blocks(held, 320, t0_ns=500_000_000, ptt=True)
        + _blocks(noise, 320, t0_ns=1_500_000_000, ptt=False)
        + _blocks(noise, 320, t0_ns=2_000_000_000)
    )
    seg = UtteranceSegmenter()
    out: list[Utterance] = []
    for block in blocks:
        out.extend(seg.feed(block))
        if block.push_to_talk is True:
            assert seg.in_speech
    assert seg.flush() is None
    [u] = out
    assert u.reason == "push_to_talk"
    assert (u.start_ns, u.end_ns) == (500_000_000, 1_500_000_000)
    np.testing.assert_array_equal(u.samples, held)


def test_push_to_talk_held_too_long_is_cut_at_max_length() -> None:
    held = _blocks(np.ones(10 * RATE_HZ, np.int16), 500, ptt=True)
    release = AudioBlock(np.zeros(160, np.int16), RATE_HZ, 10_000_000_000, False)
    seg = UtteranceSegmenter()
    out = [u for b in [*held, release] for u in seg.feed(b)]
    assert [(u.reason, u.start_ns, u.end_ns) for u in out] == [
        ("max_length", 0, 8_000_000_000), ("push_to_talk", 8_000_000_000, 10_000_000_000),
    ]
    assert [u.samples.shape[0] for u in out] == [8 * RATE_HZ, 2 * RATE_HZ]


@needs_espeak
def test_pressing_the_button_during_vad_speech_keeps_that_speech() -> None:
    a = _speech("pick up the red ball")
    x = _pcm(np.concatenate([np.zeros(RATE_HZ // 2), a]) + _noise(RATE_HZ // 2 + a.shape[0], 200.0))
    split = RATE_HZ // 2 + a.shape[0] // 2  # the button goes down in the middle of the command
    seg = UtteranceSegmenter()
    out = [u for b in _blocks(x[:split], 320) for u in seg.feed(b)]
    assert out == [] and seg.in_speech
    release_ns = 5_000_000_000
    out += seg.feed(AudioBlock(x[split:], RATE_HZ, split * NS_PER_SAMPLE, True))
    out += seg.feed(AudioBlock(np.zeros(320, np.int16), RATE_HZ, release_ns, False))
    [u] = out
    assert u.reason == "push_to_talk" and u.end_ns == release_ns
    assert abs(u.start_ns + 13 * 20_000_000 - (RATE_HZ // 2) * NS_PER_SAMPLE) <= TOLERANCE_NS
    np.testing.assert_array_equal(u.samples, x[u.start_ns // NS_PER_SAMPLE :])


@needs_espeak
def test_blocks_with_the_button_up_are_never_speech() -> None:
    x, _ = _two_commands()
    seg = UtteranceSegmenter()
    assert [u for b in _blocks(x, 320, ptt=False) for u in seg.feed(b)] == []
    assert seg.flush() is None


@needs_espeak
def test_tiny_and_big_blocks_give_the_same_utterances() -> None:
    x, _ = _two_commands()
    tiny, big = _segment(x, block_len=112), _segment(x, block_len=8000)  # 7 ms and 500 ms
    assert len(tiny) == len(big) == 2
    for a, b in zip(tiny, big):
        assert (a.start_ns, a.end_ns, a.reason) == (b.start_ns, b.end_ns, b.reason)
        np.testing.assert_array_equal(a.samples, b.samples)


@needs_espeak
def test_flush_returns_the_utterance_in_progress() -> None:
    x, truth = _two_commands()
    cut = truth[1][1] - RATE_HZ // 2  # in the middle of the second command
    seg = UtteranceSegmenter()
    out = [u for b in _blocks(x[:cut], 320) for u in seg.feed(b)]
    assert len(out) == 1 and seg.in_speech
    u = seg.flush()
    assert u is not None and u.reason == "end_of_stream"
    assert abs(u.start_ns + 13 * 20_000_000 - truth[1][0] * NS_PER_SAMPLE) <= TOLERANCE_NS
    assert u.end_ns <= cut * NS_PER_SAMPLE
    assert not seg.in_speech and seg.flush() is None


@needs_espeak
def test_a_rate_change_ends_the_utterance_and_starts_afresh() -> None:
    a = _speech("pick up the red ball")
    x = _pcm(np.concatenate([np.zeros(RATE_HZ // 2), a[: RATE_HZ // 2]]) + _noise(RATE_HZ, 200.0))
    seg = UtteranceSegmenter()
    for block in _blocks(x, 320):
        assert seg.feed(block) == []
    assert seg.in_speech
    [u] = seg.feed(AudioBlock(np.zeros(160, np.int16), 8000, 2_000_000_000))
    assert u.reason == "end_of_stream" and u.sample_rate_hz == RATE_HZ
    assert not seg.in_speech


def test_bad_vad_settings_name_the_setting() -> None:
    with pytest.raises(ConfigError, match="hangover_ms"):
        VadSettings(hangover_ms=0)
    with pytest.raises(ConfigError, match="noise_adapt"):
        VadSettings(noise_adapt=1.5)
