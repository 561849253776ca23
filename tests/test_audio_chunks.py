"""The one audio chunker: consecutive chunks numbered from the sender's sequence, the talk button
held on each and let go on the last when asked, or one empty chunk that only lets go."""

from __future__ import annotations

import numpy as np

from common.audio import audio_chunks


def test_chunks_cover_the_samples_in_order_and_the_last_lets_go():
    samples = np.arange(16000 + 100, dtype=np.int16)
    chunks = list(audio_chunks(samples, "s", 16000, chunk_ms=500.0, first_sequence=7, now_ns=lambda: 5))
    assert [c.sequence for c in chunks] == [7, 8, 9]
    assert [len(c.samples) for c in chunks] == [8000, 8000, 100]
    assert np.array_equal(np.concatenate([c.samples for c in chunks]), samples)
    assert [c.push_to_talk for c in chunks] == [True, True, False] and {c.stamp_ns for c in chunks} == {5}


def test_held_without_release_and_an_empty_release():
    held = list(audio_chunks(np.ones(100, np.int16), "s", release=False))
    assert all(c.push_to_talk for c in held)
    (up,) = audio_chunks(np.zeros(0, np.int16), "s", first_sequence=3)
    assert up.push_to_talk is False and up.sequence == 3 and len(up.samples) == 0
    assert list(audio_chunks(np.zeros(0, np.int16), "s", release=False)) == []
    assert all(c.push_to_talk is None for c in audio_chunks(np.ones(700, np.int16), "s", push_to_talk=None))
