"""Contact sensing from the arm's own joint torques: the force at the tool that the measured
efforts say the world pushes on it, beyond what gravity explains.

The arm's servos report the torque they apply (``JointState.effort``, N*m: the twin's actuator
torque; a real servo's present current times its torque constant). Standing or moving slowly,
that torque is the gravity of the links (``g(q)``, from the URDF's masses, the same description
the twin is built from) plus what an outside force at the tool adds: ``tau - g(q) = J(q)^T F``.
``ContactSensor.force`` solves that for ``F`` (least squares on the TCP's linear Jacobian), and
``ContactWatch`` compares it with its value when the watch started (the model's bias and a servo's
offset cancel): a change over the threshold is a contact. No force sensor needed; a finger landing
on an object at the approach speed reads several newtons within one joint-state period.

Sensing alone does not bound the force: a stiff position servo presses tens of newtons within
the first 10 ms. ``compliant_limits`` gives per-joint torque caps (the weight held, plus what a
chosen tool force needs, plus a little) that the approach streams with its setpoints
(``JointSetpoint.effort_limit``: a current limit on the real servos), so a finger that lands on
something presses about that hard and no harder while the contact is sensed and the arm backs off.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.motion.ik import ARM_JOINTS, URDF

COMPLIANT_FLOOR_NM = 0.5
"""What a compliant move leaves each joint beyond gravity and the allowed tool force (friction,
the slow approach's acceleration)."""
ROTOR_INERTIA_KG_M2 = 0.01
"""Each servo's reflected rotor inertia (the twin's joint armature)."""


class ContactSensor:
    """The external force at the TCP (base frame, N) from joint positions and efforts."""

    def __init__(self) -> None:
        import placo  # the URDF's dynamics; imported here so the module loads without it

        self.robot = placo.RobotWrapper(str(URDF), placo.Flags.ignore_collisions)
        names = list(self.robot.joint_names())
        self._dofs = [6 + names.index(n) for n in ARM_JOINTS]  # after the floating base's six
        self._q: tuple[float, ...] | None = None

    def _at(self, q) -> None:
        q = tuple(float(v) for v in q)
        if q == self._q:
            return  # the same joint state (the torque caps and the force read the same one): kinematics as they are
        for name, value in zip(ARM_JOINTS, q):
            self.robot.set_joint(name, value)
        self.robot.update_kinematics()
        self._q = q

    def gravity(self, q) -> np.ndarray:
        """The torque each joint holds against the links' weight at ``q``, N*m."""
        self._at(q)
        return np.asarray(self.robot.generalized_gravity())[self._dofs]

    def compliant_limits(self, q, force_n: float, floor_nm: float = COMPLIANT_FLOOR_NM) -> np.ndarray:
        """Per-joint torque caps at ``q`` that let the tool push with about ``force_n`` beyond the
        arm's own weight, no more (the weight, plus the torque ``force_n`` at the tool makes on the
        joint at most, plus ``floor_nm`` for the joints' own friction and inertia)."""
        gravity = self.gravity(q)
        jacobian = np.asarray(self.robot.frame_jacobian("tcp", "local_world_aligned"))[:3, self._dofs]
        return np.abs(gravity) + force_n * np.linalg.norm(jacobian, axis=0) + floor_nm

    def force(self, q, effort, acceleration=None) -> np.ndarray:
        """``acceleration`` (rad/s^2, joint space), where known, takes the links' inertia out too."""
        effort = np.asarray(effort, dtype=float)
        if effort.shape != (len(ARM_JOINTS),) or not np.isfinite(effort).all():
            raise ValueError(f"efforts of {len(ARM_JOINTS)} joints expected, got {np.asarray(effort).tolist()}")
        residual = effort - self.gravity(q)
        if acceleration is not None:
            mass = np.asarray(self.robot.mass_matrix())[np.ix_(self._dofs, self._dofs)]
            residual = residual - (mass + ROTOR_INERTIA_KG_M2 * np.eye(len(self._dofs))) @ np.asarray(acceleration, dtype=float)
        jacobian = np.asarray(self.robot.frame_jacobian("tcp", "local_world_aligned"))[:3, self._dofs]
        force, *_ = np.linalg.lstsq(jacobian.T, residual, rcond=None)
        return force


@dataclass
class Contact:
    force_n: np.ndarray  # the change in the estimated tool force since the watch began, base frame
    magnitude_n: float


class ContactWatch:
    """Contact along one motion: ``check`` each new joint state; a ``Contact`` once the tool force
    has changed by more than ``threshold_n`` from the reference, both in the median of the last
    three states' changes (one state's spike is not a contact) and in the mean of the last two
    (an estimate that swings from state to state, up one and down the next, is not either: the
    inertia taken out with the acceleration from jittered state stamps; a contact grows from
    state to state, and is found at the same state by both). The reference is the mean of the first
    ``reference_states`` states it was given (the arm at rest: a servo still settling from the
    last move reads its own inertia and tracking error, not a contact). With ``axis`` (the
    motion's direction, base frame), what counts is the change along it: the tool pressing on
    what it runs into; the model's error across the motion is not a contact."""

    def __init__(self, sensor: ContactSensor, threshold_n: float, reference_states: int = 3, axis=None) -> None:
        self.sensor, self.threshold_n = sensor, threshold_n
        self.axis = None if axis is None else np.asarray(axis, dtype=float) / float(np.linalg.norm(axis))
        self.reference_states = reference_states
        self._first: list[np.ndarray] = []
        self.reference: np.ndarray | None = None
        self.peak_n = 0.0
        self.peak_steady_n = 0.0
        self._last: tuple[np.ndarray, float] | None = None
        self.history: list[float] = []
        """The last magnitudes (N), newest last: what a contact report shows."""
        self._changes: list[np.ndarray] = []

    def check(self, q, effort, velocity=None, stamp_s: float | None = None) -> Contact | None:
        """One joint state: positions, efforts, and (where measured) velocities with the state's
        time, from which the acceleration since the last state is taken out as inertia."""
        acceleration = None
        if velocity is not None and stamp_s is not None:
            if self._last is not None and 1e-4 < stamp_s - self._last[1] < 0.1:
                acceleration = (np.asarray(velocity, dtype=float) - self._last[0]) / (stamp_s - self._last[1])
            self._last = (np.asarray(velocity, dtype=float), stamp_s)
        force = self.sensor.force(q, effort, acceleration)
        if self.reference is None:
            self._first.append(force)
            if len(self._first) >= self.reference_states:
                self.reference = np.mean(self._first, axis=0)
            return None
        change = force - self.reference
        magnitude = self._along(change)
        self.peak_n = max(self.peak_n, magnitude)
        self.history.append(magnitude)
        del self.history[:-20]
        self._changes.append(change)
        del self._changes[:-2]
        # the median of the last three: one state's spike (a servo's step as a waypoint starts, a
        # setpoint late on a loaded machine) is not a contact; the mean of the last two: nor is an
        # estimate swinging by several newtons each way from one state to the next
        steady = min(float(np.median(self.history[-3:])), self._along(np.mean(self._changes, axis=0)))
        self.peak_steady_n = max(self.peak_steady_n, steady)
        return Contact(change, steady) if len(self.history) >= 3 and steady > self.threshold_n else None

    def _along(self, change: np.ndarray) -> float:
        """The force the tool applies: what it runs into pushes it along the motion (``axis``)."""
        return float(np.linalg.norm(change)) if self.axis is None else max(0.0, float(change @ self.axis))
