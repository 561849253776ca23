"""The base service end to end in the twin: sim and base as separate processes, the lidar read by
the real SCIP 2.0 driver through the emulator on a pseudo-terminal (or on loopback TCP from this
process), everything on the twin's clock. Checked against the twin's ground truth: navigation
around the work table, a map saved and shown by the CLI and loaded again, an obstacle the map
does not have, the collision monitor stopping teleop before a wall, a stale scan stopping the
base, the command watchdog, and the e-stop; and fed from the test, a frozen lidar."""

from __future__ import annotations

import asyncio
import math
import subprocess
import sys

import cv2
import numpy as np
import pytest

from common.bus import keys, now_ns
from common.bus.action import ActionClient
from common.bus.errors import GoalRejected
from common.runtime.clock import bus_clock  # the base runs on the twin's clock here: goals' deadlines too
from common.runtime.safety import request_release
from common.schemas import EStop, LidarScan, LocalizeRequest, NavigationGoal, Odometry, Pose2D, SimProp, SimReset, VelocityCommand
from services.base.emulator import ScipEmulator
from services.base.grid import OccupancyMap
from services.sim.scene import make_scene
from tests.support.feed import playing
from tests.support.rooms import room_obstacles
from tests.support.stack import ROOT, drain, recv_until, wait_alive

pytestmark = pytest.mark.slow
BASE = ("-m", "services.base", "--set", "use_sim_time=true")
HOKUYO_IN_THE_TWIN = ("--set", "lidar_driver=hokuyo-emulated")


async def _up(bus, procs, *base_args: str, seed: int = 0) -> None:
    procs.start("-m", "services.sim", "--set", f"seed={seed}", "--set", "camera_hz=0", name="sim")
    procs.start(*BASE, *base_args, name="base")
    for name in ("sim", "base"):
        await wait_alive(bus, name, timeout_s=40)
    await bus.subscribe(keys.BASE_POSE).recv(timeout_s=15)


async def _truth(bus):
    return await bus.subscribe(keys.SIM_TRUTH, policy="latest").recv(timeout_s=5)


async def _teleop(bus, linear: float, seconds: float, period_s: float = 0.05, let_go: bool = True) -> None:
    """A joystick: centred first (the base takes teleop only after a zero, at start and after a stop),
    held, then let go (centred again: a release is refused while teleop is not zero), or with
    ``let_go=False`` its stream just ends (a joystick unplugged: the command watchdog's case)."""
    pub = bus.publisher(keys.CMD_VEL)
    clock = await bus_clock(bus)  # stamped on the base's clock (the twin's here): cmd_vel stamps are checked
    pub.put(VelocityCommand(stamp_ns=clock.now_ns(), linear_m_s=0.0, angular_rad_s=0.0, source="teleop"))
    for _ in range(int(seconds / period_s)):
        pub.put(VelocityCommand(stamp_ns=clock.now_ns(), linear_m_s=linear, angular_rad_s=0.0, source="teleop"))
        await asyncio.sleep(period_s)
    if let_go:
        pub.put(VelocityCommand(stamp_ns=clock.now_ns(), linear_m_s=0.0, angular_rad_s=0.0, source="teleop"))


async def _speed(bus, window_s: float = 0.4) -> float:
    """The base's true speed over ``window_s`` (from ground truth), m/s."""
    sub = bus.subscribe(keys.SIM_TRUTH, policy="fifo")
    a = await sub.recv(timeout_s=5)
    while True:
        b = await sub.recv(timeout_s=5)
        if (b.sim_time_ns - a.sim_time_ns) / 1e9 >= window_s:
            sub.close()
            return math.dist(a.base_position_m[:2], b.base_position_m[:2]) / ((b.sim_time_ns - a.sim_time_ns) / 1e9)


