"""Settings of the gripper service (units in the names; see `mobigrasp run gripper --print-settings`)."""

from __future__ import annotations

from common.runtime.settings import ServiceSettings


class GripperSettings(ServiceSettings):
    """Gripper over CAN with current-feedback PID."""
