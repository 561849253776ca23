"""A grasp rig for tests and benchmarks (never for services): the twin stepped in real time in
this process, one object of a chosen kind on the work table where a top-down grasp reaches it,
the arm moved by joint targets, and the twin's gripper motor as a ``GripperMotor`` driver, so
that the gripper's emulator, CAN driver and control loop run on it unchanged."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import time

import numpy as np

from common.schemas import GripperMotorCommand, GripperMotorState
from services.gripper.drivers import GripperMotor, clamp_motor_command
from services.sim.scene import OBJECT_KINDS, ObjectSpec, make_scene
from services.sim.truth import grasp_plan
from services.sim.twin import GripperCommand, Twin


def one_object_scene(kind: str, seed: int = 3, mass_kg: float | None = None, friction: float | None = None):
    """The scene of ``seed`` with only one ``kind`` object, 0.1 m past the table's near edge on the
    robot's axis (in reach), at the middle of its kind's size range (mass and friction too,
    unless given)."""
    spec = make_scene(seed, n_objects=1)
    shape, (r0, r1), (m0, m1), crush, (f0, f1) = OBJECT_KINDS[kind]
    r = (r0 + r1) / 2
    half = {"box": (r, r, r if kind == "cube" else r * 1.5), "cylinder": (r, r, r * 1.7), "ellipsoid": (r * 1.35, r, r),
            "sphere": (r, r, r)}[shape]
    edge = min(b.center_m[0] - b.half_size_m[0] for b in spec.boxes if b.name == "work_table_top")
    obj = ObjectSpec(name=f"obj0_{kind}", kind=kind, shape=shape, half_size_m=half, mass_kg=mass_kg if mass_kg is not None else (m0 + m1) / 2,
                     friction=friction if friction is not None else (f0 + f1) / 2, crush_force_n=crush, color="red",
                     position_m=(edge + 0.10, 0.0, spec.table_height_m + half[2] + 0.002), yaw_rad=0.3)
    return dataclasses.replace(spec, objects=(obj,))


TOUCH_N = 0.3  # a squeeze above this (per side) is the pads touching the object


class TwinGripperMotor(GripperMotor):
    """The rig twin's gripper motor, in process (what ``SimGripperMotor`` is over the bus)."""

    def __init__(self, rig: GraspRig) -> None:
        super().__init__()
        self.rig = rig

    def send(self, command: GripperMotorCommand) -> GripperMotorCommand:
        self._require()
        applied = clamp_motor_command(command)
        self.rig.twin.set_gripper(GripperCommand(applied.mode, applied.force_n, applied.velocity_m_s, applied.width_m, applied.force_limit_n))
        return applied

    async def read_state(self, timeout_s: float) -> GripperMotorState:
        self._require()
        async with asyncio.timeout(timeout_s):  # not wait_for: that can swallow a cancellation on 3.11
            return await self.rig.next_gripper_state()