async def test_navigates_around_the_work_table_and_the_map_is_saved_shown_and_reloaded(bus, procs, tmp_path):
    await _up(bus, procs, *HOKUYO_IN_THE_TWIN)
    start = await _truth(bus)
    goal = Pose2D(x_m=1.3, y_m=0.0, yaw_rad=math.pi)  # the far side of the work table, facing back
    handle = await ActionClient(bus, keys.NAVIGATE, clock_ns=(await bus_clock(bus)).now_ns).send_goal(NavigationGoal(mode="pose", pose=goal))
    result = await handle.result(timeout_s=90)
    end = await _truth(bus)
    assert result.outcome == "succeeded", result.reason
    assert math.dist(end.base_position_m[:2], (goal.x_m, goal.y_m)) < 0.1
    assert abs(math.remainder(end.base_yaw_rad - goal.yaw_rad, 2 * math.pi)) < 0.15
    assert end.collisions == start.collisions  # around the table, touching nothing

    # the CLI saves the map (PGM + YAML + path) and draws it
    env = {"MOBIGRASP_ROBOT": bus.robot, "MOBIGRASP_ZENOH_CONNECT": procs.env["MOBIGRASP_ZENOH_CONNECT"]}
    cli = [sys.executable, "-m", "common.cli"]
    saved = subprocess.run([*cli, "map", "save", str(tmp_path / "room")], cwd=ROOT, env={**procs.env, **env}, capture_output=True, text=True, timeout=60)
    assert saved.returncode == 0, saved.stderr
    shown = subprocess.run([*cli, "map", "show", str(tmp_path / "room.yaml"), "--out", str(tmp_path / "room.png")], cwd=ROOT,
                           env={**procs.env, **env}, capture_output=True, text=True, timeout=60)
    assert shown.returncode == 0, shown.stderr
    picture = cv2.imread(str(tmp_path / "room.png"))
    assert picture is not None and (picture[..., 2] > 200).sum() > 50  # the red path is drawn
    assert "image: room.pgm" in (tmp_path / "room.yaml").read_text()

    # the walls the map has are where the room's walls are
    grid = OccupancyMap.load(tmp_path / "room.yaml")
    g, truth = room_obstacles(0)
    occupied = np.argwhere(grid.occupied())
    xs, ys = grid.geometry.cell_to_world(occupied[:, 0], occupied[:, 1])
    near = cv2.dilate(truth.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)  # within 10 cm
    r, c = g.world_to_cell(xs, ys)
    inside = g.contains(r, c)
    assert inside.mean() > 0.99 and near[r[inside], c[inside]].mean() > 0.9


async def test_an_obstacle_the_map_does_not_have_is_driven_around(bus, procs, tmp_path):
    """Localization on a map of the room without the work table; the goal lies beyond it."""
    g, occupied = room_obstacles(0, leave_out="work_table")
    log_odds = np.where(occupied, OccupancyMap.L_MAX, OccupancyMap.L_MIN).astype(np.float32)
    OccupancyMap(g, log_odds).save(tmp_path / "no_table.yaml")
    await _up(bus, procs, "--set", "map_mode=localization", "--set", f"map_file={tmp_path / 'no_table.yaml'}")
    start = await _truth(bus)
    goal = Pose2D(x_m=1.5, y_m=0.1, yaw_rad=0.0)
    result = await (await ActionClient(bus, keys.NAVIGATE, clock_ns=(await bus_clock(bus)).now_ns).send_goal(NavigationGoal(mode="pose", pose=goal))).result(timeout_s=120)
    end = await _truth(bus)
    assert end.collisions == start.collisions, result
    assert result.outcome == "succeeded", (result.reason, end.base_position_m, end.base_yaw_rad)  # the live scan put the table in the costmap
    assert math.dist(end.base_position_m[:2], (goal.x_m, goal.y_m)) < 0.1


