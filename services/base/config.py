"""Settings of the base service (units in the names; see `mobigrasp run base --print-settings`)."""

from __future__ import annotations

from common.runtime.settings import ServiceSettings


class BaseSettings(ServiceSettings):
    """Mobile base: lidar, SLAM, navigation, target approach."""
