"""The e-stop latch and the release rules, with no bus: what the safety service decides.

The latch is engaged by anyone and released only by a deliberate request, which is refused while
anything still moves (IEC 60204-1: resetting a stop must not restart the machine; ISO 3691-4: no
automatic restart). It is kept in a file, written atomically, so a restart of the safety service
keeps who engaged it and why. The service always starts engaged: a robot deployment starts work
with a deliberate release.
"""

from __future__ import annotations

import json
import logging
import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path

from common.schemas import GripperState, JointState, Odometry, VelocityCommand
from common.schemas.types import SHORT_TEXT_MAX, clip

log = logging.getLogger("mobigrasp.safety")


@dataclass
class Latch:
    """The latch as it is kept: engaged or not, since when, by whom, why, and how many changes."""

    engaged: bool = True
    since_ns: int = 0
    by: str = "safety"
    reason: str = "started: a deliberate release starts work"
    latch_sequence: int = 0

    def engage(self, by: str, reason: str, now_ns: int) -> bool:
        """Engage (a no-op when engaged already: the first engagement's who and why are kept)."""
        if self.engaged:
            return False
        self.engaged, self.since_ns, self.by, self.reason = True, now_ns, clip(by, SHORT_TEXT_MAX), clip(reason)
        self.latch_sequence += 1
        return True

    def release(self, by: str, reason: str, now_ns: int) -> None:
        self.engaged, self.since_ns, self.by, self.reason = False, now_ns, clip(by, SHORT_TEXT_MAX), clip(reason)
        self.latch_sequence += 1


class LatchFile:
    """The latch on disk: one JSON file, replaced atomically (write, fsync, rename)."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def load(self) -> Latch | None:
        """The latch last saved, or None when there is none or it cannot be read (logged)."""
        try:
            data = json.loads(self.path.read_text())
            return Latch(engaged=bool(data["engaged"]), since_ns=int(data["since_ns"]), by=clip(str(data["by"]), SHORT_TEXT_MAX),
                         reason=clip(str(data["reason"])), latch_sequence=int(data["latch_sequence"]))
        except FileNotFoundError:
            return None
        except (OSError, ValueError, KeyError, TypeError) as exc:
            log.error("the saved latch %s cannot be read (%s): starting engaged", self.path, exc)
            return None

    def save(self, latch: Latch) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp")
        with open(tmp, "w") as f:
            json.dump(asdict(latch), f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)


def start_latch(saved: Latch | None, now_ns: int) -> Latch:
    """The latch at start: engaged always. An engaged saved latch comes back as it was (who, why,
    since); a released one (or none) is engaged by the start itself."""
    if saved is not None and saved.engaged:
        return saved
    sequence = saved.latch_sequence + 1 if saved is not None else 0
    return Latch(engaged=True, since_ns=now_ns, by="safety", reason="started: a deliberate release starts work", latch_sequence=sequence)


@dataclass
class Limits:
    """Speeds above which an actuator counts as moving (from the settings)."""

    arm_rad_s: float
    base_m_s: float
    base_rad_s: float
    gripper_m_s: float


def _fast(values, limit: float) -> bool:
    return any(not math.isfinite(v) or abs(v) > limit for v in values)


def what_moves(limits: Limits, arm: JointState | None, base: Odometry | None, gripper: GripperState | None,
               teleop: VelocityCommand | None) -> list[str]:
    """Everything that still moves (or is commanded to, by teleop), by name; each argument is the
    latest fresh sample of its kind, or None."""
    moving = []
    if arm is not None and _fast(arm.velocity[:5], limits.arm_rad_s):
        moving.append(f"the arm (joint speed {max(abs(v) for v in arm.velocity[:5]):.3f} rad/s)")
    if base is not None and (_fast((base.linear_m_s,), limits.base_m_s) or _fast((base.angular_rad_s,), limits.base_rad_s)):
        moving.append(f"the base ({base.linear_m_s:.3f} m/s, {base.angular_rad_s:.3f} rad/s)")
    if gripper is not None and _fast((gripper.velocity_m_s,), limits.gripper_m_s):
        moving.append(f"the gripper ({gripper.velocity_m_s * 1000:.1f} mm/s)")
    if teleop is not None and (teleop.linear_m_s != 0.0 or teleop.angular_rad_s != 0.0):
        moving.append(f"teleop from {teleop.source!r} ({teleop.linear_m_s:.2f} m/s, {teleop.angular_rad_s:.2f} rad/s): it must send zero first")
    return moving