async def test_an_obstacle_that_appears_in_the_path_stops_the_base_short_of_it_and_is_driven_around(bus, procs):
    await _up(bus, procs, *HOKUYO_IN_THE_TWIN)
    start = Pose2D(x_m=-0.4, y_m=1.6, yaw_rad=0.0)  # a clear lane along the room's left side
    await bus.query(keys.SIM_RESET, SimReset(seed=0, base_pose=start))
    assert (await bus.query(keys.BASE_LOCALIZE, LocalizeRequest(pose=start, reset_map=True))).accepted
    await asyncio.sleep(1.0)
    before = await _truth(bus)
    goal = Pose2D(x_m=1.4, y_m=1.6, yaw_rad=0.0)
    handle = await ActionClient(bus, keys.NAVIGATE, clock_ns=(await bus_clock(bus)).now_ns).send_goal(NavigationGoal(mode="pose", pose=goal))
    truth = bus.subscribe(keys.SIM_TRUTH, policy="fifo")
    while (t := await truth.recv(timeout_s=5)).base_position_m[0] < -0.25:
        pass  # under way, at speed
    prop = (0.5, 1.6)
    await bus.query(keys.SIM_PROP, SimProp(position_m=prop))  # a crate, 0.3 m across, 0.3 m ahead of the base's front
    closest = math.inf
    result = asyncio.ensure_future(handle.result(timeout_s=90))
    while not result.done():
        t = await truth.recv(timeout_s=5)
        c, s_ = math.cos(t.base_yaw_rad), math.sin(t.base_yaw_rad)
        corners = [(t.base_position_m[0] + c * dx - s_ * dy, t.base_position_m[1] + s_ * dx + c * dy)
                   for dx in (-0.31, 0.31) for dy in (-0.23, 0.23)]
        closest = min(closest, *(max(abs(x - prop[0]) - 0.15, abs(y - prop[1]) - 0.15) for x, y in corners))
    end = await _truth(bus)
    assert end.collisions == before.collisions and closest > 0.0  # it never touched the crate
    assert result.result().outcome == "succeeded", result.result().reason  # the crate went into the costmap: around it
    assert end.base_position_m[0] > prop[0] + 0.5  # truly past it (how near the goal: the pose tests; after this detour
    # along the room's long side one run ended 0.11 m from it, the localization's along-lane error)


async def test_the_collision_monitor_stops_teleop_before_the_wall(bus, procs):
    await _up(bus, procs, *HOKUYO_IN_THE_TWIN)
    turned = Pose2D(x_m=0.0, y_m=0.0, yaw_rad=math.pi)  # facing the back wall, 1.14 m from the base's front
    await bus.query(keys.SIM_RESET, SimReset(seed=0, base_pose=turned))
    assert (await bus.query(keys.BASE_LOCALIZE, LocalizeRequest(pose=turned, reset_map=True))).accepted
    await asyncio.sleep(1.0)
    start = await _truth(bus)
    await _teleop(bus, 0.4, 6.0)  # full ahead, into the wall, for longer than it takes
    end = await _truth(bus)
    wall = next(b for b in make_scene(0).boxes if b.name == "wall_back")
    gap = (end.base_position_m[0] - 0.31) - (wall.center_m[0] + wall.half_size_m[0])  # the base's front to the wall's face
    assert end.collisions == start.collisions
    assert 0.0 < gap < 0.3, gap  # it drove up to the wall and stopped short of it
    assert await _speed(bus) < 0.01


async def test_a_stale_scan_stops_the_base_and_it_goes_on_when_scans_return(bus, procs):
    rng = np.random.default_rng(0)  # open space all around, with a real sensor's range noise (bit-identical scans are a frozen lidar)
    emulator = ScipEmulator(lambda: 4.0 + rng.normal(0.0, 0.01, 1081), listen="tcp://127.0.0.1:0").start()
    try:
        await _up(bus, procs, "--set", "lidar_driver=hokuyo", "--set", f"hokuyo.port={emulator.port}")
        driving = asyncio.create_task(_teleop(bus, -0.15, 12.0))  # backwards: the work table is just ahead
        await asyncio.sleep(2.0)
        assert await _speed(bus) > 0.08
        emulator.unplug()
        await asyncio.sleep(0.8)  # the scan timeout (0.3 s) and the braking
        assert await _speed(bus) < 0.01  # blind: stopped, though teleop goes on
        emulator.replug()
        await asyncio.sleep(3.0)  # the driver reconnects
        assert await _speed(bus) > 0.08
        driving.cancel()
    finally:
        emulator.stop()


