"""Audio input for the voice service: WAV files, a PortAudio microphone and audio chunks from the
bus, all as one stream of mono int16 :class:`AudioBlock`; plus the sample-format helpers they share
(``read_wav``, ``resample``, ``to_int16``)."""

from __future__ import annotations

import asyncio
import logging
import struct
import time
import wave
from collections.abc import AsyncIterator, Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from common.bus import keys
from common.errors import MobigraspError
from common.schemas import AudioChunk

log = logging.getLogger("mobigrasp.voice.audio")

MIN_RATE_HZ = 8000
MAX_RATE_HZ = 48000

_FIR_TAPS = 63
"""Length of the anti-alias low-pass of ``resample``: ~53 dB stop band with a Hamming window."""
_FIR_CUTOFF = 0.45
"""Anti-alias cut-off as a fraction of the output rate (just below its Nyquist frequency, 0.5)."""

_WAVE_FORMAT_PCM = 0x0001
_WAVE_FORMAT_EXTENSIBLE = 0xFFFE
_KSDATAFORMAT_PCM_TAIL = b"\x00\x00\x00\x00\x10\x00\x80\x00\x00\xaa\x00\x38\x9b\x71"
"""Bytes 2..15 of the sub-format GUID every WAVE_FORMAT_EXTENSIBLE format code shares."""


class AudioError(MobigraspError, OSError):
    """Audio could not be read: a bad or missing file, a missing audio library or device.

    ``source`` names what was read (the file's path, the microphone device), ``reason`` what was
    wrong."""

    def __init__(self, reason: str, *, source: str | None = None) -> None:
        self.reason = reason
        self.source = source
        super().__init__(f"{source}: {reason}" if source is not None else reason)


@dataclass(frozen=True)
class AudioBlock:
    """Consecutive mono samples of one audio stream.

    ``samples``: 1-D int16 PCM; ``sample_rate_hz``: their rate; ``stamp_ns``: capture time of the
    first sample (ns); ``push_to_talk``: None lets voice-activity detection decide, True says the
    talk button is held (all of it is speech), False that it is up (the first False after True
    ends the utterance at once); ``stream_id``: which stream of a source it belongs to (a bus
    source carries many: each is cut into utterances on its own)."""

    samples: np.ndarray
    sample_rate_hz: int
    stamp_ns: int
    push_to_talk: bool | None = None
    stream_id: str = ""

    def __post_init__(self) -> None:
        if self.samples.ndim != 1 or self.samples.dtype != np.int16:
            raise AudioError(f"samples must be 1-D int16, got {self.samples.ndim}-D {self.samples.dtype}", source="AudioBlock")
        if self.sample_rate_hz <= 0:
            raise AudioError(f"sample_rate_hz must be > 0, got {self.sample_rate_hz}", source="AudioBlock")

    @property
    def duration_s(self) -> float:
        """Length of the block in seconds."""
        return self.samples.shape[0] / self.sample_rate_hz


# ------------------------------------------------------------------------------ sample formats
class _WaveReader(wave.Wave_read):
    """The stdlib reader, also accepting WAVE_FORMAT_EXTENSIBLE with PCM samples (what sox and most
    tools write for 24-bit or multichannel files; Python's ``wave`` reads it only from 3.12)."""

    def _read_fmt_chunk(self, chunk: Any) -> None:
        try:
            tag, self._nchannels, self._framerate, _, _, bits = struct.unpack_from("<HHLLHH", chunk.read(16))
        except struct.error:
            raise EOFError from None
        if tag == _WAVE_FORMAT_EXTENSIBLE:
            try:
                _, _, _, subformat = struct.unpack_from("<HHL16s", chunk.read(24))
            except struct.error:
                raise EOFError from None
            if subformat[2:] != _KSDATAFORMAT_PCM_TAIL:
                raise wave.Error("unknown extensible sub-format")
            tag = struct.unpack_from("<H", subformat)[0]
        if tag != _WAVE_FORMAT_PCM:
            raise wave.Error(f"unknown format: {tag}")
        self._sampwidth = (bits + 7) // 8
        if not self._sampwidth:
            raise wave.Error("bad sample width")
        if not self._nchannels:
            raise wave.Error("bad # of channels")
        self._framesize = self._nchannels * self._sampwidth
        self._comptype = "NONE"
        self._compname = "not compressed"


