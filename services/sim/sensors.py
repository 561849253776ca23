"""The twin's D415 and UTM-30LX: rendering and ray casting, with the sensors' own imperfections.

D415 color: the sensor's read noise (about 1.5 levels of 255, so no two frames are the same,
as no two from a real camera are: a frozen-camera check must not fire on a still scene). D415
depth (aligned to color): noise with the stereo model ``sigma = z^2 * subpixel / (f * B)``,
no data below the minimum range or beyond the maximum, holes at depth edges and on dark surfaces,
and a sprinkle of random dropouts. Depth is reported in the device's units (1 mm). The lidar
casts its 1081 beams from its mount in the base plane, sees the environment and objects (not the
robot itself), adds range noise, and reports NaN where nothing returned.
"""

from __future__ import annotations

import math

import cv2
import mujoco
import numpy as np

from common.robot import ROBOT
from common.robot.description import DepthCamera, Lidar
from services.sim.scene import ENV, OBJECTS


class WristCamera:
    """Renders color and depth of the ``wrist`` camera in one pass (one render, both buffers read),
    and turns depth into D415-like measurements."""

    def __init__(self, model: mujoco.MjModel, camera: DepthCamera = ROBOT.camera, noise_seed: int = 0) -> None:
        self.spec = camera
        w, h = camera.color.width_px, camera.color.height_px
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, w)
        model.vis.global_.offheight = max(model.vis.global_.offheight, h)
        self._model = model
        self._renderer = mujoco.Renderer(model, h, w)
        self._rgb = np.empty((h, w, 3), np.uint8)
        self._depth = np.empty((h, w), np.float32)
        extent = model.stat.extent
        near, far = np.float32(model.vis.map.znear * extent), np.float32(model.vis.map.zfar * extent)
        c = -(far + near) / (far - near)
        d = -(np.float32(2) * far * near) / (far - near)
        self._c, self._d = np.float32(-0.5) * c - np.float32(0.5), np.float32(-0.5) * d  # reversed-Z, as mujoco.Renderer
        rng = np.random.default_rng(noise_seed)
        self._noise = _NoiseBank(h, w, rng)
        self._color_noise = _ColorNoise(h, w, rng)

    def render(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """(color H x W x 3 uint8 RGB, depth H x W uint16 in depth units)."""
        r = self._renderer
        r.update_scene(data, camera="wrist")
        r._gl_context.make_current()
        mujoco.mjr_render(r._rect, r._scene, r._mjr_context)
        mujoco.mjr_readPixels(self._rgb, self._depth, r._rect, r._mjr_context)
        color = self._color_noise.add(np.ascontiguousarray(self._rgb[::-1]))  # OpenGL rows run bottom-up
        z = self._d / (self._depth[::-1] + self._c)
        return color, d415_depth(z, color, self.spec, self._noise)

    def render_truth(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """Ground truth for tests and benchmarks: (ideal depth H x W float32 m, geom id per pixel
        H x W int32, -1 where no geom). Never published to services."""
        r = self._renderer
        r.update_scene(data, camera="wrist")
        r.enable_depth_rendering()
        z = r.render().copy()
        r.disable_depth_rendering()
        r.enable_segmentation_rendering()
        seg = r.render()
        r.disable_segmentation_rendering()
        geom = np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1).astype(np.int32)
        return z, geom

    def close(self) -> None:
        self._renderer.close()


class _NoiseBank:
    """Pre-drawn noise fields, cropped at a random offset per frame: drawing 2 x 300k random
    numbers per frame would cost more than rendering the frame."""

    def __init__(self, h: int, w: int, rng: np.random.Generator, margin: int = 64) -> None:
        self.rng = rng
        self.h, self.w, self.margin = h, w, margin
        self.gauss = rng.standard_normal((h + margin, w + margin), dtype=np.float32)
        self.uniform = rng.random((h + margin, w + margin), dtype=np.float32)

    def draw(self) -> tuple[np.ndarray, np.ndarray]:
        y, x = (int(v) for v in self.rng.integers(0, self.margin, 2))
        y2, x2 = (int(v) for v in self.rng.integers(0, self.margin, 2))
        return self.gauss[y:y + self.h, x:x + self.w], self.uniform[y2:y2 + self.h, x2:x2 + self.w]


class _ColorNoise:
    """A color sensor's read noise: a pre-drawn field of rounded Gaussian noise (``sigma`` levels),
    cropped at a random offset per frame and added with saturation (as two unsigned parts, for
    OpenCV's saturating add and subtract: about 1 ms a 640 x 480 frame)."""

    def __init__(self, h: int, w: int, rng: np.random.Generator, sigma: float = 1.5, margin: int = 64) -> None:
        self.rng, self.h, self.w, self.margin = rng, h, w, margin
        n = np.clip(np.rint(rng.normal(0.0, sigma, (h + margin, w + margin, 3))), -8, 8).astype(np.int16)
        self.up = np.maximum(n, 0).astype(np.uint8)
        self.down = np.maximum(-n, 0).astype(np.uint8)

    def add(self, color: np.ndarray) -> np.ndarray:
        y, x = (int(v) for v in self.rng.integers(0, self.margin, 2))
        up, down = self.up[y:y + self.h, x:x + self.w], self.down[y:y + self.h, x:x + self.w]
        cv2.add(color, up, dst=color)
        cv2.subtract(color, down, dst=color)
        return color


def d415_depth(z_m: np.ndarray, color: np.ndarray, cam: DepthCamera, noise: _NoiseBank) -> np.ndarray:
    """Ideal z (m) -> D415-like depth in device units (uint16, 0 = no data)."""
    gauss, uniform = noise.draw()
    k = np.float32(cam.depth_sigma_per_m2)
    noisy = z_m + gauss * (z_m * z_m * k)
    invalid = (z_m < cam.min_range_m) | (z_m > cam.max_range_m)
    # stereo fails at depth discontinuities (occlusion shadows) ...
    jump = np.zeros_like(z_m)
    np.maximum(np.abs(z_m[:, 1:] - z_m[:, :-1]), 0, out=jump[:, 1:])
    np.maximum(jump[1:], np.abs(z_m[1:] - z_m[:-1]), out=jump[1:])
    invalid |= (jump > np.float32(0.03) * z_m) & (uniform < 0.7)
    # ... on dark, textureless surfaces, and now and then anywhere
    invalid |= (cv2.cvtColor(color, cv2.COLOR_RGB2GRAY) < 25) & (uniform < 0.6)
    invalid |= uniform > 0.997
    units = np.clip(noisy * np.float32(1.0 / cam.depth_scale_m), 0, 65535).astype(np.uint16)
    units[invalid] = 0
    return units


class LidarCaster:
    """Casts the lidar's beams with ``mj_multiRay`` from the ``lidar`` site."""

    def __init__(self, model: mujoco.MjModel, lidar: Lidar = ROBOT.lidar) -> None:
        self.spec = lidar
        self.angle_min = -lidar.fov_rad / 2
        self.angle_increment = lidar.fov_rad / (lidar.beams - 1)
        self._angles = self.angle_min + self.angle_increment * np.arange(lidar.beams)
        self._site = model.site("lidar").id
        self._groups = np.zeros(6, dtype=np.uint8)
        self._groups[[ENV, OBJECTS]] = 1
        self._geomid = np.zeros(lidar.beams, dtype=np.int32)
        self._dist = np.zeros(lidar.beams, dtype=np.float64)

    def scan(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> np.ndarray:
        """Ranges (m, float32) for beams from ``angle_min``, NaN where nothing returned."""
        origin = data.site_xpos[self._site].copy()
        R = data.site_xmat[self._site].reshape(3, 3)
        yaw = math.atan2(R[1, 0], R[0, 0])
        a = self._angles + yaw
        vec = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1).reshape(-1)
        mujoco.mj_multiRay(model, data, origin, vec, self._groups, 1, -1, self._geomid, self._dist, None,
                           self.spec.beams, self.spec.max_range_m)
        ranges = self._dist + rng.normal(0.0, self.spec.noise_m, self.spec.beams)
        ranges[(self._geomid < 0) | (self._dist < self.spec.min_range_m) | (self._dist > self.spec.max_range_m)] = np.nan
        return ranges.astype(np.float32)
