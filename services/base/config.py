"""Settings of the base service (units in the names; see `mobigrasp run base --print-settings`)."""

from __future__ import annotations

from pydantic import Field

from common.runtime.settings import ServiceSettings


class BaseSettings(ServiceSettings):
    """Mobile base: lidar, SLAM, navigation, target approach."""

    base_driver: str = Field(default="sim", description="base driver: sim (the twin); the crawler's controllers join with issue #7")
    lidar_driver: str = Field(default="sim", description="lidar driver: sim (the twin); the Hokuyo SCIP 2.0 driver joins with issue #7")
    sensor_timeout_s: float = Field(default=0.5, gt=0.0, description="no odometry or scan for this long: reported quiet, s")
