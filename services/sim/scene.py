"""The twin's world: a room with walls, furniture and tables, graspable objects on the table in
front of the robot, and lighting, drawn from a seed (same seed, same scene). ``variant="outdoor"``
has no walls, scattered obstacles and harder light.

``SceneSpec`` is the plan (plain data, testable); ``build_mjcf`` turns it into one MJCF document
with the robot from ``common.robot.mjcf``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from common.robot import ROBOT
from common.robot.mjcf import robot_body, robot_sections

# Geom groups: 0 environment, 1 robot, 2 objects. The lidar sees 0 and 2, the camera everything.
ENV, ROBOT_GROUP, OBJECTS = 0, 1, 2
PROP_HALF_M = (0.15, 0.15, 0.3)
PROP_PARKED_M = (0.0, 0.0, -PROP_HALF_M[2] - 0.05)
"""A crate that tests and benchmarks put in the robot's way (``sim/prop``). Until then it waits
under the floor, where no sensor sees it: parked far away instead, it would grow the model's
extent, and with it the renderer's near plane (the wrist camera would lose what is close)."""

OBJECT_KINDS = {
    # kind: (shape, size range (m), mass range (kg), crush force (N), friction range)
    "cube": ("box", (0.025, 0.035), (0.08, 0.3), 200.0, (0.8, 1.2)),
    "block": ("box", (0.02, 0.03), (0.05, 0.2), 120.0, (0.7, 1.1)),
    "can": ("cylinder", (0.025, 0.033), (0.15, 0.4), 60.0, (0.6, 1.0)),
    "cup": ("cylinder", (0.03, 0.038), (0.05, 0.15), 15.0, (0.6, 0.9)),
    "ball": ("sphere", (0.025, 0.035), (0.05, 0.2), 40.0, (0.9, 1.3)),
    "egg": ("ellipsoid", (0.02, 0.024), (0.05, 0.07), 6.0, (0.5, 0.8)),
}
COLORS = {
    "red": (0.85, 0.1, 0.1), "green": (0.1, 0.7, 0.2), "blue": (0.1, 0.25, 0.85), "yellow": (0.95, 0.85, 0.1),
    "orange": (0.95, 0.5, 0.05), "purple": (0.55, 0.2, 0.7), "white": (0.92, 0.92, 0.9), "black": (0.06, 0.06, 0.06),
}


@dataclass(frozen=True)
class ObjectSpec:
    name: str
    kind: str
    shape: str
    half_size_m: tuple[float, float, float]
    mass_kg: float
    friction: float
    crush_force_n: float
    color: str
    position_m: tuple[float, float, float]
    yaw_rad: float


@dataclass(frozen=True)
class BoxSpec:
    """A static box (wall, furniture, table part), centre and half sizes in the world frame."""

    name: str
    center_m: tuple[float, float, float]
    half_size_m: tuple[float, float, float]
    yaw_rad: float = 0.0
    rgba: tuple[float, float, float, float] = (0.7, 0.65, 0.6, 1.0)


@dataclass(frozen=True)
class SceneSpec:
    seed: int
    variant: Literal["indoor", "outdoor"]
    boxes: tuple[BoxSpec, ...]
    objects: tuple[ObjectSpec, ...]
    table_height_m: float
    light_diffuse: float
    light_direction: tuple[float, float, float]
    floor_rgb: tuple[float, float, float] = field(default=(0.55, 0.55, 0.52))


