"""The base service process: wiring between the bus, the base's drivers and the navigation logic.

It relays odometry (``base/odom``) and scans (``base/scan``), runs SLAM or localization on every
scan (``base/pose``: the pose in the map), serves the map (``base/map``) and initial poses
(``base/localize``), and runs the Navigate action (``base/navigate``: to a pose, or the approach to
a tracked target from ``vision/track``). One control loop at ``control_hz`` is the only writer to
the motors: it takes the active goal's command, else a fresh ``base/cmd_vel`` (teleop; older than
``teleop_timeout_ms``, or while a goal runs, it is not used), else zero; speed and acceleration
limits (``drive.py``) shape it, the collision monitor on the live scan has the last word (a scan
older than ``scan_timeout_s`` stops the base), and the safety latch (``common/runtime/safety.py``:
engaged, or no fresh ``safety/state``) or stale odometry holds the base at zero. A stop ends the
running goal, and teleop must send zero before it moves the base again; a ``base/cmd_vel``
stamped too old or in the future is refused. A goal that names its ``requester`` ends when that
service's heartbeat goes silent (a grasp's approach, when motion freezes or dies).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections import deque

import numpy as np

from common.bus import Subscription, keys
from common.bus.action import ActionServer
from common.errors import ConfigError, MobigraspError
from common.frozen import fresh_only
from common.robot import ROBOT
from common.robot.kinematics import T_base_arm
from common.robot.pose_history import PoseHistory
from common.runtime.driver import DriverError, relay_stream
from common.runtime.freshness import stamp_problem
from common.runtime.liveness import HeartbeatWatch
from common.runtime.safety import FIRST_SAFETY_STATE_S, start_gate
from common.runtime.service import Service
from common.schemas import (
    LidarScan,
    LocalizeRequest,
    LocalizeResponse,
    MapRequest,
    NavigationFeedback,
    NavigationGoal,
    NavigationResult,
    OccupancyGridMap,
    Odometry,
    Pose2D,
    TrackUpdate,
    VelocityCommand,
)
from services.base.collision import CollisionMonitor, CollisionMonitorParams
from services.base.config import BaseSettings
from services.base.drive import VelocityLimiter
from services.base.drivers import BASE_DRIVERS, LIDAR_DRIVERS, scan_signature
from services.base.frames import compose, inverse, transform_points
from services.base.grid import OccupancyMap
from services.base.navigation import NavigationEnded, NavigationParams, NavigationRun, Tick
from services.base.planner import Costmap
from services.base.slam import Slam, SlamSettings, integrate_scan, scan_points

log = logging.getLogger("mobigrasp.base")

NEAR_MEMORY_S = 1.0  # the collision monitor remembers close returns this long (the lidar's blind zone)
NEAR_MEMORY_M = 0.8  # ... those within this of the base's centre
COSTMAP_PERIOD_S = 0.2  # the costmap is rebuilt at most this often (a scan's worth of news is 25 ms)
TRACK_MEMORY_S = 60.0  # a track not heard of for this long is forgotten


class BaseService(Service[BaseSettings]):
    """Mobile base: lidar, SLAM, navigation, target approach."""

    name = "base"
    settings_type = BaseSettings

    async def run(self) -> None:
        s = self.settings
        self.base = BASE_DRIVERS.load(s.base_driver, self.bus)
        await self.base.connect()
        self.resources.push_async_callback(self.base.close)
        self.lidar = await self._lidar()
        if s.map_mode == "localization":
            if s.map_file is None:
                raise ConfigError("map_mode localization needs map_file (a map_server YAML)")
            grid = OccupancyMap.load(s.map_file)
        else:
            grid = OccupancyMap.empty(s.map_size_m, s.map_resolution_m, s.initial_pose[:2])
        self.slam = Slam(grid, SlamSettings(mapping=s.map_mode == "mapping"))
        self.live = OccupancyMap(grid.geometry) if s.map_mode == "localization" else None
        """Localizing on a saved map, what the lidar sees now, marked and cleared scan by scan (the
        costmap's obstacle layer: a chair the map does not have). Mapping, the map is that layer."""
        self.odom: Odometry | None = None
        self._odom_history = PoseHistory()
        self._near_memory: deque[tuple[int, np.ndarray, np.ndarray]] = deque()
        self._pending_pose: tuple[float, float, float] | None = s.initial_pose
        self.monitor = CollisionMonitor(CollisionMonitorParams(stop_margin_m=s.stop_margin_m, slow_margin_m=s.slow_margin_m,
                                                               scan_timeout_s=s.scan_timeout_s))
        self._scan_points_map: np.ndarray | None = None
        self.limiter = VelocityLimiter(max_linear_m_s=min(s.max_linear_m_s, ROBOT.base.max_linear_m_s),
                                       max_angular_rad_s=min(s.max_angular_rad_s, ROBOT.base.max_angular_rad_s))
        self.teleop: tuple[VelocityCommand, int] | None = None
        self.teleop_armed = False  # after a stop (and at start) teleop must send zero before it moves the base
        self.refused = 0
        self._commanders: tuple[str, set[str]] | None = None  # the running goal's requester and its instances
        self.run_: NavigationRun | None = None
        self._run_done: asyncio.Future | None = None
        self.tracks: dict[str, tuple[TrackUpdate, np.ndarray | None, int]] = {}
        self._costmap: tuple | None = None
        self._odom_at = 0
        self.applied = (0.0, 0.0)
        self.gate_action = "pass"
        self._last_tick: Tick | None = None
        self._traced_ns = 0
        self._pose_pub = self.bus.publisher(keys.BASE_POSE)
        odom_pub, scan_pub = self.bus.publisher(keys.ODOMETRY), self.bus.publisher(keys.LIDAR_SCAN)

        def on_odom(odom: Odometry) -> None:
            odom_pub.put(odom)
            self._on_odom(odom)

        def on_scan(scan: LidarScan) -> None:
            scan_pub.put(scan)
            self._on_scan(scan)

        self.tasks.create_task(relay_stream(self, "base", self.base.read_odometry, on_odom, s.sensor_timeout_s), name="odometry")
        scans = fresh_only(self, "lidar", f"the lidar ({s.lidar_driver})", self.lidar.next_scan, scan_signature, s.lidar_frozen_s)
        self.tasks.create_task(relay_stream(self, "lidar", scans, on_scan, s.sensor_timeout_s), name="scans")  # a repeated scan is no scan
        # fifo, not latest: the zero a joystick sends before it pushes must not be overwritten by the push
        self.tasks.create_task(self._teleop(self.bus.subscribe(keys.CMD_VEL, policy="fifo", depth=32)), name="teleop")
        self.heartbeats = HeartbeatWatch(self.bus, ("motion", "voice", "console"), s.heartbeat_timeout_s)
        self.tasks.create_task(self.heartbeats.run(), name="heartbeats")
        self.safety = start_gate(self, self._safety_stop)
        self.tasks.create_task(self._tracks(self.bus.subscribe(keys.TRACK, policy="fifo")), name="tracks")
        self.bus.serve(keys.BASE_LOCALIZE, self._localize)
        self.bus.serve(keys.BASE_MAP, self._map)
        self.navigate = ActionServer(self.bus, keys.NAVIGATE, self._navigate, check=self._check_goal, clock_ns=self.clock.now_ns)
        self.resources.push_async_callback(self.navigate.close)
        self.tasks.create_task(self._control(), name="control")
        await self.safety.first_state(FIRST_SAFETY_STATE_S)
        self.set_health("ready", f"{s.map_mode}, lidar {s.lidar_driver}")

    async def _lidar(self):
        s = self.settings
        driver, emulated = LIDAR_DRIVERS.real(s.lidar_driver)
        hokuyo = {"clock": self.clock, "reconnect_s": s.hokuyo.reconnect_s, "intensities": s.hokuyo.intensities}
        if emulated:
            # the twin's scans served through a SCIP 2.0 emulator: the real driver reads real bytes
            from services.base.emulator import ScipEmulator

            sim = LIDAR_DRIVERS.load("sim", self.bus)
            await sim.connect()
            self.resources.push_async_callback(sim.close)
            latest: list[np.ndarray] = []

            async def feed() -> None:  # the newest twin scan is what the emulated sensor measures
                while True:
                    with contextlib.suppress(TimeoutError):
                        latest[:] = [np.asarray((await sim.next_scan(1.0)).ranges_m)]

            self.tasks.create_task(feed(), name="emulated-lidar-feed")
            emulator = ScipEmulator(lambda: latest[0] if latest else np.full(ROBOT.lidar.beams, np.nan))
            emulator.start()
            self.resources.callback(emulator.stop)
            lidar = LIDAR_DRIVERS.load(driver, self.bus, port=emulator.port, **hokuyo)
        elif driver == "hokuyo":
            lidar = LIDAR_DRIVERS.load(driver, self.bus, port=s.hokuyo.port, **hokuyo)
        else:
            lidar = LIDAR_DRIVERS.load(driver, self.bus)
        await lidar.connect()
        self.resources.push_async_callback(lidar.close)
        return lidar

    # ------------------------------------------------------------------------ state estimation
    def _on_odom(self, odom: Odometry) -> None:
        self.odom, self._odom_at = odom, self.clock.now_ns()
        self._odom_history.append(odom.stamp_ns, (odom.pose.x_m, odom.pose.y_m, odom.pose.yaw_rad))
        if self._pending_pose is not None:
            self.slam.set_pose(self._pending_pose, self._odom_history.latest())
            self._pending_pose = None

    def odom_at(self, stamp_ns: int) -> np.ndarray | None:
        """The odometry pose at ``stamp_ns`` (``PoseHistory.at``)."""
        return self._odom_history.at(stamp_ns)

    def pose(self) -> np.ndarray | None:
        """The base's pose in the map now: the last match's correction applied to odometry."""
        latest = self._odom_history.latest()
        if latest is None or self._pending_pose is not None:
            return None
        return compose(self.slam.T_map_odom, latest)

    def _on_scan(self, scan: LidarScan) -> None:
        hits, ends = scan_points(scan)
        odom = self.odom_at(scan.stamp_ns)
        self.monitor.update_scan(self._with_near_memory(hits, odom), self.clock.now_ns())  # aged by arrival: the sensor's clock may be another
        if odom is None or self._pending_pose is not None:
            return
        loc = self.slam.update(scan, odom, (hits, ends))
        self._scan_points_map = transform_points(loc.pose, hits)
        if self.live is not None and scan.sequence % 2 == 0:
            integrate_scan(self.live, loc.pose, hits, ends)
        v, w = (self.odom.linear_m_s, self.odom.angular_rad_s) if self.odom else (0.0, 0.0)
        self._pose_pub.put(Odometry(stamp_ns=scan.stamp_ns, frame_id="map", pose=Pose2D(x_m=float(loc.pose[0]), y_m=float(loc.pose[1]),
                                                                                          yaw_rad=float(loc.pose[2])), linear_m_s=v, angular_rad_s=w))
        if not loc.matched and self.slam.has_map:
            self.device_health("localization", False, f"scan match score {loc.score:.2f}: on odometry")
        else:
            self.device_health("localization", True)

    def _with_near_memory(self, hits: np.ndarray, odom: np.ndarray | None) -> np.ndarray:
        """The scan's points, and those of the last ``NEAR_MEMORY_S`` seen within ``NEAR_MEMORY_M``,
        carried into the base's frame now by odometry. The lidar is blind closer than its minimum
        range (0.1 m: up to 0.36 m ahead of the base's centre, 5 cm past its front): something
        the base creeps up to would vanish from the scan just before it is touched."""
        if odom is None:
            return hits
        now = self.clock.now_ns()
        memory = self._near_memory
        while memory and now - memory[0][0] > NEAR_MEMORY_S * 1e9:
            memory.popleft()
        near = hits[np.hypot(hits[:, 0], hits[:, 1]) < NEAR_MEMORY_M]
        carried = [transform_points(compose(inverse(odom), then), points) for _, then, points in memory]
        memory.append((now, odom, near))
        return np.vstack([hits, *carried]) if carried else hits

    def costmap(self) -> Costmap:
        """The map, what the lidar has seen lately (localizing: ``live``), and the scan now; built
        again at most every ``COSTMAP_PERIOD_S``, and for a new map."""
        now = self.clock.now_ns()
        key = (id(self.slam.map), self.slam.map.version)
        if self._costmap is not None and self._costmap[0] == key and now - self._costmap[1] < COSTMAP_PERIOD_S * 1e9:
            return self._costmap[2]
        costmap = self._build_costmap()
        self._costmap = (key, now, costmap)
        return costmap

    def _build_costmap(self) -> Costmap:
        grid = self.slam.map
        occupied, unknown = grid.occupied(), grid.unknown()
        if self.live is not None:
            occupied, unknown = occupied | self.live.occupied(), unknown & self.live.unknown()
        return Costmap(grid.geometry, occupied, unknown, self._scan_points_map)

    # ------------------------------------------------------------------------ inputs
    async def _teleop(self, sub: Subscription[VelocityCommand]) -> None:
        async for command in sub:
            stale = stamp_problem(command.stamp_ns, self.clock.now_ns(), self.settings.teleop_timeout_ms / 1000.0)
            if stale:
                self._refuse_teleop(command, stale)
                continue
            if not self.teleop_armed:
                if command.linear_m_s or command.angular_rad_s:
                    self._refuse_teleop(command, "teleop must send zero first (after a stop, or at start)")
                    continue
                if self.estop is None:
                    self.teleop_armed = True
            self.teleop = (command, self.clock.now_ns())

    def _refuse_teleop(self, command: VelocityCommand, why: str) -> None:
        self.refused += 1
        if self.refused in (1, 10, 100) or self.refused % 1000 == 0:  # a teleop stream repeats it 20 times a second
            log.warning("cmd_vel refused: %s", why, extra={"source": command.source, "refused": self.refused})

    @property
    def estop(self) -> str | None:
        """Why the base must stay stopped (the safety latch), or None."""
        return self.safety.stopped

    def _safety_stop(self, reason: str) -> None:
        """The gate just closed: the goal ends, teleop must pass through zero, the tracks get zero now."""
        self.teleop, self.teleop_armed = None, False
        if self._run_done is not None and not self._run_done.done():
            self._run_done.set_result(("failed", f"stopped: {reason}"))
        self._send(0.0, 0.0, "e-stop")

    async def _tracks(self, sub: Subscription[TrackUpdate]) -> None:
        """Each track's newest view, its point in the map (with the base's pose when the frame
        was taken), and when it arrived."""
        async for update in sub:
            if update.point_base_m is None:
                self.tracks[update.track_id] = (update, self.tracks.get(update.track_id, (None, None, 0))[1], self.clock.now_ns())
                continue
            odom = self.odom_at(update.frame_ref.stamp_ns)
            if odom is None:
                continue
            point_base_link = (T_base_arm(ROBOT) @ np.array([*update.point_base_m, 1.0]))[:2]
            at = compose(self.slam.T_map_odom, odom)
            now = self.clock.now_ns()
            self.tracks[update.track_id] = (update, transform_points(at, point_base_link[None])[0], now)
            for old in [k for k, (_, _, t) in self.tracks.items() if now - t > TRACK_MEMORY_S * 1e9]:
                del self.tracks[old]

    def _target(self, track_id: str):
        def target():
            entry = self.tracks.get(track_id)
            if entry is None or entry[1] is None:
                return None
            update, xy, _ = entry
            fresh = update.age_ms == 0.0 and update.confidence >= 0.5
            return xy, 0.0 if fresh else update.age_ms / 1000.0, update.lost
        return target

    # ------------------------------------------------------------------------ queries
    async def _localize(self, request: LocalizeRequest) -> LocalizeResponse:
        pose = (request.pose.x_m, request.pose.y_m, request.pose.yaw_rad)
        if request.reset_map and self.settings.map_mode != "mapping":
            return LocalizeResponse(stamp_ns=self.clock.now_ns(), accepted=False, pose=request.pose, reason="reset_map needs map_mode mapping")
        if self.run_ is not None:
            return LocalizeResponse(stamp_ns=self.clock.now_ns(), accepted=False, pose=request.pose, reason="a navigation goal is running")
        if request.reset_map:
            s = self.settings
            self.slam.reset_map(OccupancyMap.empty(s.map_size_m, s.map_resolution_m, pose[:2]))
        self._pending_pose = pose  # applied with the next odometry sample (its frame may have restarted)
        self._near_memory.clear()  # carried by an odometry that may have restarted: not to be trusted
        log.info("localized", extra={"x": pose[0], "y": pose[1], "yaw": pose[2], "reset_map": request.reset_map})
        return LocalizeResponse(stamp_ns=self.clock.now_ns(), accepted=True, pose=request.pose)

    async def _map(self, request: MapRequest) -> OccupancyGridMap:
        g = self.slam.map.geometry
        path = None
        if request.include_path and self.slam.path:
            path = np.array([(x, y) for _, x, y, _ in self.slam.path[-20_000:]], np.float32).reshape(-1)
        cells = self.slam.map.to_ros()
        surface = self.slam.map.surface(np.nonzero(cells > 65)).astype(np.float32).reshape(-1)
        return OccupancyGridMap(stamp_ns=self.clock.now_ns(), resolution_m=g.resolution_m, origin_x_m=g.origin_x_m, origin_y_m=g.origin_y_m,
                                cells=cells, path_xy_m=path, surface_xy_m=surface, mode="mapping" if self.slam.settings.mapping else "localization")

    # ------------------------------------------------------------------------ navigation
    def _check_goal(self, goal: NavigationGoal) -> str | None:
        if self.estop:
            return f"stopped: {self.estop}"
        if self.pose() is None:
            return "no pose yet (no odometry)"
        return None

    async def _navigate(self, ctx) -> NavigationResult:
        s, goal = self.settings, ctx.goal
        params = NavigationParams(max_linear_m_s=s.max_linear_m_s, max_angular_rad_s=s.max_angular_rad_s, approach_speed_m_s=s.approach_speed_m_s,
                                  progress_timeout_s=s.progress_timeout_s, max_recoveries=s.max_recoveries, track_stale_s=s.approach_track_stale_s,
                                  lost_wait_s=s.approach_lost_wait_s, stand_padding_m=s.stop_margin_m)
        loop = asyncio.get_running_loop()
        self._run_done, self._last_tick = loop.create_future(), None
        self._commanders = (goal.requester, self.heartbeats.fresh(goal.requester)) if goal.requester else None
        self.run_ = NavigationRun(goal, params, self._target(goal.track_id) if goal.mode == "approach" else None,
                                  clock=lambda: self.clock.now_ns() / 1e9)
        try:
            while not self._run_done.done():
                if ctx.cancel_requested.is_set():
                    self._run_done.set_result(("canceled", "canceled"))
                    break
                await asyncio.sleep(0.5)
                tick, pose = self._last_tick, self.pose()
                if tick is not None and pose is not None:
                    await ctx.feedback(NavigationFeedback(stamp_ns=self.clock.now_ns(), phase=tick.phase, pose=_pose2d(pose),
                                                          distance_remaining_m=max(0.0, tick.distance_remaining_m)))
            outcome, reason = self._run_done.result()
        finally:
            self.run_, self._commanders = None, None
        pose = self.pose()
        log.info("navigation %s: %s %s", ctx.goal_id, outcome, reason)
        return NavigationResult(stamp_ns=self.clock.now_ns(), outcome=outcome, pose=_pose2d(pose if pose is not None else np.zeros(3)), reason=reason)

    async def _control(self) -> None:
        s = self.settings
        period = 1.0 / s.control_hz
        last = time.monotonic()
        while True:
            await asyncio.sleep(period)
            now = time.monotonic()
            gap, last = now - last, now
            if gap > s.stall_stop_s:
                self._stalled(gap)
            self.safety.check()  # a latch gone quiet closes the gate here (and zeroes the tracks through _safety_stop)
            self._check_commander()
            v, w, source = 0.0, 0.0, "idle"
            pose = self.pose()
            run = self.run_
            if run is not None and pose is not None and self._run_done is not None and not self._run_done.done():
                velocity = (self.odom.linear_m_s, self.odom.angular_rad_s) if self.odom else (0.0, 0.0)
                try:
                    tick = run.tick(pose, velocity, self.costmap, period)
                    self._last_tick = tick
                    v, w, source = tick.linear_m_s, tick.angular_rad_s, "navigation"
                except NavigationEnded as end:
                    self._run_done.set_result((end.outcome, end.reason))
                except MobigraspError as exc:  # a planner or controller refusing its input: the goal ends, the loop goes on
                    log.exception("navigation failed")
                    self._run_done.set_result(("failed", f"{type(exc).__name__}: {exc}"))
            elif self.teleop is not None:
                # the command watchdog: by arrival time (a teleop on another machine has another clock)
                command, received = self.teleop
                if (self.clock.now_ns() - received) / 1e6 <= s.teleop_timeout_ms:
                    v, w, source = command.linear_m_s, command.angular_rad_s, command.source
            if self.estop:
                v, w, source = 0.0, 0.0, "e-stop"
            elif (v or w) and (self.clock.now_ns() - self._odom_at) / 1e9 > s.sensor_timeout_s:
                v, w, source = 0.0, 0.0, "stale odometry"  # the pose is not known: nothing moves on it
            v = max(-self.limiter.max_linear_m_s, min(self.limiter.max_linear_m_s, v))  # what the gate judges is what may go out
            w = max(-self.limiter.max_angular_rad_s, min(self.limiter.max_angular_rad_s, w))
            current = self.odom.linear_m_s if self.odom else None
            gate = self.monitor.gate(v, w, self.clock.now_ns(), current)
            v, w = self.limiter.limit(gate.linear_m_s, gate.angular_rad_s, period)  # after the gate: its stop is at once, its slow-down ramps
            if gate.action != self.gate_action and (v or w or gate.action == "pass"):
                log.info("collision monitor: %s (%s)", gate.action, gate.reason)
                self.gate_action = gate.action
            if run is not None and self._last_tick is not None and log.isEnabledFor(logging.DEBUG) and self.clock.now_ns() - self._traced_ns > 5e8:
                self._traced_ns = self.clock.now_ns()  # twice a second: where the goal stands and what the gate made of it
                t = self._last_tick
                log.debug("navigation %s: %.2f m to go, asked (%.3f, %.3f), sent (%.3f, %.3f), gate %s (%s), pose %s", t.phase, t.distance_remaining_m,
                          t.linear_m_s, t.angular_rad_s, v, w, gate.action, gate.reason, np.round(pose, 3).tolist() if pose is not None else None)
            self._send(v, w, source)

    def _stalled(self, gap: float) -> None:
        """This process's control loop did not run for ``gap`` s (frozen, starved): what it was
        doing stops. A navigation goal ends, teleop must send zero again; nothing carries on after
        a freeze on commands from before it (a cancel sent meanwhile may not have been read yet)."""
        log.error("control loop stalled %.2f s: stopped", gap)
        if self._run_done is not None and not self._run_done.done():
            self._run_done.set_result(("failed", f"the base's control loop stalled {gap:.2f} s (frozen or starved): nothing carries on after a freeze"))
        self.teleop, self.teleop_armed = None, False

    def _send(self, v: float, w: float, source: str) -> None:
        try:
            applied = self.base.send_velocity(VelocityCommand(stamp_ns=self.clock.now_ns(), linear_m_s=v, angular_rad_s=w, source=source))
            self.applied = (applied.linear_m_s, applied.angular_rad_s)
        except DriverError as exc:  # a driver that went away: reported, and the next period tries again
            self.device_health("base", False, f"velocity command refused: {exc}")

    def _check_commander(self) -> None:
        """A goal's requester (motion, for a grasp's approach) frozen or dead: the goal ends now."""
        if self._commanders is None or self._run_done is None or self._run_done.done():
            return
        requester, instances = self._commanders
        silent = self.heartbeats.silent(requester, instances) if instances else []
        if instances and len(silent) == len(instances):
            log.error("navigation: its requester %s is silent (%s): canceling", requester, ", ".join(silent))
            self._run_done.set_result(("canceled", f"the requester {requester} is frozen or gone ({', '.join(silent)})"))


def _pose2d(pose) -> Pose2D:
    return Pose2D(x_m=float(pose[0]), y_m=float(pose[1]), yaw_rad=float(pose[2]))
