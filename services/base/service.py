"""The base service process: wiring between the bus and the base logic.

Today it runs the base and lidar drivers and publishes odometry (``base/odom``) and scans
(``base/scan``); SLAM, navigation and the approach action land with issue #7.
"""

from __future__ import annotations

from common.bus import keys
from common.runtime.driver import load_driver, relay_stream
from common.runtime.service import Service
from services.base.config import BaseSettings
from services.base.drivers import BASE_BACKENDS, LIDAR_BACKENDS


class BaseService(Service[BaseSettings]):
    """Mobile base: lidar, SLAM, navigation, target approach."""

    name = "base"
    settings_type = BaseSettings
    capability_issue = 7

    async def run(self) -> None:
        s = self.settings
        self.base = load_driver(BASE_BACKENDS, s.base_driver, self.bus)
        self.lidar = load_driver(LIDAR_BACKENDS, s.lidar_driver, self.bus)
        for driver in (self.base, self.lidar):
            await driver.connect()
            self.resources.push_async_callback(driver.close)
        odom, scan = self.bus.publisher(keys.ODOMETRY), self.bus.publisher(keys.LIDAR_SCAN)
        self.tasks.create_task(relay_stream(self, "base", self.base.read_odometry, odom.put, s.sensor_timeout_s))
        self.tasks.create_task(relay_stream(self, "lidar", self.lidar.next_scan, scan.put, s.sensor_timeout_s))
        await super().run()
