"""The segmentation server: answers ``vision/segment`` queries on a recent frame (by reference) or
an inline one, with one embedding per frame cached so that more prompts on it cost only the
decoder. Pure logic plus a frame cache; the service wires it to the bus.
"""

from __future__ import annotations

import asyncio
import time
from collections import OrderedDict, deque
from typing import Any

from common.bus.channel import RawSample
from common.schemas import FrameRef, RGBDFrame, SegmentationRequest, SegmentationResult, SegmentMask
from common.schemas.codec import decode
from services.vision.grounding import looks
from services.vision.segmentation import SegmentationError, Segmenter


class FrameCache:
    """The last ``size`` frames: as received from the bus (kept encoded, decoded only when a
    request names one: a 640x480 frame is 1.5 MB decoded, 0.23 MB encoded) or as captured here."""

    def __init__(self, size: int = 30) -> None:
        self._raw: deque[RawSample] = deque(maxlen=size)
        self._decoded: OrderedDict[tuple[str, int], RGBDFrame] = OrderedDict()
        self._decoded_size = size

    def add_raw(self, sample: RawSample) -> None:
        self._raw.append(sample)

    def add_frame(self, frame: RGBDFrame) -> None:
        self._remember(frame)

    def _remember(self, frame: RGBDFrame) -> None:
        self._decoded[(frame.camera_id, frame.sequence)] = frame
        while len(self._decoded) > self._decoded_size:
            self._decoded.popitem(last=False)

    def get(self, ref: FrameRef) -> RGBDFrame:
        """The frame ``ref`` names; :class:`SegmentationError` if it is no longer (or never was) here."""
        frame = self._decoded.get((ref.camera_id, ref.sequence))
        if frame is None:
            for sample in reversed(self._raw):  # newest first: a prompt is about a recent frame
                candidate = decode(sample.payload, RGBDFrame, key=sample.key)
                if candidate.camera_id == ref.camera_id and candidate.sequence == ref.sequence:
                    frame = candidate
                    self._remember(frame)
                    break
                if candidate.sequence < ref.sequence:
                    break
        if frame is None:
            raise SegmentationError(f"frame {ref.camera_id}#{ref.sequence} is not in the cache (send it inline, or a newer reference)")
        if frame.stamp_ns != ref.stamp_ns:
            raise SegmentationError(f"frame {ref.camera_id}#{ref.sequence} has stamp {frame.stamp_ns}, the reference says {ref.stamp_ns}")
        return frame


class SegmentationServer:
    """One backend, its embedding cache, and the request handling."""

    def __init__(self, segmenter: Segmenter, frames: FrameCache, embeddings: int = 4) -> None:
        self.segmenter = segmenter
        self.frames = frames
        self._embeddings: OrderedDict[tuple[str, int, int], Any] = OrderedDict()
        self._size = embeddings

    async def handle(self, request: SegmentationRequest) -> SegmentationResult:
        frame = request.frame if request.frame is not None else self.frames.get(request.frame_ref)  # type: ignore[arg-type]
        key = (frame.camera_id, frame.sequence, frame.stamp_ns)
        embedding = self._embeddings.get(key)
        cached = embedding is not None
        t0 = time.perf_counter()
        if embedding is None:  # the expensive part: off the event loop
            embedding = await asyncio.to_thread(self.segmenter.set_image, frame)
            self._embeddings[key] = embedding
            while len(self._embeddings) > self._size:
                self._embeddings.popitem(last=False)
        t1 = time.perf_counter()
        candidates = await asyncio.to_thread(self.segmenter.predict, embedding, request.prompt, request.multimask)
        t2 = time.perf_counter()
        return SegmentationResult(
            request_id=request.request_id,
            frame_ref=frame.ref(),
            masks=tuple(SegmentMask(mask=c.mask, score=c.score, box=c.box, area_px=c.area_px, looks=looks(frame.color, c.mask) if c.area_px else None)
                        for c in candidates),
            backend=self.segmenter.name, embedding_cached=cached,
            encoder_ms=0.0 if cached else (t1 - t0) * 1e3, decoder_ms=(t2 - t1) * 1e3,
        )
