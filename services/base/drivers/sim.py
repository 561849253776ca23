"""The twin's tracks and lidar, over the twin's device keys."""

from __future__ import annotations

from common.bus import Bus, keys
from common.runtime.driver import SubscribedStream
from common.schemas import LidarScan, Odometry, VelocityCommand
from services.base.drivers import BaseDriver, LidarDriver, clamp_velocity


class SimBase(BaseDriver):
    def __init__(self, bus: Bus) -> None:
        super().__init__()
        self._odom = SubscribedStream(bus, keys.SIM_BASE_ODOM)
        self._streams.append(self._odom)
        self._commands = bus.publisher(keys.SIM_BASE_COMMAND)

    def send_velocity(self, command: VelocityCommand) -> VelocityCommand:
        self._require()
        applied = clamp_velocity(command)
        self._commands.put(applied)
        return applied

    async def read_odometry(self, timeout_s: float) -> Odometry:
        self._require()
        return await self._odom.next(timeout_s)


class SimLidar(LidarDriver):
    def __init__(self, bus: Bus) -> None:
        super().__init__()
        # the newest scan only, as the Hokuyo driver's one-slot queue gives: a base behind on its
        # scans acts on the present, not on a backlog of the past
        self._scans = SubscribedStream(bus, keys.SIM_LIDAR, policy="latest")
        self._streams.append(self._scans)

    async def next_scan(self, timeout_s: float) -> LidarScan:
        self._require()
        return await self._scans.next(timeout_s)
