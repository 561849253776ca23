"""Settings of the base service (units in the names; see `mobigrasp run base --print-settings`)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field

from common.runtime.driver import DriverSettings
from common.runtime.settings import ServiceSettings
from services.base.drivers import BASE_DRIVERS, LIDAR_DRIVERS


class HokuyoSettings(DriverSettings):
    """The ``hokuyo`` lidar driver (SCIP 2.0)."""

    port: str = Field(default="/dev/ttyACM0", description="the UTM-30LX's USB serial device, or tcp://HOST:10940 for the -EW model")
    intensities: bool = Field(default=False, description="scan with ME (ranges and intensities) instead of MD")
    reconnect_s: float = Field(default=1.0, gt=0.0, description="wait between reconnection attempts, s")


class BaseSettings(ServiceSettings):
    """Mobile base: lidar, SLAM, navigation, target approach."""

    base_driver: Annotated[str, BASE_DRIVERS] = Field(default="sim", description="base driver: sim (the twin's tracks)")
    lidar_driver: Annotated[str, LIDAR_DRIVERS] = Field(
        default="sim", description="lidar driver: sim (the twin), hokuyo (SCIP 2.0 on hokuyo.port), or hokuyo-emulated (the hokuyo "
        "driver reading the twin's scans through a SCIP 2.0 emulator on a pseudo-terminal)")
    hokuyo: HokuyoSettings = Field(default_factory=HokuyoSettings, description="the hokuyo driver's settings")
    sensor_timeout_s: float = Field(default=0.5, gt=0.0, description="no odometry or scan for this long: reported quiet, s")
    # A repeated scan is never used (the collision monitor's scan_timeout_s stops the base first);
    # this only says when to report it: 20 scans of the UTM-30LX, whose range noise never repeats.
    lidar_frozen_s: float = Field(default=0.5, gt=0.0, description="the same scan or device stamp for this long: the lidar is reported frozen, s")

    # mapping and localization
    map_mode: Literal["mapping", "localization"] = Field(default="mapping", description="build the map as the base drives (SLAM), or localize on map_file")
    map_file: Path | None = Field(default=None, description="a map_server YAML to localize on (map_mode localization)")
    map_size_m: float = Field(default=20.0, ge=2.0, le=200.0, description="mapping: side of the square map around the start, m")
    map_resolution_m: float = Field(default=0.05, ge=0.01, le=0.5, description="mapping: cell size, m")
    initial_pose: tuple[float, float, float] = Field(default=(0.0, 0.0, 0.0), description="the base's pose in the map at start (x m, y m, yaw rad)")

    # driving
    control_hz: float = Field(default=20.0, ge=5.0, le=100.0, description="navigation and velocity command rate, Hz")
    stall_stop_s: float = Field(default=0.5, gt=0.0, description="this process's own control loop stalled this long (frozen, starved): "
                                "the goal ends and teleop must send zero again; nothing carries on after a freeze, s")
    teleop_timeout_ms: float = Field(default=250.0, gt=0.0, le=2000.0, description="a cmd_vel older than this stops the base (the command watchdog), ms: 2.5 periods of a 10 Hz joystick")
    scan_timeout_s: float = Field(default=0.3, gt=0.0, le=2.0, description="no scan for this long stops the base (the collision monitor is blind), s: 12 scans of the UTM-30LX")
    max_linear_m_s: float = Field(default=0.5, gt=0.0, le=2.0, description="navigation speed limit, m/s (below the base's own)")
    max_angular_rad_s: float = Field(default=1.0, gt=0.0, le=3.0, description="navigation turn-rate limit, rad/s")
    stop_margin_m: float = Field(default=0.03, ge=0.0, le=0.5, description="collision monitor: anything this close to the footprint, in the way, stops the base, m")
    slow_margin_m: float = Field(default=0.25, ge=0.0, le=2.0, description="collision monitor: within this of the footprint the base slows down, m")
    approach_speed_m_s: float = Field(default=0.2, gt=0.0, le=1.0, description="approach: speed limit near a target, m/s")
    approach_track_stale_s: float = Field(default=1.5, gt=0.0, description="approach: no fresh view of the target for this long while still far: lost_target, s")
    approach_lost_wait_s: float = Field(default=4.0, gt=0.0, description="approach: a target the tracker reports lost is waited for this long, the base "
                                        "standing, while the tracker searches wider: then lost_target, s")
    progress_timeout_s: float = Field(default=6.0, gt=0.0, description="no progress for this long: a recovery (replan, back off, turn), s")
    max_recoveries: int = Field(default=3, ge=0, le=10, description="recoveries before a goal ends blocked")