async def test_the_command_watchdog_and_the_estop_stop_the_base(bus, procs):
    await _up(bus, procs)
    await _teleop(bus, -0.15, 1.5, let_go=False)
    await asyncio.sleep(1.0)  # no command since: the watchdog (250 ms) stopped it
    assert await _speed(bus) < 0.01
    estop = bus.publisher(keys.ESTOP)
    estop.put(EStop(stamp_ns=now_ns(), engaged=True, source="test", reason="test"))
    await asyncio.sleep(0.3)
    driving = asyncio.create_task(_teleop(bus, -0.15, 2.0))
    await asyncio.sleep(1.5)
    assert await _speed(bus) < 0.01  # teleop does not move an e-stopped base
    with pytest.raises(GoalRejected, match="e-stop"):
        await ActionClient(bus, keys.NAVIGATE, clock_ns=(await bus_clock(bus)).now_ns).send_goal(NavigationGoal(mode="pose", pose=Pose2D(x_m=-0.5, y_m=0.0, yaw_rad=0.0)))
    await driving
    assert (await request_release(bus, "test", "released")).released
    await asyncio.sleep(0.3)
    driving = asyncio.create_task(_teleop(bus, -0.15, 2.0))
    await asyncio.sleep(1.5)
    assert await _speed(bus) > 0.05  # released: it moves again (backwards, away from the table)
    await driving


async def test_a_frozen_lidar_is_reported_and_its_repeated_scans_are_not_used(bus, procs):
    """The base's sim drivers fed from here at 40 Hz, no twin: odometry at rest and live scans (they
    differ by range noise), then the same scan with advancing stamps. The repeats are dropped
    where scans come in (not relayed on ``base/scan``, no ``base/pose`` from them: SLAM and the
    collision monitor never see them, so the scan timeout stops the base) and the health names
    the frozen lidar; changing scans bring it back."""
    rng = np.random.default_rng(1)
    feed = {"frozen": False}
    scans, odometry = bus.publisher(keys.SIM_LIDAR), bus.publisher(keys.SIM_BASE_ODOM)
    still = (4.0 + rng.normal(0.0, 0.01, 1081)).astype(np.float32)

    def play(i: int) -> None:
        t = now_ns()
        ranges = still if feed["frozen"] else (4.0 + rng.normal(0.0, 0.01, 1081)).astype(np.float32)
        odometry.put(Odometry(stamp_ns=t, pose=Pose2D(x_m=0.0, y_m=0.0, yaw_rad=0.0), linear_m_s=0.0, angular_rad_s=0.0))
        scans.put(LidarScan(stamp_ns=t, sequence=i, angle_min_rad=-0.75 * math.pi, angle_increment_rad=1.5 * math.pi / 1080,
                            range_min_m=0.1, range_max_m=30.0, scan_time_s=0.025, ranges_m=ranges))

    relayed = bus.subscribe(keys.LIDAR_SCAN, policy="fifo", depth=128)
    poses = bus.subscribe(keys.BASE_POSE, policy="fifo", depth=128)
    beats = bus.subscribe(keys.HEARTBEAT, service="base", policy="latest")
    procs.start("-m", "services.base", name="base")
    await wait_alive(bus, "base", timeout_s=40)
    async with playing(play, rate_hz=40):
        await relayed.recv(timeout_s=10)
        await poses.recv(timeout_s=10)
        feed["frozen"] = True
        beat = await recv_until(beats, lambda b: "lidar (sim) is frozen" in b.detail, timeout_s=10)
        assert beat.state == "degraded" and "the same data" in beat.detail
        await asyncio.wait_for(drain(relayed), 10)  # what went out before the freeze was declared
        await asyncio.wait_for(drain(poses), 10)
        with pytest.raises(TimeoutError):
            await relayed.recv(timeout_s=1.0)
        with pytest.raises(TimeoutError):
            await poses.recv(timeout_s=0.1)
        feed["frozen"] = False
        await recv_until(beats, lambda b: "frozen" not in b.detail, timeout_s=10)
        await relayed.recv(timeout_s=5)
        await poses.recv(timeout_s=5)
