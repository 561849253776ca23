"""Inverse kinematics for the 5-DoF arm with placo, on the generated URDF, and the reachability
check that says where the base should stand when a target is out of reach.

A 5-DoF arm (base yaw, three pitches, wrist roll) cannot take every 6-D pose, so the TCP
*position* is a hard requirement and the *approach* is what the arm allows: ``top`` (the tool
pointing down), ``oblique`` (down, tilted ``OBLIQUE_TILT_RAD`` outwards, away from the shoulder:
it reaches farther, the wrist link leaning back over the arm), ``front`` (the tool horizontal,
along the line from the shoulder to the target), or ``auto`` (top-down where it reaches, else
front). The wrist roll then turns the fingers' closing
axis (the flange's x axis) onto ``closing_yaw_rad``, the direction across the object's narrow side
seen from above. placo solves the weighted tasks (position strongly, the approach axis, the
closing axis, a light posture regularization) under the URDF's joint limits, from several seeds;
the solution is accepted when the position error is under ``POSITION_TOL_M`` and the approach
within ``APPROACH_TOL_RAD``. Frames: the ``base_link`` frame of the robot (x forward, z up).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from common.errors import MobigraspError
from common.robot import ROBOT
from common.robot.kinematics import T_base_arm

URDF = Path(__file__).resolve().parents[2] / "common" / "robot" / "generated" / "mobigrasp.urdf"
ARM_JOINTS = ROBOT.arm_joint_names
POSITION_TOL_M = 0.001
APPROACH_TOL_RAD = math.radians(5.0)
Approach = Literal["top", "oblique", "front", "auto"]
OBLIQUE_TILT_RAD = math.radians(30.0)
"""The ``oblique`` approach's tilt from straight down, outwards: the most a grasp takes."""
OBLIQUE_TILTS_RAD = (math.radians(10.0), math.radians(20.0), OBLIQUE_TILT_RAD)
"""The tilts a grasp plan tries in turn, the least first: the more the hand tilts, the farther
its fingers shift sideways as they come down (``grasp_plan.approach_sweep``)."""
SEEDS = ((0.0, 0.6, 1.0, 1.5, 0.0), (0.0, 0.2, 1.4, 1.5, 0.0), (0.0, 0.9, 0.5, 1.7, 0.0), (0.0, 0.4, 0.4, 0.8, 0.0),
         (0.0, -0.2, 0.9, 1.6, 0.0))


class IKError(MobigraspError, ValueError):
    """A target the arm cannot take; the message says why (and where the base could stand)."""


@dataclass(frozen=True)
class IKResult:
    q: np.ndarray  # joint0..joint4, rad
    approach: str  # "top" or "front"
    position_error_m: float
    approach_error_rad: float
    closing_error_rad: float | None
    iterations: int

    @property
    def ok(self) -> bool:
        return self.position_error_m <= POSITION_TOL_M and self.approach_error_rad <= APPROACH_TOL_RAD


@dataclass(frozen=True)
class Standoff:
    """Where the base should stand (``base_link`` frame now: x, y, yaw) to reach the target."""

    x_m: float
    y_m: float
    yaw_rad: float
    distance_m: float  # how far the base has to go