def _pcm_to_int16(data: bytes, width: int) -> np.ndarray:
    """Little-endian PCM bytes of ``width`` bytes a sample to int16 (rounded to the nearest LSB)."""
    if width == 1:  # 8-bit WAV is unsigned, 128 is zero
        return ((np.frombuffer(data, np.uint8).astype(np.int32) - 128) << 8).astype(np.int16)
    if width == 2:
        return np.frombuffer(data, "<i2").copy()
    if width == 3:  # three bytes, sign-extended through the top byte of an int32
        raw = np.frombuffer(data, np.uint8).reshape(-1, 3).astype(np.int32)
        wide = (raw[:, 0] << 8) | (raw[:, 1] << 16) | (raw[:, 2] << 24)
        return np.clip((wide.astype(np.int64) + (1 << 15)) >> 16, -32768, 32767).astype(np.int16)
    wide64 = np.frombuffer(data, "<i4").astype(np.int64)
    return np.clip((wide64 + (1 << 15)) >> 16, -32768, 32767).astype(np.int16)


def read_wav(path: str | Path) -> tuple[np.ndarray, int]:
    """The samples of a PCM WAV file as mono int16 (channels averaged) and its rate in Hz.

    Accepts 8-bit unsigned and 16-, 24-, 32-bit signed PCM at 8000..48000 Hz; anything else, and a
    missing, truncated or empty file, raises :class:`AudioError` naming the path and the problem."""
    source = str(path)
    try:
        with open(path, "rb") as file, _WaveReader(file) as reader:
            channels, width, rate_hz = reader.getnchannels(), reader.getsampwidth(), reader.getframerate()
            data = reader.readframes(reader.getnframes())
    except FileNotFoundError as exc:
        raise AudioError("no such file", source=source) from exc
    except EOFError as exc:
        raise AudioError("truncated header: the file ends inside the WAV header", source=source) from exc
    except wave.Error as exc:
        reason = str(exc)
        if "RIFF" in reason or "WAVE" in reason:
            reason = f"not a WAV (RIFF/WAVE) file ({reason})"
        elif "unknown" in reason:
            reason = f"compressed or non-PCM format ({reason}); only integer PCM is read"
        elif "chunk missing" in reason:
            reason = f"truncated header ({reason})"
        raise AudioError(reason, source=source) from exc
    except OSError as exc:
        raise AudioError(f"cannot be read: {exc}", source=source) from exc
    if width not in (1, 2, 3, 4):
        raise AudioError(f"unsupported sample width of {8 * width} bits (8, 16, 24 or 32)", source=source)
    if not MIN_RATE_HZ <= rate_hz <= MAX_RATE_HZ:
        raise AudioError(f"sample rate {rate_hz} Hz is outside {MIN_RATE_HZ}..{MAX_RATE_HZ} Hz", source=source)
    frame_bytes = channels * width
    frames = len(data) // frame_bytes  # a data chunk cut short keeps its whole frames
    if frames == 0:
        raise AudioError("zero-length: no audio frames", source=source)
    samples = _pcm_to_int16(data[: frames * frame_bytes], width)
    if channels > 1:
        mixed = samples.reshape(frames, channels).astype(np.float64).mean(axis=1)
        samples = np.round(mixed).astype(np.int16)
    return samples, rate_hz


def to_int16(x: np.ndarray) -> np.ndarray:
    """Float samples in [-1, 1] (full scale) or int16 to int16; floats beyond full scale are clipped."""
    x = np.asarray(x)
    if x.dtype == np.int16:
        return x
    if not np.issubdtype(x.dtype, np.floating):
        raise AudioError(f"samples must be float in [-1, 1] or int16, got {x.dtype}", source="to_int16")
    return np.round(np.clip(x, -1.0, 1.0) * 32767.0).astype(np.int16)


