"""The twin process: steps the MuJoCo world paced to real time and plays every device on the sim
keys (``mg/<robot>/sim/...``): the wrist D415, the lidar, the arm servos, the tracks and their
odometry, the gripper motor; it publishes its clock and the ground truth, and rebuilds the world
from a seed on ``sim/reset`` (sim time and sequence numbers run on across a reset).

Sensor messages are stamped with sim time. When this machine cannot keep up, sim time runs
slower than wall time (the clock says by how much) rather than dropping sensor samples.
"""

from __future__ import annotations

import asyncio
import logging
import time
from pathlib import Path
from typing import Any

import cv2

from common.bus import keys, now_ns
from common.bus.session import Publisher
from common.robot import ROBOT
from common.runtime.service import Service
from common.schemas import (
    GripperMotorCommand,
    GripperMotorState,
    JointSetpoint,
    JointState,
    LidarScan,
    Odometry,
    Pose2D,
    RGBDFrame,
    SimClock,
    SimGroundTruth,
    SimObject,
    SimObjectMotion,
    SimProp,
    SimReset,
    SimResetDone,
    VelocityCommand,
)
from services.sim.config import SimSettings
from services.sim.scene import make_scene
from services.sim.sensors import LidarCaster, WristCamera
from services.sim.twin import GripperCommand, Twin

log = logging.getLogger("mobigrasp.sim")


class _Schedule:
    """Due times in sim seconds for one periodic output."""

    def __init__(self, hz: float) -> None:
        self.period = 1.0 / hz if hz > 0 else None
        self.next = 0.0

    def due(self, t: float) -> bool:
        if self.period is None or t + 1e-9 < self.next:
            return False
        self.next = max(self.next + self.period, t)  # never a burst to catch up: one sample per due time
        return True


