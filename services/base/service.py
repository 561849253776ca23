"""The base service process: wiring between the bus and the base logic.

Only the runtime (liveliness, heartbeat, probes, settings, graceful stop) is here so far; the
capability lands with issue #7, and until then the heartbeat says so (``degraded``).
"""

from __future__ import annotations

from common.runtime.service import Service
from services.base.config import BaseSettings


class BaseService(Service[BaseSettings]):
    """Mobile base: lidar, SLAM, navigation, target approach."""

    name = "base"
    settings_type = BaseSettings
    capability_issue = 7
