"""The digital twin's physics and devices, without any bus: a MuJoCo world stepped at the physics
rate, the commands each simulated device accepts, and what each one measures.

Devices, as the real ones behave:
- arm: position servos whose setpoint moves towards the target at each joint's speed limit, with
  the torque limited to the joint's effort;
- base: body-frame velocity commands with acceleration limits, track slip, a 0.5 s command
  timeout (the motor controllers stop by themselves), and wheel odometry that drifts;
- gripper: one motor on the fingers (force, velocity or position mode, force-limited); its current
  is ``|force| / (N per A) + friction + noise``, so it rises on contact; an object squeezed past
  its crush force is marked crushed;
- the wrist D415 and the lidar are in ``sensors.py``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import mujoco
import numpy as np

from common.errors import MobigraspError
from common.robot import ROBOT
from services.sim.scene import PROP_HALF_M, PROP_PARKED_M, ROBOT_GROUP, SceneSpec, build_mjcf

log = logging.getLogger("mobigrasp.sim")


class UnknownObject(MobigraspError, KeyError):
    """A request names an object this scene does not have."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


BASE_COMMAND_TIMEOUT_S = 0.5  # the crawler's motor controllers stop when commands stop (their CAN timeout)
GRIPPER_COMMAND_TIMEOUT_S = 0.5
PRESS_WINDOW_S = 0.01  # a press is the robot's downward force on an object averaged over this
PRESS_LOG_STEP_N = 2.0  # a press this much above the highest one logged for the object is logged (debug): a trace of its rise
TOUCH_QUIET_S = 0.5  # a contact of the hand with an object is logged again after this long apart (sim s)


@dataclass
class ObjectMotion:
    """An object moved on its support (``Twin.move_object``): a push, a conveyor, a turntable."""

    index: int
    velocity_m_s: tuple[float, float]
    yaw_rate_rad_s: float
    center_m: tuple[float, float] | None
    until_s: float


@dataclass
class GripperCommand:
    mode: str = "off"  # off | force | velocity | position
    force_n: float = 0.0
    velocity_m_s: float = 0.0
    width_m: float = 0.0
    force_limit_n: float = ROBOT.gripper.max_force_n


