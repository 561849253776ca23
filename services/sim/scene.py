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


Layout = Literal["spread", "clutter"]
CLUTTER_COUNT = (6, 10)
"""A cluttered table's number of objects (both included)."""
TOUCH_GAP_M = (0.0005, 0.004)
"""How far apart a cluttered object is put from the neighbour it is set beside (in contact, for
the gripper's fingers: no finger goes between them)."""
TOUCH_SHARE = 0.5
"""The chance that a cluttered table's object (after the first) is set beside another (one not
beside a third already: in contact in pairs)."""
FREE_GAP_M = 0.015
"""How far a cluttered object is from every other it is not set beside (a finger fits between)."""


def make_scene(seed: int, variant: Literal["indoor", "outdoor"] = "indoor", n_objects: int | None = None,
               layout: Layout = "spread") -> SceneSpec:
    """The scene for ``seed``: the robot at the origin facing +x, a work table in front of it with
    the objects on it (some within the arm's top-down reach from where the robot stands, the
    farther ones a short drive away: in seeds 0-19, 31 of 71), a second table out of reach, walls
    or outdoor obstacles. ``layout="clutter"``: the same room with 6-10 objects on the table's
    near part, about half of them set beside another (``TOUCH_GAP_M`` apart), the rest at least
    1 cm from every other; the same seed's spread scene is not changed by it."""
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
    if layout == "clutter":
        return SceneSpec(seed, variant, tuple(boxes), tuple(_clutter(rng, table_x, table_h, n_objects)), table_h, diffuse, direction)
    objects: list[ObjectSpec] = []
    count = n_objects if n_objects is not None else int(rng.integers(3, 7))
    taken: list[tuple[float, float, float]] = []
    for i in range(count):
        kind, shape, half, r = _draw_object(rng, i)
        footprint = math.hypot(half[0], half[1])
        for _ in range(200):  # a free spot on the table, in the robot's reach
            x, y = float(rng.uniform(table_x + 0.05, table_x + 0.15)), float(rng.uniform(-0.22, 0.22))
            if all(math.hypot(x - a, y - b) > footprint + r_other + 0.03 for a, b, r_other in taken):
                break
        else:
            continue  # the table is full: fewer objects this time
        taken.append((x, y, footprint))
        objects.append(_finish_object(rng, len(objects), kind, shape, half, (x, y), table_h))
    return SceneSpec(seed, variant, tuple(boxes), tuple(objects), table_h, diffuse, direction)


def _draw_object(rng: np.random.Generator, i: int) -> tuple[str, str, tuple[float, float, float], float]:
    """Object ``i``'s kind, shape, half sizes and size draw (the first is always a cube)."""
    kind = list(OBJECT_KINDS)[0] if i == 0 else str(rng.choice(list(OBJECT_KINDS)))
    shape, size_range = OBJECT_KINDS[kind][:2]
    r = float(rng.uniform(*size_range))
    half: tuple[float, float, float]
    if shape == "box":
        half = (r, r * float(rng.uniform(0.8, 1.2)) if kind == "block" else r, r if kind == "cube" else r * 1.5)
    elif shape == "cylinder":
        half = (r, r, r * float(rng.uniform(1.4, 2.0)))
    elif shape == "ellipsoid":
        half = (r * 1.35, r, r)  # lying on its side
    else:
        half = (r, r, r)
    return kind, shape, half, r


def _finish_object(rng: np.random.Generator, index: int, kind: str, shape: str, half: tuple[float, float, float],
                   xy: tuple[float, float], table_h: float, yaw: float | None = None) -> ObjectSpec:
    """The rest of an object's draw (mass, friction, colour, yaw unless given) at ``xy`` on the table."""
    _, _, mass_range, crush, friction_range = OBJECT_KINDS[kind]
    mass, friction = float(rng.uniform(*mass_range)), float(rng.uniform(*friction_range))
    color = list(COLORS)[int(rng.integers(len(COLORS)))]
    drawn_yaw = float(rng.uniform(-math.pi, math.pi))
    return ObjectSpec(name=f"obj{index}_{kind}", kind=kind, shape=shape, half_size_m=half, mass_kg=mass, friction=friction,
                      crush_force_n=crush, color=color, position_m=(xy[0], xy[1], table_h + half[2] + 0.002),
                      yaw_rad=drawn_yaw if yaw is None else yaw)