def _low_pass(cutoff_hz: float, rate_hz: int) -> np.ndarray:
    """A windowed-sinc (Hamming) low-pass FIR with unit DC gain; ``cutoff_hz`` at ``rate_hz``."""
    fc = cutoff_hz / rate_hz  # cycles a sample
    n = np.arange(_FIR_TAPS) - (_FIR_TAPS - 1) / 2
    taps = 2 * fc * np.sinc(2 * fc * n) * np.hamming(_FIR_TAPS)
    return taps / taps.sum()


def resample(samples: np.ndarray, src_hz: int, dst_hz: int) -> np.ndarray:
    """int16 samples at ``src_hz`` to int16 at ``dst_hz``; the length scales by the ratio.

    Downsampling first low-passes at 0.45 * ``dst_hz`` (anti-alias); then linear interpolation
    onto the new time grid. Equal rates return the samples unchanged."""
    if src_hz <= 0 or dst_hz <= 0:
        raise AudioError(f"rates must be > 0 Hz, got {src_hz} -> {dst_hz}", source="resample")
    samples = np.asarray(samples)
    if src_hz == dst_hz:
        return samples
    x = samples.astype(np.float64)
    if dst_hz < src_hz and x.shape[0] > 0:
        x = np.convolve(x, _low_pass(_FIR_CUTOFF * dst_hz, src_hz), mode="same")
    n_out = int(round(x.shape[0] * dst_hz / src_hz))
    t_src = np.arange(n_out) * (src_hz / dst_hz)  # output instants in input samples
    y = np.interp(t_src, np.arange(x.shape[0]), x) if x.shape[0] else np.zeros(0)
    return np.clip(np.round(y), -32768, 32767).astype(np.int16)


# ------------------------------------------------------------------------------------ sources
class AudioSource(Protocol):
    """Where the voice service's audio comes from. ``blocks()`` ends when the source does (a file);
    a live source (microphone, bus) goes on until it is closed."""

    async def open(self) -> None: ...

    async def close(self) -> None: ...

    def blocks(self) -> AsyncIterator[AudioBlock]: ...


class WavFileSource:
    """A WAV file as consecutive blocks of ``block_ms`` (the last one shorter), stamped from the
    time of ``open()`` (``now_ns``, ns) plus the sample offset.

    ``realtime`` paces the blocks at the audio rate (demos); ``push_to_talk`` is carried by every
    block, except that with True the last block carries False (the button released)."""

    def __init__(
        self,
        path: str | Path,
        block_ms: float = 20.0,
        realtime: bool = False,
        now_ns: Callable[[], int] = time.monotonic_ns,
        push_to_talk: bool | None = None,
    ) -> None:
        if block_ms <= 0:
            raise AudioError(f"block_ms must be > 0, got {block_ms}", source=str(path))
        self.path = Path(path)
        self.block_ms = block_ms
        self.realtime = realtime
        self.push_to_talk = push_to_talk
        self._now_ns = now_ns
        self._samples: np.ndarray | None = None
        self._rate_hz = 0
        self._open_ns = 0

    async def open(self) -> None:
        self._samples, self._rate_hz = read_wav(self.path)
        self._open_ns = self._now_ns()

    async def close(self) -> None:
        self._samples = None

    async def blocks(self) -> AsyncIterator[AudioBlock]:
        if self._samples is None:
            raise AudioError("not open", source=str(self.path))
        samples, rate_hz = self._samples, self._rate_hz
        step = max(1, int(round(rate_hz * self.block_ms / 1000.0)))
        loop = asyncio.get_running_loop()
        started_s = loop.time()
        for offset in range(0, samples.shape[0], step):
            end = min(offset + step, samples.shape[0])
            if self.realtime:  # a block is there once its last sample has been "captured"
                await asyncio.sleep(max(0.0, started_s + end / rate_hz - loop.time()))
            else:
                await asyncio.sleep(0)
            ptt = self.push_to_talk
            if ptt and end == samples.shape[0]:
                ptt = False
            yield AudioBlock(samples[offset:end], rate_hz, self._open_ns + round(offset * 1e9 / rate_hz), ptt)