class Twin:
    """One simulated world. Not thread-safe: the sim service drives it from one task."""

    def __init__(self, spec: SceneSpec, physics_hz: float = 500.0, noise_seed: int | None = None, board_png: str | None = None) -> None:
        self.spec = spec
        self.model = mujoco.MjModel.from_xml_string(build_mjcf(spec, physics_hz, board_png))
        self.model.vis.quality.offsamples = 0
        self.data = mujoco.MjData(self.model)
        self.dt = float(self.model.opt.timestep)
        self.rng = np.random.default_rng(spec.seed + 1 if noise_seed is None else noise_seed)
        m = self.model
        self.arm_names = ROBOT.arm_joint_names
        self._arm_qpos = np.array([m.joint(n).qposadr[0] for n in self.arm_names])
        self._arm_qvel = np.array([m.joint(n).dofadr[0] for n in self.arm_names])
        self._arm_act = np.array([m.actuator(n).id for n in self.arm_names])
        self._arm_speed = np.array([j.velocity_rad_s for j in ROBOT.joints])
        self._arm_forcerange = m.actuator_forcerange[self._arm_act].copy()
        self._arm_effort_cap: np.ndarray | None = None
        self._arm_capped = False
        self._base_qpos = [m.joint(n).qposadr[0] for n in ("base_x", "base_y", "base_yaw")]
        self._base_qvel = [m.joint(n).dofadr[0] for n in ("base_x", "base_y", "base_yaw")]
        self._base_act = [m.actuator(n).id for n in ("base_x", "base_y", "base_yaw")]
        self._finger_qpos = m.joint("joint5").qposadr[0]
        self._finger_qvel = m.joint("joint5").dofadr[0]
        self._gripper_act = m.actuator("joint5").id
        self._pads = {m.geom("pad_left").id, m.geom("pad_right").id}
        self._robot_geoms = {i for i in range(m.ngeom) if m.geom_group[i] == ROBOT_GROUP}
        self._world_geoms = {i for i in range(m.ngeom) if m.geom_bodyid[i] == 0 and m.geom(i).name != "floor"} | {m.geom("prop").id}
        self._prop = int(m.body("prop").mocapid[0])
        self._touching: set[tuple[int, int]] = set()
        self._handled_at: dict[tuple[int, int], float] = {}  # (robot geom, object) pairs: when last in contact (sim s)
        self.collisions = 0
        """Contacts of the robot (base, arm, gripper) with walls, furniture or tables begun since
        the world was built (a contact lasting many steps counts once; objects and the floor are not
        collisions)."""
        self.object_names = [o.name for o in spec.objects]
        self._object_geom = {m.geom(o.name).id: i for i, o in enumerate(spec.objects)}
        self.crushed = [False] * len(spec.objects)
        self.peak_squeeze_n = [0.0] * len(spec.objects)
        self.squeeze_n = [0.0] * len(spec.objects)
        self.peak_press_n = [0.0] * len(spec.objects)
        """The highest net downward force of the robot on each object (a finger landing on it,
        the object pushed into its support), N, as the mean over ``PRESS_WINDOW_S`` (an impact's single-step spike of the soft contact model
        is not a press; what a finger holds for 10 ms is)."""
        self._touch_velocity = np.zeros(6)  # a robot geom's (angular, linear) velocity where it touches an object: the trace's
        self._press_logged = [0.0] * len(spec.objects)  # the last press logged (``PRESS_LOG_STEP_N``)
        self._press = np.zeros((len(spec.objects), max(1, round(PRESS_WINDOW_S / self.dt))))
        self._press_at, self._pressing = 0, False
        self._object_joint = [(m.joint(o.name).qposadr[0], m.joint(o.name).dofadr[0]) for o in spec.objects]
        self._start_xy = [tuple(self.data.qpos[a:a + 2]) for a, _ in self._object_joint]
        self.motions: list[ObjectMotion] = []
        self.arm_target = np.zeros(len(self.arm_names))
        self.gripper = GripperCommand()
        self.applied_force_n = 0.0
        self._velocity_integral = 0.0
        self._finger_ref: float | None = None  # the position loop's reference, each finger's (``_apply_gripper``)
        self._gripper_cmd_time = 0.0
        self._base_cmd = (0.0, 0.0)
        self._base_cmd_time = -math.inf
        self._base_vel = np.zeros(2)  # body-frame (v, w) after acceleration limits
        self.odom = np.zeros(3)  # x, y, yaw from wheel odometry
        self._odom_scale = 1.0 + ROBOT.base.odom_drift_linear * float(self.rng.choice([-1.0, 1.0]))
        self._contact_force = np.zeros(6)
        mujoco.mj_forward(self.model, self.data)

    # ---------------------------------------------------------------- time
    @property
    def time_s(self) -> float:
        return float(self.data.time)

    @property
    def time_ns(self) -> int:
        return int(round(self.data.time * 1e9))

    # ---------------------------------------------------------------- commands
    def set_arm_target(self, positions_rad: np.ndarray | list[float], effort_limit_nm=None) -> np.ndarray:
        """Clamp to the joint limits; returns the target that will be applied. A target that is not
        finite is refused (``ValueError``): MuJoCo would take a NaN control and reset the world.
        ``effort_limit_nm`` (per joint, N*m) caps each servo's torque from now on (a compliant
        move; never above the joint's own effort); empty or None: the joints' own limits again."""
        lower = [j.lower_rad for j in ROBOT.joints]
        upper = [j.upper_rad for j in ROBOT.joints]
        target = np.asarray(positions_rad, dtype=float)
        if target.shape != (len(ROBOT.joints),) or not np.isfinite(target).all():
            raise ValueError(f"arm target must be {len(ROBOT.joints)} finite joint positions, got {target.tolist()}")
        cap = None
        if effort_limit_nm is not None and len(effort_limit_nm):
            cap = np.asarray(effort_limit_nm, dtype=float)
            if cap.shape != target.shape or not np.isfinite(cap).all() or (cap <= 0).any():
                raise ValueError(f"arm effort limits must be {len(target)} positive torques, got {cap.tolist()}")
        self.arm_target, self._arm_effort_cap = np.clip(target, lower, upper), cap
        return self.arm_target.copy()

    def place_arm(self, positions_rad) -> None:
        """Put the arm at ``positions_rad`` at once (a reset, not a motion) and hold it there."""
        target = self.set_arm_target(positions_rad)
        self.data.qpos[self._arm_qpos] = target
        self.data.ctrl[self._arm_act] = target
        mujoco.mj_forward(self.model, self.data)

    def place_base(self, x_m: float, y_m: float, yaw_rad: float) -> None:
        """Put the base at a world pose at once (a reset, not a motion); odometry starts at zero there."""
        for i, v in zip(self._base_qpos, (x_m, y_m, yaw_rad)):
            self.data.qpos[i] = v
        mujoco.mj_forward(self.model, self.data)

    def place_prop(self, xy_m: tuple[float, float] | None) -> None:
        """Put the crate (``scene.PROP_HALF_M``) on the floor at ``xy_m`` (world), or park it under
        the floor (None): an obstacle that appears."""
        self.data.mocap_pos[self._prop] = (*xy_m, PROP_HALF_M[2]) if xy_m is not None else PROP_PARKED_M
        mujoco.mj_forward(self.model, self.data)

    def set_base_velocity(self, linear_m_s: float, angular_rad_s: float) -> tuple[float, float]:
        b = ROBOT.base
        cmd = (float(np.clip(linear_m_s, -b.max_linear_m_s, b.max_linear_m_s)),
               float(np.clip(angular_rad_s, -b.max_angular_rad_s, b.max_angular_rad_s)))
        self._base_cmd, self._base_cmd_time = cmd, self.time_s
        return cmd

    def move_object(self, name: str, velocity_m_s: tuple[float, float] = (0.0, 0.0), yaw_rate_rad_s: float = 0.0,
                    center_m: tuple[float, float] | None = None, duration_s: float = 1.0) -> None:
        """Move ``name`` on its support for ``duration_s``: at ``velocity_m_s`` (world x, y) and
        turning at ``yaw_rate_rad_s`` about ``center_m`` (world; None: about itself). Its velocity
        and position are set every physics step (friction does not slow it: a hand or a belt
        drives it; it still pushes, and is pushed by, what it touches); the
        motion ends when the gripper's pads close on it. ``UnknownObject`` for a name not in the scene."""
        if name not in self.object_names:
            raise UnknownObject(f"no object {name!r} in this scene (objects: {', '.join(self.object_names)})")
        index = self.object_names.index(name)
        self.motions = [m for m in self.motions if m.index != index]
        self.motions.append(ObjectMotion(index, velocity_m_s, yaw_rate_rad_s, center_m, self.time_s + duration_s))

    def moved_m(self, index: int) -> float:
        """How far object ``index`` is from where the world was built, horizontally, m."""
        a, _ = self._object_joint[index]
        return math.dist(self.data.qpos[a:a + 2], self._start_xy[index])

    def set_gripper(self, command: GripperCommand) -> None:
        self.gripper = command
        self._gripper_cmd_time = self.time_s

    # ---------------------------------------------------------------- stepping
    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self._apply_arm()
            self._apply_base()
            self._apply_gripper()
            carried = self._apply_object_motions()
            mujoco.mj_step(self.model, self.data)
            for qpos, xy in carried:  # where the hand or the belt puts it, whatever friction did in the step
                self.data.qpos[qpos:qpos + 2] = xy
            self._integrate_odometry()
            self._check_contacts()

    def _apply_arm(self) -> None:
        if self._arm_effort_cap is not None:
            # a servo's current limit caps its whole torque, the part that holds the arm's weight
            # included (here the joint's gravity compensation): the position loop gets the rest
            gravity = np.abs(self.data.qfrc_gravcomp[self._arm_qvel])
            limits = np.minimum(self._arm_forcerange[:, 1], np.maximum(self._arm_effort_cap - gravity, 0.05))
            self.model.actuator_forcerange[self._arm_act, 0] = -limits
            self.model.actuator_forcerange[self._arm_act, 1] = limits
            self._arm_capped = True
        elif self._arm_capped:  # the joints' own limits again
            self.model.actuator_forcerange[self._arm_act] = self._arm_forcerange
            self._arm_capped = False
        ctrl = self.data.ctrl[self._arm_act]
        step = self._arm_speed * self.dt
        self.data.ctrl[self._arm_act] = ctrl + np.clip(self.arm_target - ctrl, -step, step)

    def _apply_base(self) -> None:
        b = ROBOT.base
        want = np.array(self._base_cmd if self.time_s - self._base_cmd_time <= BASE_COMMAND_TIMEOUT_S else (0.0, 0.0))
        limits = np.array([b.max_linear_accel_m_s2, b.max_angular_accel_rad_s2]) * self.dt
        self._base_vel += np.clip(want - self._base_vel, -limits, limits)
        v, w = self._base_vel[0] * b.slip_linear, self._base_vel[1] * b.slip_angular
        yaw = self.data.qpos[self._base_qpos[2]]
        self.data.ctrl[self._base_act] = (v * math.cos(yaw), v * math.sin(yaw), w)

    def _apply_gripper(self) -> None:
        g, cmd = ROBOT.gripper, self.gripper
        if cmd.mode in ("force", "velocity") and self.time_s - self._gripper_cmd_time > GRIPPER_COMMAND_TIMEOUT_S:
            # watchdog: commands stopped; hold the present opening with no more than a light grip
            width = 2 * float(self.data.qpos[self._finger_qpos])
            cmd = self.gripper = GripperCommand("position", width_m=width, force_limit_n=min(cmd.force_limit_n, 5.0))
        q, qd = self.data.qpos[self._finger_qpos], self.data.qvel[self._finger_qvel]
        limit = min(cmd.force_limit_n, g.max_force_n)
        if cmd.mode != "position":
            self._finger_ref = None  # a position command's loop starts from where the fingers are
        if cmd.mode == "velocity":
            # the motor controller's velocity loop: PI, so that at a stall (the fingers on an object)
            # the force keeps rising to the limit, as a real one does; the integral is clamped (no windup)
            error = cmd.velocity_m_s / 2 - qd
            self._velocity_integral = float(np.clip(self._velocity_integral + 4000.0 * error * self.dt, -limit, limit))
            force = 30.0 * error + self._velocity_integral
        else:
            self._velocity_integral = 0.0
            if cmd.mode == "force":
                force = -cmd.force_n  # closing is towards smaller opening
            elif cmd.mode == "position":
                # the motor controller's position loop under its velocity limit (the ODrive driver
                # sets the gripper's top speed as vel_limit): its reference moves to the goal no
                # faster. Without it an opening finger swung out at 1 m/s, and one beside an egg crushed it
                if self._finger_ref is None:
                    self._finger_ref = float(q)
                step = g.velocity_m_s / 2 * self.dt
                self._finger_ref += float(np.clip(cmd.width_m / 2 - self._finger_ref, -step, step))
                force = 800.0 * (self._finger_ref - q) - 15.0 * qd
            else:
                force = 0.0
        self.applied_force_n = float(np.clip(force, -limit, limit))
        self.data.ctrl[self._gripper_act] = self.applied_force_n

    def _apply_object_motions(self) -> list[tuple[int, np.ndarray]]:
        """Set each moving object's velocity for the step; (qpos address, x-y after the step) each."""
        if not self.motions:
            return []
        active, carried = [], []
        for m in self.motions:
            if self.time_s >= m.until_s or self.squeeze_n[m.index] > 0.0:
                continue  # over, or the gripper has it: it stops where it is
            qpos, dof = self._object_joint[m.index]
            vx, vy = m.velocity_m_s
            w = m.yaw_rate_rad_s
            if m.center_m is not None:  # a turntable: the point turns about the centre
                px, py = self.data.qpos[qpos] - m.center_m[0], self.data.qpos[qpos + 1] - m.center_m[1]
                vx, vy = vx - w * py, vy + w * px
            self.data.qvel[dof:dof + 2] = (vx, vy)
            carried.append((qpos, self.data.qpos[qpos:qpos + 2] + (vx * self.dt, vy * self.dt)))
            # a free joint's angular velocity is in the body's frame: the world's z turned into it
            rotation = np.zeros(9)
            mujoco.mju_quat2Mat(rotation, self.data.qpos[qpos + 3:qpos + 7])
            self.data.qvel[dof + 3:dof + 6] = rotation.reshape(3, 3).T @ np.array([0.0, 0.0, w])
            active.append(m)
        self.motions = active
        return carried

    def _integrate_odometry(self) -> None:
        b = ROBOT.base
        v, w = self._base_vel  # what the wheels turn: the slip is not seen by the encoders
        ds = v * self.dt * self._odom_scale
        yaw = self.odom[2] + w * self.dt + b.odom_drift_yaw_rad_m * abs(ds)
        self.odom += (ds * math.cos(yaw), ds * math.sin(yaw), 0.0)
        self.odom[2] = math.atan2(math.sin(yaw), math.cos(yaw))

    def _check_contacts(self) -> None:
        d = self.data
        squeeze = [0.0] * len(self.crushed)
        press = [0.0] * len(self.crushed)
        touching = set()
        for i in range(d.ncon):
            c = d.contact[i]
            g1, g2 = int(c.geom1), int(c.geom2)
            if g1 in self._robot_geoms and g2 in self._world_geoms or g2 in self._robot_geoms and g1 in self._world_geoms:
                touching.add((min(g1, g2), max(g1, g2)))
                continue
            if g1 in self._robot_geoms and g2 in self._object_geom:
                obj, sign, robot = self._object_geom[g2], 1.0, g1
            elif g2 in self._robot_geoms and g1 in self._object_geom:
                obj, sign, robot = self._object_geom[g1], -1.0, g2
            else:
                continue
            if d.time - self._handled_at.get((robot, obj), -math.inf) > TOUCH_QUIET_S:
                # the trace of what the hand met: a finger landing on a neighbour, the palm on a tall one
                mujoco.mj_objectVelocity(self.model, d, mujoco.mjtObj.mjOBJ_GEOM, robot, self._touch_velocity, 0)
                log.debug("twin: %s touches %s at [%.3f, %.3f, %.3f] (world), at %.3f m/s (%.3f m/s down)", self.model.geom(robot).name,
                          self.object_names[obj], *c.pos, float(np.linalg.norm(self._touch_velocity[3:])), -float(self._touch_velocity[5]))
            self._handled_at[(robot, obj)] = float(d.time)
            mujoco.mj_contactForce(self.model, d, i, self._contact_force)
            # the contact's force on the object, in the world (the frame's rows: the normal, from
            # geom1 to geom2, and the two tangents; the force is geom1's on geom2)
            on_object = sign * (c.frame.reshape(3, 3).T @ self._contact_force[:3])
            press[obj] -= float(on_object[2])  # downward: positive
            if g1 in self._pads or g2 in self._pads:
                normal = c.frame[:3] * self._contact_force[0]
                squeeze[obj] += abs(float(math.hypot(normal[0], normal[1])))
        self.collisions += len(touching - self._touching)
        self._touching = touching
        self.squeeze_n = [force / 2 for force in squeeze]  # per side, now
        # the robot's net downward force on each object: a finger landing on it, or the object
        # pushed into the table; a held object's two tilted pads (one pushing down, the other up)
        # and the friction that carries its weight cancel, as they do in the object
        self._press[:, self._press_at] = np.maximum(press, 0.0)  # a ring of the last PRESS_WINDOW_S
        self._press_at = (self._press_at + 1) % self._press.shape[1]
        if any(press) or self._pressing:
            means = self._press.mean(axis=1)
            self._pressing = bool(means.any())
            for obj, force in enumerate(means):
                if force >= self._press_logged[obj] + PRESS_LOG_STEP_N:  # the trace of how hard, and when
                    log.debug("twin: %s pressed down with %.1f N (the %.0f ms mean)", self.object_names[obj], force, PRESS_WINDOW_S * 1000)
                    self._press_logged[obj] = float(force)
                self.peak_press_n[obj] = max(self.peak_press_n[obj], float(force))
                if force > self.spec.objects[obj].crush_force_n:
                    self._crush(obj, f"pressed down with {force:.1f} N")
        for obj, force in enumerate(squeeze):
            if force <= 0.0:
                continue
            # both pads press: the squeeze is what one side applies
            per_side = force / 2
            self.peak_squeeze_n[obj] = max(self.peak_squeeze_n[obj], per_side)
            if per_side > self.spec.objects[obj].crush_force_n:
                self._crush(obj, f"squeezed with {per_side:.1f} N a side")

    def _crush(self, obj: int, how: str) -> None:
        if not self.crushed[obj]:
            log.warning("twin: %s crushed: %s (it gives at %.0f N)", self.object_names[obj], how, self.spec.objects[obj].crush_force_n)
            self.crushed[obj] = True
            self.model.geom_rgba[self.model.geom(self.object_names[obj]).id] = (0.25, 0.2, 0.15, 1.0)

    # ---------------------------------------------------------------- measurements
    def joint_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Arm joint positions (rad), velocities (rad/s), efforts (N*m), with encoder noise."""
        q = self.data.qpos[self._arm_qpos] + self.rng.normal(0.0, 1e-4, len(self.arm_names))
        # the joint's total actuator torque: the servo's command plus the gravity it holds
        return q, self.data.qvel[self._arm_qvel].copy(), self.data.qfrc_actuator[self._arm_qvel].copy()

    def gripper_state(self) -> tuple[float, float, float, float]:
        """Opening (m), its rate (m/s), motor current (A), applied force (N)."""
        g = ROBOT.gripper
        qd = float(self.data.qvel[self._finger_qvel])
        friction = g.friction_current_a * (math.copysign(1.0, qd) if abs(qd) > 1e-3 else 0.0)
        current = abs(self.applied_force_n) / g.force_per_amp_n_a + abs(friction) + float(self.rng.normal(0.0, 0.01))
        return 2 * float(self.data.qpos[self._finger_qpos]), 2 * qd, max(current, 0.0), self.applied_force_n

    def base_pose(self) -> tuple[float, float, float]:
        """True base pose in the world (x, y, yaw)."""
        x, y, yaw = (float(self.data.qpos[i]) for i in self._base_qpos)
        return x, y, yaw

    def base_velocity(self) -> tuple[float, float]:
        """Body-frame (v, w) the wheels report."""
        return float(self._base_vel[0]), float(self._base_vel[1])

    def object_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        body = self.data.body(name)
        return body.xpos.copy(), body.xquat.copy()