class GraspRig:
    def __init__(self, kind: str, seed: int = 3, gripper_hz: float = 200.0, **object_overrides: float) -> None:
        self.twin = Twin(one_object_scene(kind, seed, **object_overrides))
        self.obj = self.twin.spec.objects[0]
        self.descent, self.lift = grasp_plan(self.twin, self.obj)
        self.twin.place_arm(self.descent[0])
        self.twin.set_gripper(GripperCommand("position", width_m=0.085))
        self.twin.step(300)  # the object settles, the fingers open
        self.motor = TwinGripperMotor(self)
        self._period = 1.0 / gripper_hz
        self._states: asyncio.Queue[GripperMotorState] = asyncio.Queue(maxsize=1)
        self._task: asyncio.Task | None = None
        self._seq = 0
        self.touched_at: float | None = None  # monotonic time the pads touched the object, once watching
        self.watch_touch = False

    async def __aenter__(self) -> GraspRig:
        await self.motor.connect()
        self._task = asyncio.create_task(self._physics(), name="rig-physics")
        return self

    async def __aexit__(self, *exc: object) -> None:
        assert self._task is not None
        self._task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._task
        await self.motor.close()

    async def next_gripper_state(self) -> GripperMotorState:
        return await self._states.get()

    async def _physics(self) -> None:
        twin = self.twin
        start, next_state = time.monotonic() - twin.time_s, twin.time_s  # sim time runs on from the settled scene
        while True:
            behind = (time.monotonic() - start) - twin.time_s
            if behind > 0:
                twin.step(max(1, min(int(behind / twin.dt), 25)))
                if self.watch_touch and self.touched_at is None and twin.squeeze_n[0] > TOUCH_N:
                    self.touched_at = time.monotonic()
            if twin.time_s >= next_state:
                next_state += self._period
                width, velocity, current, force = twin.gripper_state()
                self._seq += 1
                state = GripperMotorState(stamp_ns=int(twin.time_s * 1e9), sequence=self._seq, width_m=width, velocity_m_s=velocity,
                                          current_a=current, applied_force_n=force)
                if self._states.full():
                    self._states.get_nowait()
                self._states.put_nowait(state)
            await asyncio.sleep(0.002)

    async def descend(self) -> None:
        """From above the object down to the grasp pose, through the descent's waypoints."""
        for q in self.descent[1:]:
            await self.move_arm(q, tolerance_rad=0.01 if q is self.descent[-1] else 0.03)

    async def move_arm(self, q, timeout_s: float = 6.0, tolerance_rad: float = 0.01) -> None:
        """Joint targets, and wait until the servos are there."""
        self.twin.set_arm_target(q)
        deadline = time.monotonic() + timeout_s
        while np.max(np.abs(self.twin.joint_state()[0] - np.asarray(q))) > tolerance_rad:
            if time.monotonic() > deadline:
                raise TimeoutError(f"the arm did not reach {np.round(q, 3).tolist()} in {timeout_s} s")
            await asyncio.sleep(0.02)

    def object_height_m(self) -> float:
        return float(self.twin.object_pose(self.obj.name)[0][2])

    @property
    def crushed(self) -> bool:
        return bool(self.twin.crushed[0])

    @property
    def peak_squeeze_n(self) -> float:
        return float(self.twin.peak_squeeze_n[0])


class GripperStack:
    """The gripper's own code on a rig: the emulated ODrive on a virtual CAN channel with the rig's
    motor, the ``odrive`` driver on the same channel, the control loop running (``states``: every
    ``GripperState`` it produced)."""

    def __init__(self, rig: GraspRig, channel: str, settings=None) -> None:
        from services.gripper.config import GripperSettings
        from services.gripper.drivers.odrive import OdriveCan
        from services.gripper.emulator import OdriveEmulator
        from services.gripper.loop import GripperLoop

        self.rig = rig
        self.settings = settings or GripperSettings()
        self.emulator = OdriveEmulator(rig.motor, channel)
        self.driver = OdriveCan("virtual", channel, heartbeat_timeout_s=self.settings.heartbeat_timeout_s,
                                feedback_timeout_s=self.settings.feedback_timeout_s)
        self.loop = GripperLoop(self.driver, self.settings)
        self.states: list = []
        self._n = 0

    async def __aenter__(self) -> GripperStack:
        await self.emulator.start()
        await self.driver.connect()
        self._task = asyncio.create_task(self.loop.run(self.states.append), name="gripper-loop")
        return self

    async def __aexit__(self, *exc: object) -> None:
        self._task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._task
        await self.driver.close()
        await self.emulator.stop()

    def command(self, mode: str, **fields) -> None:
        from common.schemas import GripperCommand

        self._n += 1
        self.loop.command(GripperCommand(stamp_ns=time.monotonic_ns(), command_id=f"rig-{self._n}", mode=mode, **fields))

    async def until(self, predicate, timeout_s: float = 5.0):
        """The first new state for which ``predicate(state)`` holds; TimeoutError with the last phase."""
        start = len(self.states)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for state in self.states[start:]:
                if predicate(state):
                    return state
            await asyncio.sleep(0.01)
        last = self.states[-1] if self.states else None
        raise TimeoutError(f"no such gripper state in {timeout_s} s; last: {last}")
