"""Test-double services, run as real processes by the tests (``python -m common.doubles NAME``).

They use the real runtime and real keys, and behave badly on purpose where a test needs it: a
segmentation server that answers too late, an action server that takes its time and honours
cancel, a service that crashes.
"""

from __future__ import annotations

import asyncio
import sys

from pydantic import Field

from common.bus import keys, now_ns
from common.bus.action import ActionServer, GoalContext
from common.runtime.main import run_service
from common.runtime.service import Service
from common.runtime.settings import ServiceSettings
from common.schemas import (
    FrameRef,
    NavigationFeedback,
    NavigationGoal,
    NavigationResult,
    Pose2D,
    SegmentationRequest,
    SegmentationResult,
)


class SlowSegmenterSettings(ServiceSettings):
    reply_delay_s: float = Field(default=0.0, ge=0.0, description="wait this long before answering, s")


class SlowSegmenter(Service[SlowSegmenterSettings]):
    """Answers segmentation requests with no mask, after ``reply_delay_s``."""

    name = "slowseg"
    settings_type = SlowSegmenterSettings

    async def run(self) -> None:
        async def answer(request: SegmentationRequest) -> SegmentationResult:
            await asyncio.sleep(self.settings.reply_delay_s)
            ref = request.frame_ref or FrameRef(sequence=request.frame.sequence, stamp_ns=request.frame.stamp_ns)  # type: ignore[union-attr]
            return SegmentationResult(request_id=request.request_id, frame_ref=ref, masks=(), backend="double")

        self.bus.serve(keys.SEGMENT, answer)
        self.set_health("ready")


class NavigateDoubleSettings(ServiceSettings):
    steps: int = Field(default=20, ge=1, description="feedback messages before success")
    step_s: float = Field(default=0.05, gt=0.0, description="time per step, s")


class NavigateDouble(Service[NavigateDoubleSettings]):
    """Serves the navigate action: drives a straight line in ``steps``; a cancel stops it where it is."""

    name = "navdouble"
    settings_type = NavigateDoubleSettings

    async def run(self) -> None:
        server = ActionServer(self.bus, keys.NAVIGATE, self._execute, check=self._check)
        self.resources.push_async_callback(server.close)
        self.set_health("ready")

    @staticmethod
    def _check(goal: NavigationGoal) -> str | None:
        return None if goal.mode == "pose" else "navdouble only drives to poses"

    async def _execute(self, ctx: GoalContext[NavigationGoal, NavigationFeedback]) -> NavigationResult:
        target = ctx.goal.pose
        assert target is not None  # _check accepted only pose goals
        steps = self.settings.steps
        pose = Pose2D(x_m=0.0, y_m=0.0, yaw_rad=0.0)
        for i in range(1, steps + 1):
            if ctx.cancel_requested.is_set():
                return NavigationResult(stamp_ns=now_ns(), outcome="canceled", pose=pose, reason="canceled")
            pose = Pose2D(x_m=target.x_m * i / steps, y_m=target.y_m * i / steps, yaw_rad=target.yaw_rad)
            remaining = ((target.x_m - pose.x_m) ** 2 + (target.y_m - pose.y_m) ** 2) ** 0.5
            await ctx.feedback(NavigationFeedback(stamp_ns=now_ns(), phase="driving", pose=pose, distance_remaining_m=remaining))
            await asyncio.sleep(self.settings.step_s)
        return NavigationResult(stamp_ns=now_ns(), outcome="succeeded", pose=pose)


class CrashySettings(ServiceSettings):
    crash_after_s: float = Field(default=0.5, ge=0.0, description="raise this long after start, s")


class Crashy(Service[CrashySettings]):
    """Crashes (an unhandled exception in one of its tasks) ``crash_after_s`` after start."""

    name = "crashy"
    settings_type = CrashySettings

    async def run(self) -> None:
        self.set_health("ready")
        self.tasks.create_task(self._crash())

    async def _crash(self) -> None:
        await asyncio.sleep(self.settings.crash_after_s)
        raise RuntimeError("crashy crashed on purpose")


DOUBLES: dict[str, type[Service]] = {cls.name: cls for cls in (SlowSegmenter, NavigateDouble, Crashy)}


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in DOUBLES:
        print(f"usage: python -m common.doubles {{{','.join(DOUBLES)}}} [service options]", file=sys.stderr)
        return 2
    return run_service(DOUBLES[argv[0]], argv[1:])


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
