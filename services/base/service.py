"""The base service process: wiring between the bus and the base logic.

Only the runtime (liveliness, heartbeat, settings, graceful stop) is here so far; the capability
itself lands with issue #7, and until then the heartbeat says so (state ``degraded``).
"""

from __future__ import annotations

from common.runtime.service import Service
from services.base.config import BaseSettings


class BaseService(Service[BaseSettings]):
    """Mobile base: lidar, SLAM, navigation, target approach."""

    name = "base"
    settings_type = BaseSettings

    async def run(self) -> None:
        self.set_health("degraded", "runtime only: the base capability lands with issue #7")