_CLOSED = object()
"""Queued by ``MicrophoneSource.close`` so that ``blocks()`` ends."""


class MicrophoneSource:
    """A microphone through PortAudio (``sounddevice``), mono int16 at ``sample_rate_hz``.

    PortAudio's thread hands each block to the event loop; up to ``queue_blocks`` wait there, and a
    block that finds the queue full is dropped and counted in ``overflows`` (as are PortAudio's
    own input overflows). Stamps are ``now_ns()`` at the callback minus the block's duration: the
    ADC times PortAudio reports are not reliable on every host."""

    def __init__(
        self,
        device: str | int | None = None,
        sample_rate_hz: int = 16000,
        block_ms: float = 20.0,
        now_ns: Callable[[], int] = time.monotonic_ns,
        queue_blocks: int = 200,
        stall_s: float = 2.0,
    ) -> None:
        if not MIN_RATE_HZ <= sample_rate_hz <= MAX_RATE_HZ:
            raise AudioError(f"sample_rate_hz {sample_rate_hz} is outside {MIN_RATE_HZ}..{MAX_RATE_HZ}", source=self._name(device))
        if block_ms <= 0 or queue_blocks < 1:
            raise AudioError(f"block_ms ({block_ms}) and queue_blocks ({queue_blocks}) must be > 0", source=self._name(device))
        self.device = device
        self.sample_rate_hz = sample_rate_hz
        self.block_frames = max(1, int(round(sample_rate_hz * block_ms / 1000.0)))
        self.queue_blocks = queue_blocks
        self.stall_s = stall_s
        """No block for this long from an open stream (a microphone unplugged): AudioError."""
        self._now_ns = now_ns
        self._loop: asyncio.AbstractEventLoop | None = None
        self._queue: asyncio.Queue[Any] = asyncio.Queue()  # bounded by hand: the close marker always fits
        self._stream: Any = None
        self._closed = False
        self._input_overflows = 0  # written on PortAudio's thread only
        self._queue_drops = 0  # written on the loop only

    @staticmethod
    def _name(device: str | int | None) -> str:
        return f"microphone {device!r}" if device is not None else "default microphone"

    @property
    def overflows(self) -> int:
        """Blocks lost: dropped for a full queue, or overrun inside PortAudio."""
        return self._input_overflows + self._queue_drops

    async def open(self) -> None:
        source = self._name(self.device)
        try:
            import sounddevice as sd
        except (ImportError, OSError) as exc:  # OSError: the module loads but libportaudio does not
            raise AudioError(f"sounddevice/PortAudio is not available: {exc}", source=source) from exc
        self._loop = asyncio.get_running_loop()
        self._queue = asyncio.Queue()  # a fresh one: an earlier close left its end marker in the old
        self._closed = False
        try:
            self._stream = sd.InputStream(
                samplerate=self.sample_rate_hz,
                channels=1,
                dtype="int16",
                blocksize=self.block_frames,
                device=self.device,
                callback=self._on_audio,
            )
            self._stream.start()
        except (sd.PortAudioError, ValueError) as exc:  # ValueError: no device matches the name
            self._stream = None
            raise AudioError(f"cannot open the input stream: {exc}", source=source) from exc

    def _on_audio(self, indata: np.ndarray, frames: int, time_info: Any, status: Any) -> None:
        """PortAudio's callback (its thread): copy the block and hand it to the event loop."""
        if status and getattr(status, "input_overflow", False):
            self._input_overflows += 1
        if self._loop is None:  # not opened through open(): nobody to deliver to
            return
        samples = np.array(indata[:, 0] if indata.ndim == 2 else indata, dtype=np.int16)
        stamp_ns = self._now_ns() - round(samples.shape[0] * 1e9 / self.sample_rate_hz)
        block = AudioBlock(samples, self.sample_rate_hz, stamp_ns)
        try:
            self._loop.call_soon_threadsafe(self._enqueue, block)
        except RuntimeError:  # the loop is closed: the service is gone, nothing to deliver to
            pass

    def _enqueue(self, block: AudioBlock) -> None:
        if self._closed:
            return
        if self._queue.qsize() >= self.queue_blocks:
            self._queue_drops += 1
            return
        self._queue.put_nowait(block)

    async def blocks(self) -> AsyncIterator[AudioBlock]:
        while True:
            try:
                item = await asyncio.wait_for(self._queue.get(), self.stall_s)
            except TimeoutError:
                raise AudioError(f"no audio for {self.stall_s:g} s (unplugged?)", source=self._name(self.device)) from None
            if item is _CLOSED:
                return
            yield item

    async def close(self) -> None:
        stream, self._stream = self._stream, None
        if stream is not None:
            stream.stop()
            stream.close()
        if not self._closed:
            self._closed = True
            self._queue.put_nowait(_CLOSED)


