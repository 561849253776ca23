"""Mass properties and shapes of the links, derived from the description (shared by the URDF and
MJCF generators, so both simulators and the planner see the same bodies)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.robot.description import ROBOT, Robot


@dataclass(frozen=True)
class LinkBody:
    """A link as a capsule from ``start`` to ``end`` (link frame, m), with its mass at the middle
    and the inertia of a solid cylinder of the same length and radius, about its centre."""

    name: str
    start_m: tuple[float, float, float]
    end_m: tuple[float, float, float]
    radius_m: float
    mass_kg: float

    @property
    def com_m(self) -> tuple[float, float, float]:
        x, y, z = (np.add(self.start_m, self.end_m) / 2).tolist()
        return x, y, z

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(np.subtract(self.end_m, self.start_m)))

    def inertia_kg_m2(self) -> np.ndarray:
        """3x3 inertia about the centre of mass, in the link frame."""
        m, r, h = self.mass_kg, self.radius_m, max(self.length_m, self.radius_m)
        axial = 0.5 * m * r * r
        transverse = m * (3 * r * r + h * h) / 12.0
        axis = np.subtract(self.end_m, self.start_m)
        norm = np.linalg.norm(axis)
        u = axis / norm if norm > 1e-9 else np.array([0.0, 0.0, 1.0])
        return transverse * np.eye(3) + (axial - transverse) * np.outer(u, u)


def arm_links(robot: Robot = ROBOT) -> list[LinkBody]:
    """One body per arm joint: from the joint to where the next joint's DH row starts."""
    links = []
    for i, joint in enumerate(robot.joints):
        end = (joint.a_m, 0.0, joint.d_m)
        if math.hypot(joint.a_m, joint.d_m) < 1e-6:  # a wrist joint with no offset: a short hub
            end = (0.0, 0.0, 0.04)
        links.append(LinkBody(f"link{i}", (0.0, 0.0, 0.0), end, joint.link_radius_m, joint.link_mass_kg))
    return links


def box_inertia(mass_kg: float, size_m: tuple[float, float, float]) -> tuple[float, float, float]:
    x, y, z = size_m
    return (mass_kg * (y * y + z * z) / 12, mass_kg * (x * x + z * z) / 12, mass_kg * (x * x + y * y) / 12)


def rotation_to_quat_wxyz(R: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z) of a rotation matrix (Shepperd's method)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = (0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s)
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = ((R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s)
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = ((R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s)
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = ((R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s)
    n = math.sqrt(sum(c * c for c in q))
    w, x, y, z = (c / n for c in q)
    return (w, x, y, z) if w >= 0 else (-w, -x, -y, -z)