def _table(name: str, x: float, y: float, yaw: float, length: float, width: float, height: float) -> list[BoxSpec]:
    top = BoxSpec(f"{name}_top", (x, y, height - 0.015), (length / 2, width / 2, 0.015), yaw, (0.55, 0.38, 0.22, 1))
    legs = []
    c, s = math.cos(yaw), math.sin(yaw)
    for i, (dx, dy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
        lx, ly = dx * (length / 2 - 0.03), dy * (width / 2 - 0.03)
        legs.append(BoxSpec(f"{name}_leg{i}", (x + c * lx - s * ly, y + s * lx + c * ly, (height - 0.03) / 2),
                            (0.02, 0.02, (height - 0.03) / 2), yaw, (0.4, 0.3, 0.2, 1)))
    # aprons under the top on all four sides, down to below the lidar's plane (a work bench's
    # modesty panels): what a planar lidar sees of a table is its outline, not four thin legs
    aprons = []
    low = 0.12
    for i, (dx, dy, hx, hy) in enumerate(((1, 0, 0.005, width / 2 - 0.03), (-1, 0, 0.005, width / 2 - 0.03),
                                          (0, 1, length / 2 - 0.03, 0.005), (0, -1, length / 2 - 0.03, 0.005))):
        lx, ly = dx * (length / 2 - 0.035), dy * (width / 2 - 0.035)
        aprons.append(BoxSpec(f"{name}_apron{i}", (x + c * lx - s * ly, y + s * lx + c * ly, (low + height - 0.03) / 2),
                              (hx, hy, (height - 0.03 - low) / 2), yaw, (0.45, 0.32, 0.2, 1)))
    return [top, *legs, *aprons]


def make_scene(seed: int, variant: Literal["indoor", "outdoor"] = "indoor", n_objects: int | None = None) -> SceneSpec:
    """The scene for ``seed``: the robot at the origin facing +x, a work table in front of it with
    the objects on it (some within the arm's top-down reach from where the robot stands, the
    farther ones a short drive away: in seeds 0-19, 31 of 71), a second table out of reach, walls
    or outdoor obstacles."""
    rng = np.random.default_rng(seed)
    boxes: list[BoxSpec] = []
    table_h = float(rng.uniform(0.28, 0.42))
    table_x = float(rng.uniform(0.36, 0.42))  # near edge: just in front of the base (its front is at 0.31 m)
    boxes += _table("work_table", table_x + 0.25, float(rng.uniform(-0.1, 0.1)), 0.0, 0.5, 0.8, table_h)
    far_y = float(rng.choice([-1, 1]) * rng.uniform(1.2, 1.8))
    boxes += _table("far_table", float(rng.uniform(1.5, 2.5)), far_y, float(rng.uniform(-0.5, 0.5)), 0.8, 0.5, table_h)
    if variant == "indoor":
        half_x, half_y = float(rng.uniform(3.0, 4.0)), float(rng.uniform(2.5, 3.5))
        cx = half_x - 1.5  # the robot stands 1.5 m from the back wall
        for name, center, half in (
            ("wall_front", (cx + half_x, 0.0, 0.6), (0.05, half_y, 0.6)),
            ("wall_back", (cx - half_x, 0.0, 0.6), (0.05, half_y, 0.6)),
            ("wall_left", (cx, half_y, 0.6), (half_x, 0.05, 0.6)),
            ("wall_right", (cx, -half_y, 0.6), (half_x, 0.05, 0.6)),
        ):
            boxes.append(BoxSpec(name, center, half, 0.0, (0.85, 0.85, 0.8, 1)))
        for i in range(int(rng.integers(2, 5))):  # cabinets and shelves along the side walls
            side = 1 if i % 2 == 0 else -1
            w, d, h = float(rng.uniform(0.4, 1.0)), float(rng.uniform(0.3, 0.5)), float(rng.uniform(0.5, 1.1))
            x = float(rng.uniform(cx - half_x + 1.0, cx + half_x - 1.0))
            boxes.append(BoxSpec(f"cabinet{i}", (x, side * (half_y - d / 2 - 0.05), h / 2), (w / 2, d / 2, h / 2), 0.0,
                                 (*rng.uniform(0.3, 0.8, 3).round(3), 1.0)))
        diffuse, direction = float(rng.uniform(0.5, 0.8)), (0.0, 0.0, -1.0)
    else:
        for i in range(int(rng.integers(4, 8))):  # rocks, posts and crates in the open
            r, a = float(rng.uniform(2.0, 6.0)), float(rng.uniform(-math.pi, math.pi))
            size = rng.uniform(0.1, 0.5, 3)
            boxes.append(BoxSpec(f"obstacle{i}", (r * math.cos(a), r * math.sin(a), float(size[2])), tuple(size.tolist()),
                                 float(rng.uniform(0, math.pi)), (0.45, 0.42, 0.35, 1)))
        diffuse, direction = float(rng.uniform(0.8, 1.0)), tuple(np.round(rng.uniform(-0.5, 0.5, 2), 3).tolist()) + (-1.0,)
    objects: list[ObjectSpec] = []
    count = n_objects if n_objects is not None else int(rng.integers(3, 7))
    kinds = list(OBJECT_KINDS)
    names = list(COLORS)
    taken: list[tuple[float, float, float]] = []
    for i in range(count):
        kind = kinds[0] if i == 0 else str(rng.choice(kinds))  # there is always a cube to grasp
        shape, size_range, mass_range, crush, friction_range = OBJECT_KINDS[kind]
        r = float(rng.uniform(*size_range))
        if shape == "box":
            half = (r, r * float(rng.uniform(0.8, 1.2)) if kind == "block" else r, r if kind == "cube" else r * 1.5)
        elif shape == "cylinder":
            half = (r, r, r * float(rng.uniform(1.4, 2.0)))
        elif shape == "ellipsoid":
            half = (r * 1.35, r, r)  # lying on its side
        else:
            half = (r, r, r)
        footprint = math.hypot(half[0], half[1])
        for _ in range(200):  # a free spot on the table, in the robot's reach
            x, y = float(rng.uniform(table_x + 0.05, table_x + 0.15)), float(rng.uniform(-0.22, 0.22))
            if all(math.hypot(x - a, y - b) > footprint + r_other + 0.03 for a, b, r_other in taken):
                break
        else:
            continue  # the table is full: fewer objects this time
        taken.append((x, y, footprint))
        objects.append(ObjectSpec(
            name=f"obj{len(objects)}_{kind}", kind=kind, shape=shape, half_size_m=half, mass_kg=float(rng.uniform(*mass_range)),
            friction=float(rng.uniform(*friction_range)), crush_force_n=crush,
            color=names[int(rng.integers(len(names)))], position_m=(x, y, table_h + half[2] + 0.002),
            yaw_rad=float(rng.uniform(-math.pi, math.pi)),
        ))
    return SceneSpec(seed, variant, tuple(boxes), tuple(objects), table_h, diffuse, direction)


def _v(values) -> str:
    return " ".join(f"{float(v):.6g}" for v in values)


def _quat_yaw(yaw: float) -> str:
    return _v((math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)))


