"""The motion service process: the arm driver, its state on the bus, and jerk-limited streamed
motion to what ``motion/command`` asks (joints, a point through IK, hold, halt).

At ``control_hz`` the streamer (ruckig) advances one cycle towards the present target and the
setpoint goes to the arm driver; what the driver applied (after clamping) is published on
``arm/applied``. Safety: a command older than ``command_max_age_s``, stamped more than 0.1 s in
the future, or repeating a command id of its sender is refused; the safety latch
(``common/runtime/safety.py``: engaged, or no fresh ``safety/state``) halts at once through ruckig
(stop category 2: the servos stay powered and hold where the ramp ends) and refuses every command
and goal until it is released, after which nothing moves until a new command or goal; joint state older
than ``stale_state_s`` while moving gives a controlled stop (ruckig's velocity interface), and the
arm does not move again until a new command arrives. This process's own stall (frozen, starved)
longer than ``stall_stop_s`` while moving, or during a grasp, is a controlled stop too, and ends
the grasp; the states queued during a stall are not taken for where the arm is. A point out of reach is refused with the
standoff pose the base would need; a motion that fails the pre-execution check (``check.py``:
joint range, floor, the base's body, self-collision) is refused with the reason.

The grasp action (``motion/grasp``, ``grasp.py``) runs one goal at a time on the same streamer;
while it runs, ``joints`` and ``point`` commands are refused and ``halt``/``hold`` stop it. The
service watches the vision, gripper and base processes for it: their liveliness tokens (gone)
and their heartbeats (silent for ``heartbeat_timeout_s``: frozen).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time

import numpy as np

from common.bus import keys
from common.bus.action import ActionServer
from common.robot import ROBOT
from common.robot.kinematics import T_base_arm, fk
from common.runtime.driver import DriverError
from common.runtime.freshness import DuplicateCommand, RecentIds, stamp_problem
from common.runtime.liveness import HeartbeatWatch
from common.runtime.safety import FIRST_SAFETY_STATE_S, start_gate
from common.runtime.service import Service
from common.schemas import ArmCommand, JointSetpoint, JointState, JointTrajectory, TrajectoryPoint
from services.motion.check import PlanRejected, check_motion, plan_motion
from services.motion.config import MotionSettings
from services.motion.contact import ContactSensor
from services.motion.drivers import ARM_DRIVERS
from services.motion.grasp import GraspRun
from services.motion.ik import ArmIK, IKError
from services.motion.trajectory import JointStreamer, TrajectoryError

log = logging.getLogger("mobigrasp.motion")

MAX_STEPS_PER_CYCLE = 3
"""On the twin's clock, the most trajectory steps one control cycle streams (``_due_steps``): a
twin faster than real time, or a cycle late, catches up this far; a longer lag is let slip."""


def frozen(gap_s: float, cpu_s: float, computed_s: float, stall_s: float) -> bool:
    """Whether a gap of ``gap_s`` between two control cycles was this process not running (frozen,
    starved: its thread got under a quarter of the time, ``cpu_s``) for longer than ``stall_s``,
    rather than busy with a grasp's own computation (``computed_s`` of it in ``computing``: the
    arm stands meanwhile, and on a loaded machine the planning gets only a share of the time)."""
    return cpu_s < 0.25 * gap_s and gap_s - computed_s > stall_s


class MotionService(Service[MotionSettings]):
    """Motion control: IK, reachability, streamed jerk-limited motion, the grasp action."""

    name = "motion"
    settings_type = MotionSettings

    async def run(self) -> None:
        s = self.settings
        self.arm = ARM_DRIVERS.load(s.arm_driver, self.bus, s, **(s.dynamixel.model_dump() if s.arm_driver == "dynamixel" else {}))
        await self.arm.connect()
        self.resources.push_async_callback(self.arm.close)
        self.ik = ArmIK()
        self.contact = ContactSensor()
        self.effort_limit: tuple[float, ...] = ()  # torque caps streamed with the setpoints (a compliant approach)
        self._streamed_ns: int | None = None  # on the twin's clock: the time the trajectory has been streamed up to
        self.streamer = JointStreamer(1.0 / s.control_hz, s.collaborative_speed_scale if s.collaborative else 1.0)
        self.state: JointState | None = None
        self._state_at = 0.0  # when the newest state arrived (monotonic)
        self._live_at = 0.0  # states that arrive before this are the backlog of a stall (monotonic)
        self._control_at = time.monotonic()  # the control loop's last cycle
        self._computed_s = 0.0  # spent in ``computing`` since that cycle
        self.moving = False
        self.refused = 0
        self._command_ids = RecentIds()
        self.last = ""
        self._seq = 0
        self._joint_state = self.bus.publisher(keys.JOINT_STATE)
        self._applied = self.bus.publisher(keys.ARM_APPLIED)
        self._trajectory = self.bus.publisher(keys.ARM_TRAJECTORY)
        self._plan_seq = 0
        self.tasks.create_task(self._states(), name="arm-state")
        self.tasks.create_task(self._commands(self.bus.subscribe(keys.ARM_COMMAND, policy="fifo")), name="arm-commands")
        self.controlled_stop = ""  # why the arm last stopped on its own (cleared by the next command)
        self._resync = False  # stopped on a stale joint state: hold the measured pose once it is back
        self.grasp: GraspRun | None = None
        self.alive: dict[str, set[str]] = {"vision": set(), "gripper": set(), "base": set()}
        for service in self.alive:
            self.tasks.create_task(self._liveliness(service), name=f"alive-{service}")
        self.heartbeats = HeartbeatWatch(self.bus, self.alive, s.heartbeat_timeout_s)
        self.tasks.create_task(self.heartbeats.run(), name="heartbeats")
        self.safety = start_gate(self, self._safety_stop)
        self.gripper_command = self.bus.publisher(keys.GRIPPER_COMMAND)
        self.grasps = ActionServer(self.bus, keys.GRASP, self._grasp, check=self._grasp_check, clock_ns=self.clock.now_ns)
        self.resources.push_async_callback(self.grasps.close)
        self.tasks.create_task(self._control(), name="arm-control")
        await self.safety.first_state(FIRST_SAFETY_STATE_S)

    async def _liveliness(self, service: str) -> None:
        with self.bus.watch_liveliness(keys.ALIVE.wildcard(self.bus.robot, service=service)) as watch:
            async for sample in watch:
                (self.alive[service].discard if sample.deleted else self.alive[service].add)(sample.key)
                if sample.deleted:
                    log.warning("%s is gone: %s", service, sample.key)

    @property
    def estop(self) -> str | None:
        """Why the arm must stay stopped (the safety latch), or None."""
        return self.safety.stopped

    def _safety_stop(self, reason: str) -> None:
        """The gate just closed: halt now (the first ramp setpoint goes out at once, not a period later)."""
        self.last = f"stopped: {reason}"
        if self.moving:
            self.streamer.halt()
            self._step()

    def _grasp_check(self, goal) -> str | None:
        if self.estop:
            return f"stopped: {self.estop}"
        if goal.speed_scale <= 0.0:
            return "speed_scale must be above 0"
        if self.state is None:
            return "no joint state from the arm yet"
        return None

    async def _grasp(self, ctx):
        self.controlled_stop = ""
        self.arm.enable()
        self.grasp = GraspRun(self, ctx, bus=self.bus, now_ns=self.clock.now_ns, settings=self.settings, alive=self.alive,
                              heartbeats=self.heartbeats, send_gripper=self.gripper_command.put)
        try:
            return await self.grasp.run()
        finally:
            self.grasp = None

    # --------------------------------------------------------- what the grasp action drives
    def current_q(self) -> np.ndarray:
        """Where the arm is heading now (the streamer's position while moving, else measured)."""
        if self.moving:
            return np.array(self.streamer.inp.current_position)
        if self.state is None:
            raise DriverError("no joint state from the arm yet")
        measured = np.array(self.state.position[: len(ROBOT.joints)])  # a servo at its limit may read a hair past it
        return np.clip(measured, [j.lower_rad for j in ROBOT.joints], [j.upper_rad for j in ROBOT.joints])

    def tcp_m(self) -> np.ndarray:
        """The TCP position now (``base_link``), from the measured joints."""
        q = self.state.position[: len(ROBOT.joints)] if self.state is not None else self.current_q()
        return (T_base_arm() @ fk(q, "tcp"))[:3, 3]

    def speed_scale(self, wanted: float) -> float:
        return min(wanted, self.settings.collaborative_speed_scale if self.settings.collaborative else 1.0)

    def _state_problem(self, now: float | None = None) -> str | None:
        """Why the newest joint state may not be taken for where the arm is now (a motion must
        not start from it), or None. After a stall of this process (frozen, starved) the states
        queued meanwhile arrive first: none counts until the control loop has seen the stall
        and the burst is through (``stale_state_s`` after it)."""
        now = time.monotonic() if now is None else now
        if self.state is None:
            return "no joint state from the arm yet"
        stalled = now - self._control_at
        if stalled > self.settings.stall_stop_s:
            return f"motion's control loop has not run for {stalled:.2f} s (this process stalled): nothing starts on what it knew before"
        if self._state_at < self._live_at:
            return "no joint state since motion's control loop stalled (the states queued meanwhile are old)"
        if now - self._state_at > self.settings.stale_state_s:
            return "no fresh joint state"
        return None

    async def fresh_state(self) -> None:
        """Wait for a joint state received from now on (the motion starts where the arm is now,
        not where it was before a long computation); ``PlanRejected`` if none comes in time."""
        since = time.monotonic()
        while self._state_at < since or self._state_problem() is not None:
            waited = time.monotonic() - max(since, self._live_at)  # after a stall, from the end of its burst
            if waited > self.settings.stale_state_s:
                raise PlanRejected(f"no fresh joint state within {self.settings.stale_state_s:g} s ({self._state_problem() or 'none came'})")
            await asyncio.sleep(0.002)

    @contextlib.contextmanager
    def computing(self):
        """A grasp's own computation on this loop (IK, the pre-execution check): the control loop
        waits meanwhile and the arm stands; that time is not taken for a stall of this process
        (a grasp started on a loaded machine ended so, the planning alone past ``stall_stop_s``).
        A motion under way stops on a stall all the same."""
        start = time.monotonic()
        try:
            yield
        finally:
            self._computed_s += time.monotonic() - start

    def start_move(self, q, scale: float, support=None) -> None:
        """Stream to ``q`` after the pre-execution check (``PlanRejected`` says why not)."""
        if self.controlled_stop:  # the arm stopped on its own during a grasp: the grasp ends, nothing new starts
            raise PlanRejected(self.controlled_stop)
        problem = self._state_problem()
        if problem:
            raise PlanRejected(problem)
        if not self.moving:
            self.streamer.reset(self.current_q())
        self._resync = False  # a new move starts from the measured pose: no hold pending over it
        self._planned(q, scale, (support,) if support is not None else ())
        self.streamer.set_target(q)
        self.moving = True

    def _planned(self, target, scale: float, obstacles=()) -> None:
        """The pre-execution check of the motion from where the arm is (or is heading) to
        ``target``, the speed scale it streams at (the collaborative tool-speed cap), and the
        plan on ``motion/trajectory`` for a preview."""
        s = self.settings
        plan = plan_motion(self.current_q(), target, tuple(obstacles), dt_s=1.0 / s.control_hz, speed_scale=scale,
                           tool_speed_cap_m_s=s.collaborative_tool_speed_m_s if s.collaborative else None)
        self.streamer.set_speed_scale(plan.speed_scale)
        self._plan_seq += 1
        self._trajectory.put(JointTrajectory(stamp_ns=self.clock.now_ns(), plan_id=f"plan-{self._plan_seq}", names=ROBOT.arm_joint_names,
                                             points=tuple(TrajectoryPoint(time_from_start_s=t, position=q) for t, q in plan.samples)))

    def retarget(self, q) -> None:
        """Move the target of the motion under way (no stop); refused by the check, it keeps the old one."""
        stalled = time.monotonic() - self._control_at
        if stalled > self.settings.stall_stop_s:  # the control loop stops this motion when it runs next
            log.warning("retarget refused: motion's control loop has not run for %.2f s", stalled)
            return
        try:
            check_motion(self.current_q(), q, dt_s=1.0 / self.settings.control_hz, speed_scale=self.streamer.speed_scale)
        except PlanRejected as exc:
            log.warning("retarget refused: %s", exc)
            return
        self.streamer.set_target(q)
        self.moving = True

    def at(self, q, tolerance_rad: float = 2e-3) -> bool:
        return bool(np.abs(np.array(self.streamer.inp.current_position) - np.asarray(q)).max() < tolerance_rad)

    @property
    def halted(self) -> bool:
        """The streamer's last move was halted, not finished."""
        return bool(self.streamer.halted)

    def halt(self, why: str) -> None:
        self.streamer.halt()
        self.last = f"halt: {why}"

    def limit_effort(self, limits: tuple[float, ...] | None) -> None:
        self.effort_limit = tuple(float(x) for x in limits) if limits is not None else ()

    def hold_measured(self, why: str) -> None:
        """Stop now where the arm is measured (a contact: the setpoint that presses goes away)."""
        self.last = f"held where measured: {why}"
        self._hold_measured(why)

    async def _states(self) -> None:
        healthy: bool | None = None
        reported: tuple[str, ...] = ()
        while True:
            try:
                state = await self.arm.read_state(self.settings.state_timeout_s)
            except TimeoutError:
                if healthy is not False:
                    self.device_health("arm", False, f"no data from the arm for {self.settings.state_timeout_s:g} s")
                    healthy = False
                continue
            self.state, self._state_at = state, time.monotonic()
            self._joint_state.put(state)
            faults = self.arm.faults
            if healthy is not True or faults != reported:
                self.device_health("arm", not faults, f"arm faults: {', '.join(faults)}" if faults else "")
                healthy, reported = True, faults

    def _refuse(self, command: ArmCommand, why: str) -> None:
        self.refused += 1
        self.last = f"{command.mode} refused: {why}"
        log.warning(self.last, extra={"command_id": command.command_id})

    async def _commands(self, commands) -> None:
        async for command in commands:
            self.command(command)

    def command(self, command: ArmCommand) -> None:
        stale = stamp_problem(command.stamp_ns, self.clock.now_ns(), self.settings.command_max_age_s)
        if stale:
            return self._refuse(command, stale)
        try:
            self._command_ids.check(command.source, command.command_id)
        except DuplicateCommand as exc:
            return self._refuse(command, str(exc))
        if self.estop:
            return self._refuse(command, f"stopped: {self.estop}")
        if command.mode == "halt" or (command.mode == "hold" and self.grasp is not None):
            self.halt(f"{command.mode} command")
            if self.grasp is not None:
                self.controlled_stop = f"{command.mode} command {command.command_id}"
            return
        if self.grasp is not None:
            return self._refuse(command, f"grasp goal {self.grasp.ctx.goal_id} is running (halt or cancel it first)")
        self.controlled_stop = ""
        self._resync = False  # a new command starts from the measured pose: no hold pending over it
        self.arm.enable()  # a new command re-arms a driver after a fault
        problem = self._state_problem()
        if problem or self.state is None:
            return self._refuse(command, problem or "no joint state from the arm yet")
        measured = np.array(self.state.position[: len(ROBOT.joints)])
        if not self.moving:  # start from where the arm is
            self.streamer.reset(measured)
        try:
            scale = min(command.speed_scale, self.settings.collaborative_speed_scale if self.settings.collaborative else 1.0)
            self.streamer.set_speed_scale(scale)
            if command.mode == "hold":
                self.streamer.set_target(measured if not self.moving else self.streamer.inp.current_position)
            elif command.mode == "joints":
                if len(command.joint_target) != len(ROBOT.joints):
                    return self._refuse(command, f"joint_target needs {len(ROBOT.joints)} positions, got {len(command.joint_target)}")
                self._planned(command.joint_target, scale)
                self.streamer.set_target(command.joint_target)
            else:
                assert command.point_base_m is not None  # validated by the message
                try:
                    solution = self.ik.solve(command.point_base_m, command.approach)
                except IKError as exc:
                    try:
                        stand = self.ik.standoff(command.point_base_m)
                        where = f"; the base could stand at x={stand.x_m:.2f} y={stand.y_m:.2f} yaw={stand.yaw_rad:.2f}"
                    except IKError:
                        where = ""
                    return self._refuse(command, f"{exc}{where}")
                self._planned(solution.q, scale)
                self.streamer.set_target(solution.q)
        except (TrajectoryError, PlanRejected) as exc:
            return self._refuse(command, str(exc))
        self.moving = True
        self.last = f"{command.mode} {command.command_id}"
        log.info("arm command", extra={"command_id": command.command_id, "mode": command.mode})


    async def _control(self) -> None:
        s = self.settings
        period = 1.0 / s.control_hz
        next_t = last_t = resumed_t = time.monotonic()
        last_cpu = time.thread_time()
        while True:
            now, cpu = time.monotonic(), time.thread_time()
            gap = now - last_t
            computed, self._computed_s = self._computed_s, 0.0
            not_run = frozen(gap, cpu - last_cpu, computed, s.stall_stop_s)
            last_cpu = cpu
            if gap > s.stale_state_s:
                # this process stalled: the states queued meanwhile (in the sockets, in the
                # subscription) come in a burst now, the oldest first; none of them says where
                # the arm is now, and none is taken for it until the burst is through
                resumed_t = now
                self._live_at = now + s.stale_state_s
            if gap > s.stall_stop_s and (self.moving or (self.grasp is not None and not_run)):
                # frozen (SIGSTOP, starved): the servos held the last setpoint meanwhile and stand
                # there. Carrying on would be a restart nobody asked for (ISO 3691-4), and a ramp
                # from the trajectory's own state (still at speed) would drag the arm on: stop
                # streaming, and hold the measured pose once a fresh state is in. A grasp ends
                # even if the arm stood still: what it knew of the target and of the other
                # services is as old as the stall
                log.error("control loop stalled %.2f s %s", gap, "while moving: stopped, holding the measured pose" if self.moving else "during a grasp: it ends")
                self._resync = self._resync or self.moving  # standing still, the servos hold the setpoint they had
                self.moving = False
                self.last = self.controlled_stop = f"controlled stop: motion's control loop stalled {gap:.2f} s"
            last_t = self._control_at = now
            self.safety.check()  # a latch gone quiet closes the gate here (and halts through _safety_stop)
            if self.moving:
                if min(now - self._state_at, now - resumed_t) > s.stale_state_s and not self.streamer.halted:
                    log.error("joint state stale while moving: controlled stop")
                    self.streamer.halt()
                    self.last = self.controlled_stop = "controlled stop: joint state stale"
                    self._resync = True
                for _ in range(self._due_steps(period)):
                    self._step()
                    if not self.moving:  # there, or streaming stopped
                        break
            else:
                self._streamed_ns = None
            if self._resync and self._state_problem(now) is None:
                self._hold_measured()
            grasp = f"grasp {self.grasp.ctx.goal_id}: {self.grasp.phase}" if self.grasp is not None else ""
            detail = "; ".join(x for x in ("moving" if self.moving else "idle", grasp, self.last,
                                           f"{self.refused} commands refused" if self.refused else "") if x)
            self.set_health("ready", (f"STOPPED ({self.estop}); " if self.estop else "") + detail)
            next_t = max(next_t + period, time.monotonic() - period)  # after a stall: on with the rate, no burst of catch-up steps
            await asyncio.sleep(max(0.0, next_t - time.monotonic()))

    def _due_steps(self, period_s: float) -> int:
        """How many trajectory steps (of ``period_s`` each) this control cycle streams: one on the
        wall clock; on the twin's clock, as many periods as its time went on by since the last
        (at most ``MAX_STEPS_PER_CYCLE``; a longer lag is let slip), so the arm runs at the
        planned speed in the twin's physics. A loaded machine slows the twin below real time;
        streamed at one step per wall period, the arm ran up to 1/(real-time factor) faster there
        than planned (under four busy loops a finger landing on a block at the fragile approach's
        speed came down at 0.05-0.07 m/s and pressed it 17.6 and 23.2 N; at the speed planned,
        0.03 m/s and 8.5-11.6 N)."""
        if self.clock.source != "sim":
            return 1
        now, period_ns = self.clock.now_ns(), int(period_s * 1e9)
        if self._streamed_ns is None or now < self._streamed_ns - period_ns:  # under way from now (or the twin was reset)
            self._streamed_ns = now
            return 1
        due = (now - self._streamed_ns) // period_ns
        if due > MAX_STEPS_PER_CYCLE:
            self._streamed_ns = now - MAX_STEPS_PER_CYCLE * period_ns
            due = MAX_STEPS_PER_CYCLE
        self._streamed_ns += due * period_ns
        return int(due)

    def _hold_measured(self, why: str = "joint state back after a stale-state stop") -> None:
        """After a stop on a stale joint state, or on this process's own stall, a fresh state is in:
        hold where the arm is measured to be. The trajectory's own state ran on (a ramp, or still
        at speed); a servo cut off from it (a link or bus outage, this process frozen) stayed at the
        last setpoint it got, and must not be dragged on from there."""
        self._resync = False
        if self.state is None:
            return  # called on a fresh state only
        measured = np.array(self.state.position[: len(ROBOT.joints)])
        log.warning("%s: holding the measured pose", why)
        self.streamer.reset(measured)
        self.moving = False
        zero = np.zeros_like(measured)
        try:
            self._send(measured, zero, zero)
        except DriverError as exc:
            log.error("the hold at the measured pose was not sent: %s", exc)

    def _send(self, position, velocity, acceleration) -> None:
        """One setpoint to the driver; what it applied goes out on the bus (``DriverError`` passes)."""
        self._seq += 1
        self._applied.put(self.arm.send(JointSetpoint(
            stamp_ns=self.clock.now_ns(), sequence=self._seq, names=ROBOT.arm_joint_names, position=tuple(np.asarray(position).tolist()),
            velocity=tuple(np.asarray(velocity).tolist()), acceleration=tuple(np.asarray(acceleration).tolist()),
            effort_limit=self.effort_limit)))

    def _step(self) -> None:
        """One streaming cycle: ruckig's next setpoint to the driver, what it applied on the bus."""
        try:
            sp = self.streamer.step()
            self._send(sp.position, sp.velocity, sp.acceleration)
            if sp.finished:
                self.moving = False
        except (DriverError, TrajectoryError) as exc:
            log.error("arm streaming stopped: %s", exc)
            self.moving = False
            self.controlled_stop = f"arm streaming stopped: {exc}"