class BusAudioSource:
    """:class:`~common.schemas.operator.AudioChunk` messages from ``keys.VOICE_AUDIO`` as blocks:
    one ``stream`` or all of them (``"*"``). A sequence gap within a stream is counted in ``gaps``
    (one per gap, however many chunks it lost) and logged; the samples go on. A stream whose
    sequence starts again at 0 is a new session of that sender (a new push-to-talk), not a gap."""

    def __init__(self, bus: Any, stream: str = "*") -> None:
        if stream != "*":
            keys.check_part("stream", stream)
        self.bus = bus
        self.stream = stream
        self.gaps = 0
        self._sub: Any = None
        self._last_sequence: dict[str, int] = {}

    async def open(self) -> None:
        parts = {} if self.stream == "*" else {"stream": self.stream}
        self._sub = self.bus.subscribe(keys.VOICE_AUDIO, policy="fifo", **parts)

    async def close(self) -> None:
        sub, self._sub = self._sub, None
        if sub is not None:
            sub.close()

    async def blocks(self) -> AsyncIterator[AudioBlock]:
        if self._sub is None:
            raise AudioError("not open", source=keys.VOICE_AUDIO.wildcard(self.bus.robot, stream=self.stream))
        async for chunk in self._sub:
            last = self._last_sequence.get(chunk.stream_id)
            if last is not None and chunk.sequence != last + 1 and chunk.sequence != 0:
                self.gaps += 1
                log.warning(
                    "audio chunks missing",
                    extra={"stream_id": chunk.stream_id, "expected": last + 1, "sequence": chunk.sequence},
                )
            self._last_sequence[chunk.stream_id] = chunk.sequence
            samples = np.asarray(chunk.samples, dtype=np.int16)
            yield AudioBlock(samples, chunk.sample_rate_hz, chunk.stamp_ns, chunk.push_to_talk, chunk.stream_id)


async def send_paced(publisher: Any, chunks: Iterator[AudioChunk]) -> int:
    """Put each chunk on ``publisher`` at the audio's own pace (as a microphone would); returns
    how many went out."""
    t0, sent_s, n = time.monotonic(), 0.0, 0
    for n, chunk in enumerate(chunks, 1):
        publisher.put(chunk)
        sent_s += chunk.samples.shape[0] / chunk.sample_rate_hz
        await asyncio.sleep(max(0.0, t0 + sent_s - time.monotonic()))
    return n


AUDIO_BACKENDS = {
    "file": "services.voice.audio:WavFileSource",
    "microphone": "services.voice.audio:MicrophoneSource",
    "bus": "services.voice.audio:BusAudioSource",
}
"""Audio sources by name, for ``common.runtime.driver.load_driver`` (imported only when chosen)."""
