"""The Intel RealSense D415 through pyrealsense2: color and depth, depth aligned to color,
intrinsics and depth scale read from the device, timestamps on the host clock (the device's
global-time mode), and recovery when the camera is unplugged and plugged back.

Frames come from a ``FrameSource``: ``PipelineSource`` opens the camera (by serial) or a
recording (``.bag``/``.db3``) with an ``rs.pipeline``; tests feed a ``software_device`` through a
syncer. Everything after the source (align, intrinsics, scale, stamps, the joint state at
capture) is this one code path.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from common.schemas import CameraIntrinsics, JointState, RGBDFrame
from common.schemas.camera import DistortionModel
from services.vision.drivers import CameraDriver

log = logging.getLogger("mobigrasp.vision.d415")

DISTORTION_MODELS: dict[str, DistortionModel] = {"none": "none", "brown_conrady": "brown_conrady", "inverse_brown_conrady": "inverse_brown_conrady",
                     "kannala_brandt4": "kannala_brandt4"}


class FrameSource(Protocol):
    def start(self) -> None: ...
    def wait(self, timeout_s: float) -> Any:
        """The next frameset (depth + color); ``RuntimeError`` when the device is gone, None on timeout."""
    def stop(self) -> None: ...


class PipelineSource:
    """A D415 (``serial``, or the first one found) or a recording (``playback``) via ``rs.pipeline``."""

    def __init__(self, width: int = 640, height: int = 480, fps: int = 30, serial: str | None = None, playback: str | None = None) -> None:
        self.width, self.height, self.fps, self.serial, self.playback = width, height, fps, serial, playback
        self._pipeline: Any = None

    def start(self) -> None:
        import pyrealsense2 as rs

        config = rs.config()
        if self.playback:
            config.enable_device_from_file(self.playback, repeat_playback=False)
        elif self.serial:
            config.enable_device(self.serial)
        config.enable_stream(rs.stream.depth, self.width, self.height, rs.format.z16, self.fps)
        config.enable_stream(rs.stream.color, self.width, self.height, rs.format.rgb8, self.fps)
        pipeline = rs.pipeline()
        profile = pipeline.start(config)
        if not self.playback:
            for sensor in profile.get_device().query_sensors():
                if sensor.supports(rs.option.global_time_enabled):  # timestamps on the host's clock
                    sensor.set_option(rs.option.global_time_enabled, 1)
        self._pipeline = pipeline

    def wait(self, timeout_s: float) -> Any:
        if self._pipeline is None:
            raise RuntimeError("the pipeline is not started")
        ok, frames = self._pipeline.try_wait_for_frames(int(timeout_s * 1000))
        return frames if ok else None

    def stop(self) -> None:
        if self._pipeline is not None:
            try:
                self._pipeline.stop()
            finally:
                self._pipeline = None


def intrinsics_of(profile: Any) -> CameraIntrinsics:
    i = profile.as_video_stream_profile().get_intrinsics()
    model = str(i.model).split(".")[-1]
    return CameraIntrinsics(width_px=i.width, height_px=i.height, fx_px=i.fx, fy_px=i.fy, cx_px=i.ppx, cy_px=i.ppy,
                            model=DISTORTION_MODELS.get(model, "none"), distortion=tuple(float(c) for c in i.coeffs))


class D415Camera(CameraDriver):
    """The D415 as a :class:`CameraDriver`. ``joint_state_at(stamp_ns)`` supplies the arm's joint
    state at capture (the vision service keeps a short history of ``arm/joint_state``)."""

    def __init__(self, bus: Any = None, *, source: FrameSource | None = None, camera_id: str = "wrist",
                 joint_state_at: Callable[[int], JointState | None] | None = None, reconnect_s: float = 1.0) -> None:
        super().__init__()
        self._source = source or PipelineSource()
        self._camera_id = camera_id
        self._joint_state_at = joint_state_at or (lambda stamp_ns: None)
        self._reconnect_s = reconnect_s
        self._sequence = 0
        self._align: Any = None
        self._running = False
        self.reconnects = 0

    async def connect(self) -> None:
        import pyrealsense2 as rs

        self._align = rs.align(rs.stream.color)
        await asyncio.to_thread(self._source.start)
        self._running = True
        await super().connect()

    async def close(self) -> None:
        if self._running:
            await asyncio.to_thread(self._source.stop)
            self._running = False
        await super().close()

    async def next_frame(self, timeout_s: float) -> RGBDFrame:
        self._require()
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"no frame from the D415 within {timeout_s:g} s")
            try:
                frames = await asyncio.to_thread(self._source.wait, min(left, 1.0))
            except RuntimeError as exc:  # unplugged: restart the source until it is back
                log.warning("D415 lost, reconnecting", extra={"reason": str(exc)})
                await self._reconnect(deadline)
                continue
            if frames is None:
                continue
            frame = self.convert(frames)
            if frame is not None:
                return frame

    async def _reconnect(self, deadline: float) -> None:
        while time.monotonic() < deadline:
            try:
                await asyncio.to_thread(self._source.stop)
            except RuntimeError:
                pass
            try:
                await asyncio.to_thread(self._source.start)
                self.reconnects += 1
                log.info("D415 back", extra={"reconnects": self.reconnects})
                return
            except RuntimeError:
                await asyncio.sleep(min(self._reconnect_s, max(0.0, deadline - time.monotonic())))

    def convert(self, frames: Any) -> RGBDFrame | None:
        """A frameset -> an :class:`RGBDFrame`, depth aligned to color; None if a stream is missing."""
        aligned = self._align.process(frames)
        depth, color = aligned.get_depth_frame(), aligned.get_color_frame()
        if not depth or not color:
            return None
        stamp_ns = int(round(color.get_timestamp() * 1e6))  # ms on the host clock (global time)
        self._sequence += 1
        return RGBDFrame(
            stamp_ns=stamp_ns, sequence=self._sequence, camera_id=self._camera_id,
            color=np.array(color.get_data(), dtype=np.uint8, copy=True),
            depth=np.array(depth.get_data(), dtype=np.uint16, copy=True),
            depth_scale_m=float(depth.get_units()), intrinsics=intrinsics_of(color.profile),
            joint_state=self._joint_state_at(stamp_ns),
        )