def footprint_polygon(shape: str, half: tuple[float, float, float], xy: tuple[float, float], yaw: float, n: int = 16) -> np.ndarray:
    """An object's outline seen from above (world x, y; N x 2, convex): a box's four corners, a
    round shape's ``n``-gon around its outline (so it lies outside the true outline, never inside)."""
    c, s = math.cos(yaw), math.sin(yaw)
    if shape == "box":
        local = np.array([[half[0], half[1]], [-half[0], half[1]], [-half[0], -half[1]], [half[0], -half[1]]])
    else:
        a = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
        grow = 1.0 / math.cos(math.pi / n)  # the polygon circumscribes the ellipse
        local = np.stack([half[0] * grow * np.cos(a), half[1] * grow * np.sin(a)], axis=1)
    return local @ np.array([[c, s], [-s, c]]) + np.asarray(xy)


def separation_m(a: np.ndarray, b: np.ndarray) -> float:
    """A lower bound on the distance between two convex outlines (the largest gap along their
    edges' normals; negative where they overlap)."""
    best = -math.inf
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1) / np.linalg.norm(edges, axis=1, keepdims=True)
        pa, pb = a @ normals.T, b @ normals.T
        gaps = np.maximum(pb.min(axis=0) - pa.max(axis=0), pa.min(axis=0) - pb.max(axis=0))
        best = max(best, float(gaps.max()))
    return best


def _clutter(rng: np.random.Generator, table_x: float, table_h: float, n_objects: int | None) -> list[ObjectSpec]:
    """6-10 objects on the near part of the work table, pairs of them in contact."""
    count = n_objects if n_objects is not None else int(rng.integers(CLUTTER_COUNT[0], CLUTTER_COUNT[1] + 1))
    objects: list[ObjectSpec] = []
    outlines: list[np.ndarray] = []
    paired: set[int] = set()
    x_range, y_range = (table_x + 0.04, table_x + 0.14), (-0.20, 0.20)  # where the spread layout's objects are, and wider
    for i in range(count + 6):  # an object that finds no room is drawn again (up to 6 times in all)
        if len(objects) == count:
            break
        kind, shape, half, _ = _draw_object(rng, len(objects))
        yaw = float(rng.uniform(-math.pi, math.pi))
        alone = [j for j in range(len(objects)) if j not in paired]
        beside = bool(alone) and rng.uniform() < TOUCH_SHARE
        gap = float(rng.uniform(*TOUCH_GAP_M)) if beside else FREE_GAP_M
        placed, j = None, -1
        for _ in range(500):
            if beside:  # beside a neighbour, along a random direction, as near as the gap allows
                j = alone[int(rng.integers(len(alone)))]
                a = float(rng.uniform(-math.pi, math.pi))
                u = np.array([math.cos(a), math.sin(a)])
                centre = np.asarray(objects[j].position_m[:2])
                for d in np.arange(0.0, 0.2, 0.0005):
                    xy = centre + u * d
                    outline = footprint_polygon(shape, half, (float(xy[0]), float(xy[1])), yaw)
                    if separation_m(outline, outlines[j]) >= gap:
                        break
            else:
                xy = np.array([rng.uniform(*x_range), rng.uniform(*y_range)])
                outline = footprint_polygon(shape, half, (float(xy[0]), float(xy[1])), yaw)
            on_table = x_range[0] - 0.01 <= xy[0] <= x_range[1] + 0.03 and y_range[0] - 0.03 <= xy[1] <= y_range[1] + 0.03
            if on_table and all(separation_m(outline, other) >= (gap if k == j else FREE_GAP_M) - 1e-9 for k, other in enumerate(outlines)):
                placed = (float(xy[0]), float(xy[1]))
                break
        if placed is None:
            continue  # no room for this one: another draw
        if beside:
            paired |= {j, len(objects)}
        outlines.append(outline)
        objects.append(_finish_object(rng, len(objects), kind, shape, half, placed, table_h, yaw))
    return objects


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