class SimService(Service[SimSettings]):
    """The MuJoCo digital twin: plays every device of the robot."""

    name = "sim"
    settings_type = SimSettings

    async def run(self) -> None:
        self._build(self.settings.seed, self.settings.variant, layout=self.settings.layout)
        bus = self.bus
        self._pubs: dict[str, Publisher[Any]] = {
            "camera": bus.publisher(keys.SIM_CAMERA, camera="wrist"),
            "lidar": bus.publisher(keys.SIM_LIDAR),
            "arm": bus.publisher(keys.SIM_ARM_STATE),
            "odom": bus.publisher(keys.SIM_BASE_ODOM),
            "gripper": bus.publisher(keys.SIM_GRIPPER_STATE),
            "truth": bus.publisher(keys.SIM_TRUTH),
            "clock": bus.publisher(keys.SIM_CLOCK),
        }
        self.late: dict[str, int] = {}
        """Device commands dropped as late, by device."""
        arm = bus.subscribe(keys.SIM_ARM_COMMAND, policy="latest")
        base = bus.subscribe(keys.SIM_BASE_COMMAND, policy="latest")
        gripper = bus.subscribe(keys.SIM_GRIPPER_COMMAND, policy="fifo")
        bus.serve(keys.SIM_RESET, self._reset)
        bus.serve(keys.SIM_PROP, self._prop)
        bus.serve(keys.SIM_OBJECT_MOTION, self._move_object)
        self.tasks.create_task(self._commands(arm, self._on_arm), name="arm-commands")
        self.tasks.create_task(self._commands(base, self._on_base), name="base-commands")
        self.tasks.create_task(self._commands(gripper, self._on_gripper), name="gripper-commands")
        self.tasks.create_task(self._physics(), name="physics")
        self.set_health("ready", f"seed {self.settings.seed} ({self.settings.variant}), {len(self.twin.object_names)} objects")

    def _build(self, seed: int, variant: str, base_pose: Pose2D | None = None, layout: str = "spread") -> None:
        s = self.settings
        self.twin = Twin(make_scene(seed, variant, layout=layout), s.physics_hz)  # type: ignore[arg-type]
        self.twin.place_arm(s.start_pose_rad)
        if base_pose is not None:
            self.twin.place_base(base_pose.x_m, base_pose.y_m, base_pose.yaw_rad)
        self.camera = WristCamera(self.twin.model, noise_seed=seed + 2) if s.camera_hz > 0 else None
        self.overview: Any = None  # the record overview's mujoco.Renderer, made on the first record
        self.lidar = LidarCaster(self.twin.model)
        self._schedules = {name: _Schedule(hz) for name, hz in (
            ("camera", s.camera_hz), ("lidar", s.lidar_hz), ("arm", s.joint_state_hz), ("gripper", s.gripper_hz),
            ("odom", s.odom_hz), ("truth", s.truth_hz), ("clock", s.clock_hz), ("record", 1.0 / s.record_period_s if s.record_dir else 0.0),
        )}
        self._seq = dict.fromkeys(self._schedules, 0)
        self._intrinsics = ROBOT.camera.intrinsics()
        self._seed, self._variant = seed, variant

    # ----------------------------------------------------------------------------- commands
    @staticmethod
    async def _commands(sub, handler) -> None:
        async for message in sub:
            handler(message)

    def _late(self, what: str, stamp_ns: int) -> bool:
        """Whether a device command arrived late: stamped more than ``command_max_age_s`` before the
        twin's time. A sender on another clock (the wall clock, far ahead of the twin's) is never
        late by this; in a sim deployment every service is on the twin's clock."""
        age_s = (self.twin.time_ns - stamp_ns) / 1e9
        if age_s <= self.settings.command_max_age_s:
            return False
        self.late[what] = self.late.get(what, 0) + 1
        if self.late[what] in (1, 10, 100) or self.late[what] % 1000 == 0:
            log.warning("a late %s command dropped (%.3f s old: a backlog after an outage)", what, age_s, extra={"dropped": self.late[what]})
        return True

    def _on_arm(self, sp: JointSetpoint) -> None:
        if tuple(sp.names) != self.twin.arm_names:
            log.warning("arm setpoint for unknown joints ignored", extra={"names": ",".join(sp.names)})
            return
        if self._late("arm", sp.stamp_ns):
            return
        self.twin.set_arm_target(list(sp.position), sp.effort_limit)

    def _on_base(self, cmd: VelocityCommand) -> None:
        if self._late("base", cmd.stamp_ns):
            return
        self.twin.set_base_velocity(cmd.linear_m_s, cmd.angular_rad_s)

    def _on_gripper(self, cmd: GripperMotorCommand) -> None:
        self.twin.set_gripper(GripperCommand(cmd.mode, cmd.force_n, cmd.velocity_m_s, cmd.width_m, cmd.force_limit_n))

    async def _prop(self, request: SimProp) -> SimProp:
        self.twin.place_prop(request.position_m)
        log.info("prop placed", extra={"position": str(request.position_m)})
        return request

    async def _move_object(self, request: SimObjectMotion) -> SimObjectMotion:
        self.twin.move_object(request.name, request.velocity_m_s, request.yaw_rate_rad_s, request.center_m, request.duration_s)
        log.info("object moving", extra={"object": request.name, "velocity": str(request.velocity_m_s),
                                         "yaw_rate": request.yaw_rate_rad_s, "duration_s": request.duration_s})
        return request

    async def _reset(self, request: SimReset) -> SimResetDone:
        for renderer in (self.camera, self.overview):
            if renderer is not None:
                renderer.close()
        t, seq = self.twin.time_s, self._seq
        self._build(request.seed, request.variant, request.base_pose, request.layout)
        self.twin.data.time = t  # sim time and sequence numbers run on: consumers never see time go back
        self._seq = seq
        for schedule in self._schedules.values():
            schedule.next = t
        self._wall0 = time.monotonic() - t / self.settings.realtime_factor if self.settings.realtime_factor > 0 else time.monotonic()
        self._rtf_window: list[tuple[float, float]] = []
        log.info("world rebuilt", extra={"seed": request.seed, "variant": request.variant, "layout": request.layout})
        self.set_health("ready", f"seed {request.seed} ({request.variant}), {len(self.twin.object_names)} objects")
        return SimResetDone(stamp_ns=now_ns(), seed=request.seed, variant=request.variant, objects=tuple(self.twin.object_names))

    # ----------------------------------------------------------------------------- the loop
    async def _physics(self) -> None:
        s = self.settings
        self._wall0 = time.monotonic()
        self._rtf_window = []
        while True:
            await asyncio.sleep(0)  # let commands, queries and heartbeats in, even when behind real time
            rtf_window = self._rtf_window
            twin = self.twin
            now = time.monotonic()
            if s.realtime_factor > 0:
                behind_s = twin.time_s - (now - self._wall0) * s.realtime_factor
                if behind_s > 0:
                    await asyncio.sleep(min(behind_s / s.realtime_factor, 0.005))
                    continue
                if -behind_s > s.max_catchup_s:  # too far behind: let sim time slip, do not step in bursts
                    self._wall0 = now - twin.time_s / s.realtime_factor
                steps = max(1, min(int(-behind_s / twin.dt), int(s.max_catchup_s / twin.dt)))
            else:
                steps = 10
            # step up to the next due sample, so every sample is taken at its own sim time
            due = min((sch.next for sch in self._schedules.values() if sch.period), default=twin.time_s + steps * twin.dt)
            steps = max(1, min(steps, int(round((due - twin.time_s) / twin.dt)) or 1))
            twin.step(steps)
            rtf_window.append((now, twin.time_s))
            while rtf_window and now - rtf_window[0][0] > 1.0:
                rtf_window.pop(0)
            self._publish_due(rtf_window)

    def _publish_due(self, rtf_window: list[tuple[float, float]]) -> None:
        twin, t = self.twin, self.twin.time_s
        stamp = twin.time_ns
        sch = self._schedules
        joint_state = None
        arm_due = sch["arm"].due(t)
        camera_due = self.camera is not None and sch["camera"].due(t)
        if arm_due or camera_due:
            q, qd, effort = twin.joint_state()
            joint_state = JointState(stamp_ns=stamp, names=twin.arm_names, position=tuple(q.tolist()),
                                     velocity=tuple(qd.tolist()), effort=tuple(effort.tolist()))
            if arm_due:
                self._pubs["arm"].put(joint_state)
        if camera_due:
            color, depth = self.camera.render(twin.data)  # type: ignore[union-attr]
            self._pubs["camera"].put(RGBDFrame(
                stamp_ns=stamp, sequence=self._next("camera"), camera_id="wrist", color=color, depth=depth,
                depth_scale_m=ROBOT.camera.depth_scale_m, intrinsics=self._intrinsics, joint_state=joint_state))
        if sch["lidar"].due(t):
            lid = self.lidar
            self._pubs["lidar"].put(LidarScan(
                stamp_ns=stamp, sequence=self._next("lidar"), angle_min_rad=lid.angle_min, angle_increment_rad=lid.angle_increment,
                range_min_m=lid.spec.min_range_m, range_max_m=lid.spec.max_range_m, scan_time_s=1.0 / lid.spec.rate_hz,
                ranges_m=lid.scan(twin.model, twin.data, twin.rng)))
        if sch["gripper"].due(t):
            width, velocity, current, force = twin.gripper_state()
            self._pubs["gripper"].put(GripperMotorState(stamp_ns=stamp, sequence=self._next("gripper"), width_m=width,
                                                        velocity_m_s=velocity, current_a=current, applied_force_n=force))
        if sch["odom"].due(t):
            x, y, yaw = twin.odom
            v, w = twin.base_velocity()
            self._pubs["odom"].put(Odometry(stamp_ns=stamp, frame_id="odom", pose=Pose2D(x_m=x, y_m=y, yaw_rad=yaw),
                                            linear_m_s=v, angular_rad_s=w))
        if sch["truth"].due(t):
            self._pubs["truth"].put(self.ground_truth())
        if sch["clock"].due(t):
            rtf = 0.0
            if len(rtf_window) > 1 and rtf_window[-1][0] > rtf_window[0][0]:
                rtf = (rtf_window[-1][1] - rtf_window[0][1]) / (rtf_window[-1][0] - rtf_window[0][0])
            self._pubs["clock"].put(SimClock(stamp_ns=now_ns(), sim_time_ns=stamp, realtime_factor=rtf))
        if sch["record"].due(t):
            self._record()

    def _next(self, name: str) -> int:
        self._seq[name] += 1
        return self._seq[name]

    def ground_truth(self) -> SimGroundTruth:
        twin = self.twin
        objects = []
        for i, spec in enumerate(twin.spec.objects):
            pos, quat = twin.object_pose(spec.name)
            objects.append(SimObject(
                name=spec.name, kind=spec.kind, position_m=tuple(pos.tolist()), orientation_wxyz=tuple(quat.tolist()),
                segmentation_id=int(twin.model.geom(spec.name).id), crushed=twin.crushed[i],
                peak_squeeze_n=twin.peak_squeeze_n[i], crush_force_n=spec.crush_force_n, peak_press_n=twin.peak_press_n[i],
                moved_m=twin.moved_m(i)))
        x, y, yaw = twin.base_pose()
        return SimGroundTruth(stamp_ns=twin.time_ns, sim_time_ns=twin.time_ns, seed=self._seed, base_position_m=(x, y, 0.0),
                              base_yaw_rad=yaw, objects=tuple(objects), collisions=twin.collisions)

    def _record(self) -> None:
        import mujoco

        directory = Path(self.settings.record_dir)  # type: ignore[arg-type]
        directory.mkdir(parents=True, exist_ok=True)
        if self.overview is None:
            self.overview = mujoco.Renderer(self.twin.model, 480, 640)
        overview = self.overview
        overview.update_scene(self.twin.data, camera="overview")
        frame = self._seq["record"] = self._seq["record"] + 1
        cv2.imwrite(str(directory / f"overview_{frame:05d}.png"), cv2.cvtColor(overview.render(), cv2.COLOR_RGB2BGR))
        if self.camera is not None:
            color, depth = self.camera.render(self.twin.data)
            cv2.imwrite(str(directory / f"wrist_{frame:05d}.png"), cv2.cvtColor(color, cv2.COLOR_RGB2BGR))
            cv2.imwrite(str(directory / f"wrist_depth_{frame:05d}.png"), depth)
