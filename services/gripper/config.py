"""Settings of the gripper service (units in the names; see `mobigrasp run gripper --print-settings`)."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

from common.runtime.driver import DriverSettings
from common.runtime.settings import ServiceSettings
from services.gripper.drivers import GRIPPER_DRIVERS


class CanSettings(DriverSettings):
    """The CAN bus of the ``odrive`` driver (python-can)."""

    interface: str = Field(default="virtual", description="python-can interface: socketcan, slcan, pcan, virtual...")
    channel: str = Field(default="mobigrasp-gripper", description="python-can channel: can0, /dev/ttyACM0, PCAN_USBBUS1...")
    bitrate: int = Field(default=1_000_000, gt=0, description="CAN bit rate, bit/s (ignored by virtual)")
    node_id: int = Field(default=0, ge=0, le=63, description="the ODrive axis' CAN node id")


class GripperSettings(ServiceSettings):
    """Gripper over CAN with current-feedback PID."""

    gripper_driver: Annotated[str, GRIPPER_DRIVERS] = Field(
        default="odrive-emulated", description="motor controller: odrive (ODrive's CAN Simple on can), or odrive-emulated (the same "
        "driver, an emulated ODrive on a python-can virtual bus driving the twin's gripper motor)")
    can: CanSettings = Field(default_factory=CanSettings, description="the odrive driver's CAN bus")
    heartbeat_timeout_s: float = Field(default=0.35, gt=0.0, description="no heartbeat for this long (3 missed at 100 ms): fault, s")
    feedback_timeout_s: float = Field(default=0.1, gt=0.0, description="no encoder estimates for this long (10 missed at 10 ms; counted from the end of a stall of this process): fault, s")
    control_hz: float = Field(default=200.0, ge=50.0, le=1000.0, description="current PID rate, Hz")
    state_hz: float = Field(default=100.0, ge=10.0, le=1000.0, description="gripper/state publish rate, Hz")
    command_max_age_s: float = Field(default=0.5, gt=0.0, description="older commands are refused (stale), s")

    fragile_current_a: float = Field(default=0.25, gt=0.0, le=2.0, description="squeeze current for fragile objects (eggs, cups), A")
    normal_current_a: float = Field(default=0.75, gt=0.0, le=2.0, description="squeeze current for ordinary objects, A")
    firm_current_a: float = Field(default=1.5, gt=0.0, le=2.0, description="squeeze current for heavy or firm objects, A")
    approach_speed_m_s: float = Field(default=0.03, gt=0.0, le=0.08, description="closing speed until contact, m/s")
    move_speed_m_s: float = Field(default=0.06, gt=0.0, le=0.08, description="opening and positioning speed, m/s")
    move_current_a: float = Field(default=0.6, gt=0.0, le=2.0, description="current limit while opening or positioning, A")
    hold_current_a: float = Field(default=0.1, gt=0.0, le=2.0, description="current limit of a position hold (idle; a fault with no object squeezed): no squeeze, A")
    kp: float = Field(default=0.3, ge=0.0, description="current PID: proportional gain, A/A")
    ki_per_s: float = Field(default=20.0, ge=0.0, description="current PID: integral gain, 1/s")
    kd_s: float = Field(default=0.0, ge=0.0, description="current PID: derivative gain, s")
    contact_rise_a: float = Field(default=0.06, gt=0.0, le=1.0, description="contact: the current this far above its level while closing freely...")
    contact_current_ratio: float = Field(default=0.6, gt=0.0, lt=1.0, description="...or above this share of the target, if lower...")
    contact_speed_ratio: float = Field(default=0.3, gt=0.0, lt=1.0, description="...while the closing speed falls below this share of the approach speed")
    slip_width_m: float = Field(default=0.003, gt=0.0, description="holding: the fingers closing this much further is a slip (pads give ~1.5 mm under a firm squeeze), m")
    slip_current_ratio: float = Field(default=0.5, gt=0.0, lt=1.0, description="holding: the current falling below this share of the target is a slip")
    regrip_factor: float = Field(default=1.25, ge=1.0, le=2.0, description="a slip raises the target by this factor...")
    regrip_max_factor: float = Field(default=1.6, ge=1.0, le=3.0, description="...up to this factor of the profile's current")