class ArmIK:
    def __init__(self, urdf: Path = URDF, iterations: int = 60) -> None:
        import placo  # the URDF's own kinematics; imported here so the module loads without it

        self.robot = placo.RobotWrapper(str(urdf), placo.Flags.ignore_collisions)
        self.solver = placo.KinematicsSolver(self.robot)
        self.solver.mask_fbase(True)
        self.solver.enable_joint_limits(True)
        self.iterations = iterations
        self._position = self.solver.add_position_task("tcp", np.zeros(3))
        self._position.configure("tcp_position", "soft", 100.0)
        self._axis = self.solver.add_axisalign_task("tcp", np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -1.0]))
        self._axis.configure("approach", "soft", 1.0)
        self._closing = self.solver.add_axisalign_task("tcp", np.array([1.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0]))
        self._closing.configure("closing_axis", "soft", 0.0)
        self._posture = self.solver.add_joints_task()
        self._posture.configure("posture", "soft", 1e-4)
        self._shoulder = (T_base_arm() @ np.array([0.0, 0.0, ROBOT.joints[0].d_m, 1.0]))[:3]

    # ---------------------------------------------------------------------------- kinematics
    def set_q(self, q) -> None:
        for name, value in zip(ARM_JOINTS, q):
            self.robot.set_joint(name, float(value))
        self.robot.update_kinematics()

    def q(self) -> np.ndarray:
        return np.array([self.robot.get_joint(n) for n in ARM_JOINTS])

    def tcp(self, q=None) -> np.ndarray:
        """T_base_tcp for ``q`` (or the present solution)."""
        if q is not None:
            self.set_q(q)
        return np.array(self.robot.get_T_world_frame("tcp"))

    # --------------------------------------------------------------------------------- solve
    def approach_axis(self, target: np.ndarray, approach: str, tilt_rad: float = OBLIQUE_TILT_RAD) -> np.ndarray:
        """The direction the tool moves in along the approach (``top``: down; ``front``: away
        from the shoulder; ``oblique``: down, tilted ``tilt_rad`` away from the shoulder)."""
        if approach == "top":
            return np.array([0.0, 0.0, -1.0])
        horizontal = target[:2] - self._shoulder[:2]
        n = np.linalg.norm(horizontal)
        out = np.array([*(horizontal / n), 0.0]) if n > 1e-6 else np.array([1.0, 0.0, 0.0])
        if approach == "oblique":
            return out * math.sin(tilt_rad) + np.array([0.0, 0.0, -math.cos(tilt_rad)])
        return out

    def _solve_from(self, target: np.ndarray, axis: np.ndarray, closing: np.ndarray | None, seed, aim: bool = True) -> IKResult:
        q0 = np.array(seed, dtype=float)
        if aim:  # the base yaw facing the target
            q0[0] = math.atan2(target[1] - self._shoulder[1], target[0] - self._shoulder[0])
        lower = np.array([j.lower_rad for j in ROBOT.joints])
        upper = np.array([j.upper_rad for j in ROBOT.joints])
        self.set_q(np.clip(q0, lower, upper))
        self._position.target_world = target
        self._axis.targetAxis_world = axis
        if closing is not None:
            self._closing.targetAxis_world = closing
            self._closing.configure("closing_axis", "soft", 0.5)
        else:
            self._closing.configure("closing_axis", "soft", 0.0)
        self._posture.set_joints({n: float(v) for n, v in zip(ARM_JOINTS, self.q())})
        n = 0
        for n in range(1, self.iterations + 1):
            self.robot.update_kinematics()
            self.solver.solve(True)
            self.robot.update_kinematics()
            if n % 10 == 0 and np.linalg.norm(self.tcp()[:3, 3] - target) < POSITION_TOL_M * 0.1:
                break
        T = self.tcp()
        approach_err = math.acos(float(np.clip(T[:3, 2] @ axis, -1.0, 1.0)))
        closing_err = None
        if closing is not None:  # the fingers' axis is symmetric: x or -x will do
            closing_err = math.acos(float(np.clip(abs(T[:3, 0] @ closing), 0.0, 1.0)))
        return IKResult(self.q(), "", float(np.linalg.norm(T[:3, 3] - target)), approach_err, closing_err, n)

    def solve(self, target_base_m, approach: Approach = "auto", closing_yaw_rad: float | None = None, seed=None,
              tolerance_m: float = POSITION_TOL_M, tilt_rad: float = OBLIQUE_TILT_RAD) -> IKResult:
        """Joint positions putting the TCP at ``target_base_m`` (``base_link`` frame) with the given
        approach; raises ``IKError`` when no seed reaches it. ``seed`` (joint positions, such as
        the previous waypoint's) is tried first, so that a path's solutions stay on one branch.
        ``tolerance_m`` loosens the position for poses on the way (a pre-grasp pose);
        ``tilt_rad``: the ``oblique`` approach's tilt."""
        target = np.asarray(target_base_m, dtype=float)
        if target.shape != (3,) or not np.all(np.isfinite(target)):
            raise IKError(f"IK target must be three finite coordinates, got {target_base_m!r}")
        best: IKResult | None = None
        best_ok = False
        for mode in (("top", "front") if approach == "auto" else (approach,)):
            axis = self.approach_axis(target, mode, tilt_rad)
            closing = None
            if closing_yaw_rad is not None:
                closing = np.array([math.cos(closing_yaw_rad), math.sin(closing_yaw_rad), 0.0])
                if mode == "front":  # tool horizontal: the fingers close across, horizontally or vertically
                    side = np.cross(axis, [0.0, 0.0, 1.0])
                    closing = side if abs(side @ closing) >= math.sqrt(0.5) else np.array([0.0, 0.0, 1.0])
                elif mode == "oblique":  # the closing direction seen from above, in the tilted tool's plane
                    closing = closing - (closing @ axis) * axis
                    closing /= np.linalg.norm(closing)
            # the fingers are symmetric: from a seed, turn the wrist the short way; without one,
            # take the closing direction that leaves the wrist roll nearest the middle of its range
            if closing is not None and seed is not None and self.tcp(np.asarray(seed, dtype=float))[:3, 0] @ closing < 0:
                closing = -closing
            closings = [closing] if closing is None or seed is not None else [closing, -closing]
            found: list[IKResult] = []
            for direction in closings:
                starts = [(np.asarray(seed, dtype=float), False)] if seed is not None else []
                for start, aim in starts + [(np.asarray(s), True) for s in SEEDS]:
                    result = self._solve_from(target, axis, direction, start, aim)
                    result = IKResult(result.q, mode, result.position_error_m, result.approach_error_rad, result.closing_error_rad,
                                      result.iterations)
                    ok = result.position_error_m <= tolerance_m and result.approach_error_rad <= APPROACH_TOL_RAD
                    if best is None or (ok, -result.position_error_m) > (best_ok, -best.position_error_m):
                        best, best_ok = result, ok
                    if ok:
                        found.append(result)
                        break
                if found and abs(found[-1].q[4]) <= math.pi / 2:
                    break
            if found:
                return min(found, key=lambda r: abs(r.q[4]))
        assert best is not None
        raise IKError(f"target {np.round(target, 3).tolist()} not reachable with a {approach} approach: best position error "
                      f"{best.position_error_m * 1000:.1f} mm, approach error {math.degrees(best.approach_error_rad):.1f} deg")

    # ------------------------------------------------------------------------------ reachability
    def reach_radius_m(self, height_m: float, approach: str = "top") -> tuple[float, float]:
        """(closest, farthest) horizontal distance from the shoulder at which a target at
        ``height_m`` (base frame) is reachable with the approach, measured by solving."""
        found = []
        for r in np.arange(0.15, ROBOT.reach_m + 0.05, 0.02):
            try:
                self.solve(self._shoulder + (r, 0.0, height_m - self._shoulder[2]), approach)  # type: ignore[arg-type]
                found.append(float(r))
            except IKError:
                pass
        if not found:
            raise IKError(f"no {approach} approach reaches height {height_m:.3f} m at any distance")
        return min(found), max(found)

    def standoff(self, target_base_m, approach: str = "top", margin_m: float = 0.06) -> Standoff:
        """Where the base should stand so that ``target_base_m`` is comfortably reachable: facing
        the target, ``margin_m`` inside the far end of the reachable band for its height (the
        far end keeps the base's front off the table the target stands on; the margin absorbs
        the base's stopping error and a view that moves the target a little)."""
        target = np.asarray(target_base_m, dtype=float)
        near, far = self.reach_radius_m(float(target[2]), approach)
        want = max(far - margin_m, min((near + far) / 2, near + margin_m))
        offset = self._shoulder[0]  # the shoulder is ahead of the base origin
        yaw = math.atan2(target[1], target[0])
        distance_from_base_origin = want + offset
        x = target[0] - distance_from_base_origin * math.cos(yaw)
        y = target[1] - distance_from_base_origin * math.sin(yaw)
        return Standoff(float(x), float(y), float(yaw), float(math.hypot(x, y)))