def _geom(obj: ObjectSpec) -> str:
    hx, hy, hz = obj.half_size_m
    size = {"box": (hx, hy, hz), "cylinder": (hx, hz), "sphere": (hx,), "ellipsoid": (hx, hy, hz)}[obj.shape]
    rgba = (*COLORS[obj.color], 1.0)
    # round things get rolling friction (condim 6) so that they settle on the table instead of rolling off
    contact = 'friction="{:.4g} 0.03 0.02" condim="6"' if obj.shape in ("sphere", "ellipsoid") else 'friction="{:.4g} 0.01 0.001" condim="4"'
    return (f'<geom name="{obj.name}" type="{obj.shape}" size="{_v(size)}" rgba="{_v(rgba)}" group="{OBJECTS}" '
            f'{contact.format(obj.friction)} contype="1" conaffinity="3" solref="0.004 1"/>')


def build_mjcf(spec: SceneSpec, physics_hz: float = 500.0, board_png: str | None = None) -> str:
    """One MJCF document: world, robot, objects. Robot geoms are moved to group 1. With
    ``board_png`` (the image of ``common.robot.calibration.TARGET``), the calibration board lies
    on the work table, in front of the objects."""
    robot = robot_body(ROBOT).replace("<geom ", f'<geom group="{ROBOT_GROUP}" ')
    boxes = "\n".join(
        f'    <geom name="{b.name}" type="box" pos="{_v(b.center_m)}" size="{_v(b.half_size_m)}" quat="{_quat_yaw(b.yaw_rad)}" '
        f'rgba="{_v(b.rgba)}" group="{ENV}" contype="1" conaffinity="1"/>'
        for b in spec.boxes
    )
    objects = "\n".join(
        f'    <body name="{o.name}" pos="{_v(o.position_m)}" quat="{_quat_yaw(o.yaw_rad)}">\n'
        f'      <freejoint name="{o.name}"/>\n      <inertial pos="0 0 0" mass="{o.mass_kg:.5g}" diaginertia="{_v(_inertia(o))}"/>\n'
        f'      {_geom(o)}\n    </body>'
        for o in spec.objects
    )
    d = spec.light_diffuse
    board, board_asset = "", ""
    if board_png is not None:
        from common.robot.calibration import TARGET

        top = next(b for b in spec.boxes if b.name == "work_table_top")
        w, h = TARGET.size_m
        pos = (top.center_m[0] - top.half_size_m[0] + h / 2 + 0.03, top.center_m[1], top.center_m[2] + top.half_size_m[2] + 0.0005)
        board_asset = (f'<asset><texture name="charuco" type="2d" file="{board_png}"/>'
                       '<material name="charuco" texture="charuco" texuniform="false" texrepeat="1 1"/></asset>')
        # the plane's x runs along the board's long side; turned so it lies across the robot's view
        board = (f'    <geom name="calibration_board" type="plane" size="{w / 2:.6g} {h / 2:.6g} 0.01" pos="{_v(pos)}" '
                 f'quat="{_quat_yaw(1.5707963)}" material="charuco" group="{ENV}" contype="0" conaffinity="0"/>\n')
    return f"""<mujoco model="mobigrasp_twin_seed{spec.seed}">{board_asset}
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{1.0 / physics_hz:.6g}" integrator="implicitfast" cone="elliptic" impratio="10" noslip_iterations="2"><flag multiccd="enable"/></option>
  <visual><global offwidth="1280" offheight="960"/><quality shadowsize="0"/><headlight ambient="0.35 0.35 0.35" diffuse="0.3 0.3 0.3"/></visual>
  <worldbody>
    <light name="sun" directional="true" pos="0 0 4" dir="{_v(spec.light_direction)}" diffuse="{d:.3g} {d:.3g} {d:.3g}" castshadow="false"/>
    <geom name="floor" type="plane" size="30 30 0.1" rgba="{_v((*spec.floor_rgb, 1.0))}" group="{ENV}" contype="2" conaffinity="2"/>
    <camera name="overview" pos="-1.2 -1.6 1.6" xyaxes="0.8 -0.6 0 0.3 0.4 0.87" fovy="60"/>
{board}{boxes}
    <body name="prop" mocap="true" pos="{_v(PROP_PARKED_M)}">
      <geom name="prop" type="box" size="{_v(PROP_HALF_M)}" rgba="0.6 0.45 0.25 1" group="{ENV}" contype="1" conaffinity="1"/>
    </body>
{objects}
{_indent(robot, 4)}
  </worldbody>
{_indent(robot_sections(ROBOT), 2)}
</mujoco>
"""


def _inertia(o: ObjectSpec) -> tuple[float, float, float]:
    hx, hy, hz = o.half_size_m
    m = o.mass_kg
    if o.shape == "box":
        return (m * (hy * hy + hz * hz) / 3, m * (hx * hx + hz * hz) / 3, m * (hx * hx + hy * hy) / 3)
    if o.shape == "cylinder":
        return (m * (3 * hx * hx + 4 * hz * hz) / 12, m * (3 * hx * hx + 4 * hz * hz) / 12, m * hx * hx / 2)
    return (0.4 * m * (hy * hy + hz * hz) / 2, 0.4 * m * (hx * hx + hz * hz) / 2, 0.4 * m * (hx * hx + hy * hy) / 2)


def _indent(text: str, n: int) -> str:
    return "\n".join(" " * n + line for line in text.splitlines())


def export_scene(path: str, seed: int, variant: Literal["indoor", "outdoor"] = "indoor") -> str:
    """Write the scene of ``seed`` as one MJCF file (to look at in MuJoCo's viewer, or to start a
    hand-made scene from). Returns the path."""
    with open(path, "w") as f:
        f.write(build_mjcf(make_scene(seed, variant)))
    return path
