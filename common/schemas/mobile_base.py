"""Mobile base messages: odometry, lidar scans, velocity commands, the navigation action."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from common.schemas.message import Message
from common.schemas.types import Float32Vector, Identifier, OccupancyCells, Pose2D, Sequence, ShortText, Stamp, Text


class Odometry(Message):
    """The base pose in ``frame_id`` (``odom``: wheel odometry, drifts; ``map``: localized), with
    body-frame velocities (m/s forward, rad/s counter-clockwise)."""

    SCHEMA = "Odometry"
    VERSION = 1

    stamp_ns: Stamp
    frame_id: Literal["odom", "map"] = "odom"
    pose: Pose2D
    linear_m_s: float
    angular_rad_s: float


class LidarScan(Message):
    """A planar scan. Beam i points at ``angle_min_rad + i * angle_increment_rad`` in the lidar
    frame; ``ranges_m`` has NaN where there was no return. ``intensities`` may be empty."""

    SCHEMA = "LidarScan"
    VERSION = 1

    stamp_ns: Stamp
    sequence: Sequence
    frame_id: ShortText = "lidar"
    angle_min_rad: float
    angle_increment_rad: float = Field(gt=0.0)
    range_min_m: float = Field(ge=0.0)
    range_max_m: float = Field(gt=0.0)
    scan_time_s: float = Field(ge=0.0)
    ranges_m: Float32Vector
    intensities: Float32Vector | None = None

    @model_validator(mode="after")
    def _beams(self) -> "LidarScan":
        if not 1 <= self.ranges_m.shape[0] <= 100_000:
            raise ValueError(f"ranges_m has {self.ranges_m.shape[0]} beams")
        if self.intensities is not None and self.intensities.shape != self.ranges_m.shape:
            raise ValueError("intensities and ranges_m differ in length")
        return self


class VelocityCommand(Message):
    """A body-frame velocity for the skid-steer base; the driver stops it when commands stop
    arriving (its watchdog)."""

    SCHEMA = "VelocityCommand"
    VERSION = 1

    stamp_ns: Stamp
    linear_m_s: float = Field(ge=-5.0, le=5.0)
    angular_rad_s: float = Field(ge=-10.0, le=10.0)
    source: ShortText = "navigation"


class NavigationGoal(Message):
    """Drive to ``pose`` (map frame), or ``approach`` the tracked target ``track_id``: stand with
    the target ``standoff_m`` from the base's origin (horizontally) at ``standoff_bearing_rad``
    in ``base_link`` (0: straight ahead), keeping it in the camera's view, replanning as the track
    moves. ``max_speed_m_s`` caps the speed below the base's own limit. ``reach_m``: where an
    approach stands first farther off than it must stand at last (``standoff_m`` where it looks from,
    a far target), how near it must then come (the arm's reach): its line of approach has room for
    the base at both.
    Version 2 added ``standoff_bearing_rad`` and ``max_speed_m_s``; 3 ``deadline_ns`` and ``requester``;
    4 ``reach_m``."""

    SCHEMA = "NavigationGoal"
    VERSION = 4

    mode: Literal["pose", "approach"]
    pose: Pose2D | None = None
    track_id: Identifier | None = None
    standoff_m: float = Field(default=0.45, gt=0.0, le=5.0)
    standoff_bearing_rad: float = Field(default=0.0, ge=-1.6, le=1.6)
    reach_m: float | None = Field(default=None, gt=0.0, le=5.0)
    position_tolerance_m: float = Field(default=0.05, gt=0.0)
    yaw_tolerance_rad: float = Field(default=0.1, gt=0.0)
    max_speed_m_s: float | None = Field(default=None, gt=0.0, le=5.0)
    deadline_ns: Stamp | None = None
    """The goal is refused if it reaches the server after this (robot clock); ``ActionClient``
    sets it to the send time plus its timeout."""
    requester: Identifier | None = None
    """The service that commands the goal and must stay alive for it (motion, for a grasp's
    approach): its heartbeat silent for ``heartbeat_timeout_s`` cancels the goal."""

    @model_validator(mode="after")
    def _target(self) -> "NavigationGoal":
        if self.mode == "pose" and self.pose is None:
            raise ValueError("mode 'pose' needs pose")
        if self.mode == "approach" and self.track_id is None:
            raise ValueError("mode 'approach' needs track_id")
        return self


class NavigationFeedback(Message):
    """Progress of a navigation goal."""

    SCHEMA = "NavigationFeedback"
    VERSION = 1

    stamp_ns: Stamp
    phase: Literal["planning", "driving", "recovering", "aligning"]
    pose: Pose2D
    distance_remaining_m: float = Field(ge=0.0)


class NavigationResult(Message):
    """How a navigation goal ended, and where the base stands (map frame)."""

    SCHEMA = "NavigationResult"
    VERSION = 1

    stamp_ns: Stamp
    outcome: Literal["succeeded", "failed", "canceled", "blocked", "lost_target"]
    pose: Pose2D
    reason: Text = ""


class OccupancyGridMap(Message):
    """The base's occupancy map (ROS ``nav_msgs/OccupancyGrid``): cell (row, col) covers
    ``origin + (col, row) * resolution_m`` onwards, in the map frame; ``path_xy_m`` is the path the
    base drove, flattened ``x0, y0, x1, y1, ...`` (map frame)."""

    SCHEMA = "OccupancyGridMap"
    VERSION = 1

    stamp_ns: Stamp
    frame_id: Literal["map"] = "map"
    resolution_m: float = Field(gt=0.0, le=1.0)
    origin_x_m: float
    origin_y_m: float
    cells: OccupancyCells
    path_xy_m: Float32Vector | None = None
    surface_xy_m: Float32Vector | None = None
    """For each occupied cell (``cells > 65``, in row-major order), where in it the returns fell,
    flattened ``x, y`` pairs: localization on the saved map finer than its grid."""
    mode: Literal["mapping", "localization"] = "mapping"

    @model_validator(mode="after")
    def _cells(self) -> "OccupancyGridMap":
        if not (1 <= self.cells.shape[0] <= 10_000 and 1 <= self.cells.shape[1] <= 10_000):
            raise ValueError(f"cells of shape {self.cells.shape}: 1 to 10000 per side")
        for name in ("path_xy_m", "surface_xy_m"):
            values = getattr(self, name)
            if values is not None and values.shape[0] % 2:
                raise ValueError(f"{name} has an odd number of values (x, y pairs)")
        if self.surface_xy_m is not None and self.surface_xy_m.shape[0] != 2 * int((self.cells > 65).sum()):
            raise ValueError(f"surface_xy_m has {self.surface_xy_m.shape[0] // 2} points for {int((self.cells > 65).sum())} occupied cells")
        return self


class MapRequest(Message):
    """Ask the base for its map (``base/map``)."""

    SCHEMA = "MapRequest"
    VERSION = 1

    include_path: bool = True


class LocalizeRequest(Message):
    """Tell the base where it stands in the map (an initial pose, ROS's "2D Pose Estimate"); with
    ``reset_map`` the map is started afresh there (mapping mode)."""

    SCHEMA = "LocalizeRequest"
    VERSION = 1

    pose: Pose2D
    reset_map: bool = False


class LocalizeResponse(Message):
    SCHEMA = "LocalizeResponse"
    VERSION = 1

    stamp_ns: Stamp
    accepted: bool
    pose: Pose2D
    reason: Text = ""
