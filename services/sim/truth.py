"""Ground-truth views of the twin for tests and benchmarks (never for services): a wrist frame
as the vision service would get it, with the noise-free depth and the geom id of every pixel."""

from __future__ import annotations

from collections.abc import Iterator

import cv2
import numpy as np

from common.robot import ROBOT
from common.schemas import CameraIntrinsics, JointState, RGBDFrame
from services.sim.config import LOOK_POSE_RAD
from services.sim.scene import ObjectSpec, make_scene
from services.sim.sensors import WristCamera
from services.sim.twin import Twin

_C = ROBOT.camera.color
INTRINSICS = CameraIntrinsics(width_px=_C.width_px, height_px=_C.height_px, fx_px=_C.fx_px, fy_px=_C.fy_px, cx_px=_C.cx_px, cy_px=_C.cy_px)


def view(seed: int, pose=LOOK_POSE_RAD, settle_steps: int = 200) -> tuple[RGBDFrame, np.ndarray, np.ndarray, Twin]:
    """(frame, ideal depth m, geom id per pixel, the twin) for the scene of ``seed``."""
    twin = Twin(make_scene(seed))
    twin.place_arm(pose)
    twin.step(settle_steps)
    camera = WristCamera(twin.model)
    frame, z, geoms = capture(twin, camera, seed + 1)
    camera.close()
    return frame, z, geoms, twin


def visible_objects(twin: Twin, geoms: np.ndarray, min_px: int = 200) -> Iterator[tuple[ObjectSpec, np.ndarray, tuple[float, float]]]:
    """Each object seen by at least ``min_px`` pixels: its spec, true mask, and the click a person
    would make (its most interior pixel)."""
    for obj in twin.spec.objects:
        truth = geoms == twin.model.geom(obj.name).id
        if truth.sum() >= min_px:
            dist = cv2.distanceTransform(truth.astype(np.uint8), cv2.DIST_L2, 5)
            y, x = np.unravel_index(np.argmax(dist), dist.shape)
            yield obj, truth, (float(x), float(y))


def visible_centroid_arm(frame: RGBDFrame, z: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """The true centroid of an object's visible surface, in the arm base frame."""
    from common.robot.kinematics import fk

    ys, xs = np.nonzero(truth)
    zz = z[truth]
    pts = np.stack([(xs - _C.cx_px) / _C.fx_px * zz, (ys - _C.cy_px) / _C.fy_px * zz, zz], axis=1)
    T = fk(frame.joint_state.position, "camera")  # type: ignore[union-attr]
    return (pts @ T[:3, :3].T + T[:3, 3]).mean(axis=0)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def capture(twin: Twin, camera: WristCamera, sequence: int) -> tuple[RGBDFrame, np.ndarray, np.ndarray]:
    """The wrist frame now (as vision gets it) with its ground truth: (frame, ideal depth, geom ids)."""
    color, depth = camera.render(twin.data)
    z, geoms = camera.render_truth(twin.data)
    q, _, _ = twin.joint_state()
    frame = RGBDFrame(stamp_ns=twin.time_ns, sequence=sequence, color=color, depth=depth, depth_scale_m=ROBOT.camera.depth_scale_m,
                      intrinsics=INTRINSICS, joint_state=JointState(stamp_ns=twin.time_ns, names=ROBOT.arm_joint_names, position=tuple(q.tolist())))
    return frame, z, geoms


def sway(i: int) -> np.ndarray:
    """Arm joint targets for frame ``i`` of a slow sway of all five joints around the look pose,
    small enough to keep the work table's objects in view."""
    return np.array(LOOK_POSE_RAD) + np.array([0.1 * np.sin(i / 8), 0.06 * np.sin(i / 6), -0.06 * np.sin(i / 7),
                                                0.06 * np.sin(i / 5), 0.25 * np.sin(i / 4)])
