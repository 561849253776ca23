"""Ground-truth views of the twin for tests and benchmarks (never for services): a wrist frame
as the vision service would get it, with the noise-free depth and the geom id of every pixel."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import cv2
import numpy as np

from common.robot import ROBOT
from common.schemas import JointState, RGBDFrame
from services.sim.config import LOOK_POSE_RAD
from services.sim.scene import Layout, ObjectSpec, make_scene
from services.sim.sensors import LidarCaster, WristCamera
from services.sim.twin import Twin

_C = ROBOT.camera.color
INTRINSICS = ROBOT.camera.intrinsics()


def view(seed: int, pose=LOOK_POSE_RAD, settle_steps: int = 200, base_pose=None, layout: Layout = "spread") -> tuple[RGBDFrame, np.ndarray, np.ndarray, Twin]:
    """(frame, ideal depth m, geom id per pixel, the twin) for the scene of ``seed`` (its
    ``layout``), the robot at the origin or at ``base_pose`` (x, y, yaw in the world)."""
    twin = Twin(make_scene(seed, layout=layout))
    twin.place_arm(pose)
    if base_pose is not None:
        twin.place_base(*base_pose)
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
            # padded: the image's edge is not inside the object (cut off there, its most interior
            # pixel is inside the visible part, not on the border)
            dist = cv2.distanceTransform(np.pad(truth, 1).astype(np.uint8), cv2.DIST_L2, 5)[1:-1, 1:-1]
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


def true_centre_arm(twin: Twin, name: str) -> np.ndarray:
    """An object's true centre (its body's origin) in the arm base frame, the base where the twin
    has it now."""
    from common.robot.kinematics import T_odom_arm

    pos, _ = twin.object_pose(name)
    return (np.linalg.inv(T_odom_arm(twin.base_pose())) @ np.append(pos, 1.0))[:3]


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


def top_down_pose(point_arm, closing_axis_yaw_rad: float, q0=LOOK_POSE_RAD, iterations: int = 100) -> np.ndarray:
    """Joint positions (rad) that put the TCP at ``point_arm`` (arm base frame) with the tool
    pointing straight down and the fingers closing along the horizontal direction
    ``closing_axis_yaw_rad``: damped Gauss-Newton on our FK (for tests and benchmarks, until the
    motion service plans grasps). Raises ``ValueError`` if the pose is out of reach."""
    from common.robot.kinematics import fk

    target = np.asarray(point_arm, dtype=float)
    across = np.array([-np.sin(closing_axis_yaw_rad), np.cos(closing_axis_yaw_rad), 0.0])  # the fingers' axis is normal to it
    lower = np.array([j.lower_rad for j in ROBOT.joints])
    upper = np.array([j.upper_rad for j in ROBOT.joints])

    def residual(q: np.ndarray) -> np.ndarray:
        T = fk(q, "tcp")
        return np.concatenate([T[:3, 3] - target, 0.2 * (T[:3, 2] - (0.0, 0.0, -1.0)), [0.2 * float(T[:3, 0] @ across)]])

    starts = [(q0, None)] + [(arm, roll) for arm in (q0, (0.0, 0.5, 1.0, 1.6, 0.0), (0.0, 0.2, 1.5, 1.4, 0.0))
                             for roll in (0.0, 1.0, -1.0, 2.0, -2.0)]
    for start, roll in starts:  # the roll residual has flat spots: several starting rolls
        q = np.clip(np.asarray(start, dtype=float), lower, upper)
        q[0] = np.arctan2(target[1], target[0])
        if roll is not None:
            q[4] = roll
        for _ in range(iterations):
            r = residual(q)
            if np.linalg.norm(r) < 1e-6:
                break
            J = np.stack([(residual(q + dq) - r) / 1e-6 for dq in np.eye(len(q)) * 1e-6], axis=1)
            q = np.clip(q - np.linalg.solve(J.T @ J + 1e-4 * np.eye(len(q)), J.T @ r), lower, upper)
        if np.linalg.norm(residual(q)[:3]) <= 0.002 and np.linalg.norm(residual(q)[3:]) <= 0.01:
            return q
    raise ValueError(f"no top-down pose reaches {np.round(target, 3).tolist()} (arm frame)")


def world_to_arm(twin: Twin, point_world) -> np.ndarray:
    """A world point in the arm base frame, for the base where the twin has it now."""
    from common.robot.kinematics import T_base_arm

    x, y, yaw = twin.base_pose()
    c, s = np.cos(yaw), np.sin(yaw)
    T_world_base = np.array([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    return (np.linalg.inv(T_world_base @ T_base_arm()) @ np.append(np.asarray(point_world, float), 1.0))[:3]


def object_pose_yaw(twin: Twin, obj: ObjectSpec) -> tuple[np.ndarray, float]:
    """Where ``obj`` is (world) and its yaw."""
    position, (w, x, y, z) = twin.object_pose(obj.name)
    return position, float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def grasp_plan(twin: Twin, obj: ObjectSpec, steps: int = 6) -> tuple[list[np.ndarray], np.ndarray]:
    """(descent, lift): joint positions from 10 cm above the grasp down to it in ``steps`` (a
    straight vertical line, near enough), and 10 cm up again, for a top-down grasp of ``obj`` where it lies,
    the fingers across its narrow side, as deep as the palm allows (5 mm above the object's top)
    with the finger tips 5 mm above the table."""
    position, yaw = object_pose_yaw(twin, obj)
    hx, hy = obj.half_size_m[0], obj.half_size_m[1]
    axis = yaw if hx <= hy else yaw + np.pi / 2
    half_finger = ROBOT.gripper.finger_length_m / 2  # the TCP is mid-finger: tips below, palm above
    top = twin.spec.table_height_m + 2 * obj.half_size_m[2]
    grasp_z = max(twin.spec.table_height_m + half_finger + 0.005, top + 0.005 - half_finger)
    at = world_to_arm(twin, (position[0], position[1], grasp_z))
    grasp = top_down_pose(at, axis)
    descent = [top_down_pose(at + (0, 0, h), axis, grasp) for h in np.linspace(0.10, 0.0, steps)[:-1]] + [grasp]
    return descent, descent[0]


def reachable_grasp_targets(n: int, seed: int = 0) -> list[np.ndarray]:
    """``n`` targets in the grasping workspace (``base_link`` frame: 0.25 to 0.65 m ahead, 0.3 m
    to either side, 0.1 to 0.5 m up) that ``top_down_pose`` reaches: reachable top-down by
    construction, for testing and benchmarking other solvers."""
    from common.robot.kinematics import T_base_arm

    rng = np.random.default_rng(seed)
    T_arm_base = np.linalg.inv(T_base_arm())
    out: list[np.ndarray] = []
    while len(out) < n:
        p_base = np.array([rng.uniform(0.25, 0.65), rng.uniform(-0.3, 0.3), rng.uniform(0.1, 0.5)])
        try:
            top_down_pose((T_arm_base @ np.append(p_base, 1.0))[:3], 0.0)
        except ValueError:
            continue
        out.append(p_base)
    return out


def room_ranges(seed: int, noise: bool = True) -> Callable[[], np.ndarray]:
    """The twin's room (``make_scene(seed)``) as the lidar on the robot at its start pose sees
    it: each call casts the 1081 beams (m, NaN = no return), with the twin's range noise unless
    ``noise`` is False. What a lidar emulator (``services/base/emulator.py``) serves in tests."""
    import dataclasses

    twin = Twin(make_scene(seed))
    caster = LidarCaster(twin.model, ROBOT.lidar if noise else dataclasses.replace(ROBOT.lidar, noise_m=0.0))
    return lambda: caster.scan(twin.model, twin.data, twin.rng)
