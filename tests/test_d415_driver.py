"""The D415 driver's code path (align, intrinsics and depth scale from the device, stamps, joint
state at capture, recovery) driven by pyrealsense2's own ``software_device``: frames with known
intrinsics are injected into a real librealsense device and come back through a syncer."""

from __future__ import annotations

import numpy as np
import pytest

rs = pytest.importorskip("pyrealsense2")

from common.robot import ROBOT  # noqa: E402
from common.schemas import JointState  # noqa: E402
from services.vision.drivers.d415 import D415Camera  # noqa: E402

W, H = 640, 480


def _intrinsics():
    i = rs.intrinsics()
    i.width, i.height, i.fx, i.fy, i.ppx, i.ppy = W, H, 612.5, 611.0, 318.0, 243.5
    i.model, i.coeffs = rs.distortion.brown_conrady, [0.0, 0.0, 0.0, 0.0, 0.0]
    return i


class SoftwareD415:
    """A software_device with a depth and a color sensor, as a FrameSource; ``inject`` pushes
    one synchronized pair; ``fail_next`` makes the next wait raise as an unplugged camera does."""

    def __init__(self) -> None:
        self.device = rs.software_device()
        depth_sensor, color_sensor = self.device.add_sensor("Stereo Module"), self.device.add_sensor("RGB Camera")
        self.depth_profile = depth_sensor.add_video_stream(self._stream(rs.stream.depth, 0, 2, rs.format.z16))
        self.color_profile = color_sensor.add_video_stream(self._stream(rs.stream.color, 1, 3, rs.format.rgb8))
        depth_sensor.add_read_only_option(rs.option.depth_units, 0.001)
        identity = rs.extrinsics()
        identity.rotation, identity.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [0, 0, 0]
        self.depth_profile.register_extrinsics_to(self.color_profile, identity)
        self.device.create_matcher(rs.matchers.dlr_c)
        self.sensors = (depth_sensor, color_sensor)
        self.syncer = rs.syncer()
        self.n = 0
        self.fail_next = 0
        self.starts = 0

    @staticmethod
    def _stream(kind, uid, bpp, fmt):
        v = rs.video_stream()
        v.type, v.index, v.uid, v.width, v.height, v.fps, v.bpp, v.fmt = kind, 0, uid, W, H, 30, bpp, fmt
        v.intrinsics = _intrinsics()
        return v

    def start(self) -> None:
        self.starts += 1
        if self.starts == 1:
            for sensor, profile in zip(self.sensors, (self.depth_profile, self.color_profile)):
                sensor.open(profile)
                sensor.start(self.syncer)

    def stop(self) -> None:
        pass

    def wait(self, timeout_s: float):
        if self.fail_next:
            self.fail_next -= 1
            raise RuntimeError("No device connected")
        ok, frames = self.syncer.try_wait_for_frames(int(timeout_s * 1000))
        return frames if ok else None

    def inject(self, depth: np.ndarray, color: np.ndarray, stamp_ms: float) -> None:
        self._keep = (depth, color)  # librealsense reads the buffers later: keep them alive
        for sensor, profile, pixels, bpp in ((self.sensors[0], self.depth_profile, depth, 2), (self.sensors[1], self.color_profile, color, 3)):
            f = rs.software_video_frame()
            f.pixels, f.bpp, f.stride, f.timestamp = pixels, bpp, W * bpp, stamp_ms
            f.domain, f.frame_number, f.profile = rs.timestamp_domain.global_time, self.n, profile.as_video_stream_profile()
            if bpp == 2:
                f.depth_units = 0.001
            sensor.on_video_frame(f)
        self.n += 1


def _scene(k: int) -> tuple[np.ndarray, np.ndarray]:
    yy, xx = np.mgrid[0:H, 0:W]
    depth = (700 + 0.2 * yy + k).astype(np.uint16)  # a gently sloping plane: align keeps it as it is
    color = np.zeros((H, W, 3), np.uint8)
    color[..., 0], color[..., 1], color[..., 2] = xx % 256, yy % 256, 40 + k
    return depth, color


async def _frame_after_injections(camera: D415Camera, source: SoftwareD415, k: int, stamp_ms: float):
    for j in range(3):  # the syncer pairs frames once it has seen a few of each
        source.inject(*_scene(k), stamp_ms + 33.3 * j)
    return await camera.next_frame(5.0)


async def test_frames_come_aligned_with_the_devices_intrinsics_scale_stamp_and_joint_state():
    source = SoftwareD415()
    js = JointState(stamp_ns=1, names=ROBOT.arm_joint_names, position=(0.1, 0.2, 0.3, 0.4, 0.5))
    asked: list[int] = []
    camera = D415Camera(source=source, joint_state_at=lambda stamp: asked.append(stamp) or js)
    await camera.connect()
    try:
        frame = await _frame_after_injections(camera, source, 0, 1.7e12)
        depth, color = _scene(0)
        k = frame.intrinsics
        assert (k.width_px, k.height_px, k.fx_px, k.fy_px, k.cx_px, k.cy_px) == (W, H, pytest.approx(612.5), pytest.approx(611.0), 318.0, 243.5)
        assert k.model == "brown_conrady" and frame.depth_scale_m == pytest.approx(0.001)
        assert frame.color.shape == (H, W, 3) and np.array_equal(frame.color, color)
        valid = frame.depth > 0  # rs.align leaves a few pixels empty (it splats pixel footprints)
        assert valid.mean() > 0.9 and np.abs(frame.depth[valid].astype(int) - depth[valid]).max() <= 1
        assert frame.stamp_ns // 1_000_000 >= 1.7e12 and asked == [frame.stamp_ns] and frame.joint_state == js
        second = await _frame_after_injections(camera, source, 5, 1.7e12 + 1000)
        assert second.sequence == frame.sequence + 1 and second.stamp_ns > frame.stamp_ns
    finally:
        await camera.close()


async def test_an_unplugged_camera_is_reconnected():
    source = SoftwareD415()
    camera = D415Camera(source=source, reconnect_s=0.01)
    await camera.connect()
    try:
        source.fail_next = 2  # the device is gone for two reads
        frame = await _frame_after_injections(camera, source, 1, 1.8e12)
        assert frame.depth.shape == (H, W) and camera.reconnects >= 1 and source.starts >= 2
        with pytest.raises(TimeoutError, match="no frame from the D415"):
            await camera.next_frame(0.3)  # nothing injected: a clear timeout, not a hang
    finally:
        await camera.close()


def test_joint_state_history_attaches_the_nearest_state():
    from services.vision.service import JointStateHistory

    history = JointStateHistory(max_gap_ns=20_000_000)
    for t in range(0, 100_000_001, 10_000_000):
        history._states.append(JointState(stamp_ns=t, names=ROBOT.arm_joint_names, position=(t / 1e9,) * 5))
    assert history.at(34_000_000).stamp_ns == 30_000_000
    assert history.at(500_000_000) is None  # too far from any sample: no guess
