"""Audio on the bus: samples cut into ``AudioChunk`` messages for ``keys.VOICE_AUDIO``. The one
chunker of every sender (the console's push-to-talk, ``mobigrasp voice say``, the tests and
benchmarks), so the voice service sees one kind of stream."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator

import numpy as np

from common.schemas import AudioChunk


def audio_chunks(samples: np.ndarray, stream_id: str, sample_rate_hz: int = 16000, chunk_ms: float = 40.0,
                 push_to_talk: bool | None = True, release: bool = True, first_sequence: int = 0,
                 now_ns: Callable[[], int] = time.time_ns) -> Iterator[AudioChunk]:
    """``samples`` as consecutive chunks of at most ``chunk_ms``, numbered from ``first_sequence``,
    each stamped when it is made. ``push_to_talk`` True: the button is held on every chunk, and
    with ``release`` let go on the last one (``push_to_talk`` False; no samples and ``release``:
    one empty chunk that only lets go); None: no button, voice activity decides."""
    step = max(1, int(sample_rate_hz * chunk_ms / 1000))
    starts = list(range(0, len(samples), step))
    if not starts and push_to_talk and release:
        starts = [0]
    for n, i in enumerate(starts):
        ptt = None if push_to_talk is None else (push_to_talk and not (release and n == len(starts) - 1))
        yield AudioChunk(stamp_ns=now_ns(), stream_id=stream_id, sequence=first_sequence + n, sample_rate_hz=sample_rate_hz,
                         samples=samples[i:i + step], push_to_talk=ptt)
