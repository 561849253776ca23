"""Settings of the motion service (units in the names; see `mobigrasp run motion --print-settings`)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from common.runtime.driver import DriverSettings
from common.runtime.settings import ServiceSettings
from services.motion.drivers import ARM_DRIVERS

Joints5 = tuple[int, int, int, int, int]


class DynamixelSettings(DriverSettings):
    """The ``dynamixel`` arm driver (X-series servos, Protocol 2.0)."""

    port: str = Field(default="/dev/ttyUSB0", description="the serial port of the servo bus")
    baudrate: int = Field(default=1_000_000, gt=0, description="the bus baud rate")
    ids: Joints5 = Field(default=(1, 2, 3, 4, 5), description="servo id of joint0..joint4")
    zero_counts: Joints5 = Field(default=(2048,) * 5, description="servo position (counts) at each joint's zero")
    directions: tuple[Literal[1, -1], Literal[1, -1], Literal[1, -1], Literal[1, -1], Literal[1, -1]] = Field(
        default=(1,) * 5, description="1 or -1, servo direction against each joint's")
    torque_per_amp_nm_a: tuple[float, float, float, float, float] = Field(
        default=(1.78,) * 5, description="each servo's output torque per ampere of present current (XM430-W350: 1.78), N*m/A: the joint "
        "state's effort in N*m, for contact sensing")


class MotionSettings(ServiceSettings):
    """Motion control: IK, reachability, streamed jerk-limited motion, the grasp action."""

    arm_driver: Annotated[str, ARM_DRIVERS] = Field(default="sim", description="arm driver: sim (the twin) or dynamixel (X-series servos, Protocol 2.0)")
    dynamixel: DynamixelSettings = Field(default_factory=DynamixelSettings, description="the dynamixel driver's settings")
    state_timeout_s: float = Field(default=0.5, gt=0.0, description="no joint state for this long: the arm is reported quiet, s")
    control_hz: float = Field(default=100.0, ge=50.0, le=1000.0, description="ruckig streaming rate, Hz")
    stale_state_s: float = Field(default=0.2, gt=0.0, description="joint state older than this while moving: controlled stop, s")
    base_silent_s: float = Field(default=1.5, gt=0.0, description="a grasp ends when the base under the arm (not driving) is silent "
                                 "this long; while it drives for the grasp, the heartbeat timeout (0.5 s) holds, s")
    stall_stop_s: float = Field(default=0.5, gt=0.0, description="this process's own control loop stalled this long while moving or during a "
                                "grasp (frozen, starved): controlled stop, the goal ends; nothing carries on after a freeze, s")
    command_max_age_s: float = Field(default=0.5, gt=0.0, description="older commands are refused (stale), s")
    collaborative: bool = Field(default=False, description="collaborative mode: joint speeds capped at the collaborative scale, the tool at collaborative_tool_speed_m_s")
    collaborative_speed_scale: float = Field(default=0.35, gt=0.0, le=1.0, description="speed scale in collaborative mode")
    collaborative_tool_speed_m_s: float = Field(default=0.25, gt=0.0, description="collaborative mode: the TCP's peak speed along a planned motion, m/s")
    # the grasp action
    locate_timeout_s: float = Field(default=8.0, gt=0.0, description="a grasp goal waits this long for the target's first 3D point, s")
    track_stale_s: float = Field(default=1.0, gt=0.0, description="no fresh track update for this long while tracking: controlled stop, s")
    move_timeout_s: float = Field(default=15.0, gt=0.0, description="one streamed move of a grasp must end within this, s")
    pregrasp_distance_m: float = Field(default=0.12, gt=0.0, le=0.3, description="the pre-grasp pose, back from the grasp along the approach, m")
    min_track_confidence: float = Field(default=0.6, ge=0.0, le=1.0, description="track updates below this confidence are not used (partial depth), 0-1")
    max_track_jump_m: float = Field(default=0.015, gt=0.0, description="a track update this far from the last one used is not used (a partial view, a wrong match), m")
    handoff_m: float = Field(default=0.05, ge=0.0, description="this close to the pre-grasp pose the wrist camera is too near the object (D415: 0.16 m): the estimate is final, s")
    approach_steps: int = Field(default=4, ge=1, le=20, description="waypoints of the straight approach from the pre-grasp pose")
    approach_speed_scale: float = Field(default=0.3, gt=0.0, le=1.0, description="the approach and the lift at this share of the goal's speed")
    fragile_approach_scale: float = Field(default=0.2, gt=0.0, le=1.0, description="with the fragile profile, the approach where the finger "
                                          "tips go down past the object's top at this share of its speed: a finger landing on an object pressed it "
                                          "30 N at full speed (the impact, as a 10 ms mean; cups give at 15 N), 18 N at 0.4 and 11 N at 0.2")
    settle_s: float = Field(default=0.3, ge=0.0, description="after the lift, wait this long before the hold is verified again, s")
    still_timeout_s: float = Field(default=0.0, ge=0.0, description="a target seen moving at the pre-grasp pose is waited for this long to come to rest "
                                   "before the final estimate (a push of 10 cm at 2 cm/s takes 5 s), s; 0, the default: never waited for "
                                   "(measured at 6 s: bench/pick.py --moving no better, 0.917 either way, and in reach 0.833 against 1.0: "
                                   "the views' drift as the camera closes in reads as motion, and the close camera then loses the target)")
    settle_updates: int = Field(default=5, ge=1, le=30, description="fresh track updates (the most confident of the newest) for the final estimate")
    open_margin_m: float = Field(default=0.04, ge=0.0, description="the gripper opens to the object's width plus this (the estimate's error on both sides), m")
    grip_timeout_s: float = Field(default=6.0, gt=0.0, description="the gripper must open, or hold, within this, s")
    min_held_width_m: float = Field(default=0.004, ge=0.0, description="fingers closer than this mean nothing is held, m")
    base_approach_timeout_s: float = Field(default=60.0, gt=0.0, description="an out-of-reach target: the base's approach must end within this, s")
    max_base_approaches: int = Field(default=3, ge=0, le=5, description="approaches by the base per grasp before out_of_reach stands (0: the base never moves)")
    max_attempts: int = Field(default=3, ge=1, le=10, description="a grasp that misses (an empty grip, a slip in the lift, a contact on the way "
                              "down, the track lost while reaching) backs off and tries again from a fresh view, this many attempts in all")
    contact_force_n: float = Field(default=6.0, gt=0.0, le=50.0, description="on the way down, a change of the tool force the joint torques "
                                   "give (beyond gravity) over this is a contact: the arm holds where it is measured, backs off and tries again, N")
    search: bool = Field(default=False, description="a text prompt that matches nothing in view is searched for (look poses, then base turns), "
                         "the base turning to it and driving to it in two stages; experimental, off by default: a far start does not yet "
                         "end in a grasp reliably (the track is lost on the drive; see issue 18)")
    search_pan_rad: tuple[float, ...] = Field(default=(0.7, 1.4), description="the search's arm turns to each side (base yaw joint), rad")
    search_turn_rad: float = Field(default=1.5708, gt=0.3, le=3.2, description="the search's base turn between rounds of looks, rad")
    search_settle_s: float = Field(default=0.4, ge=0.0, le=5.0, description="at each search pose, wait this long for a frame from there, s")
    far_view_m: float = Field(default=0.75, gt=0.3, le=3.0, description="a target farther than this is first driven to this far, then looked at from the near look pose, m")
    base_approach_speed_m_s: float = Field(default=0.2, gt=0.0, le=1.0, description="the base's speed limit while it brings a target into reach, m/s")
