"""The motion service process: wiring between the bus and the motion logic.

Today it runs the arm driver and publishes the measured joint state (``arm/joint_state``); IK,
planning, streaming and the grasp action land with issue #6, and the heartbeat says so.
"""

from __future__ import annotations

from common.bus import keys
from common.runtime.driver import load_driver, relay_stream
from common.runtime.service import Service
from services.motion.config import MotionSettings
from services.motion.drivers import BACKENDS


class MotionService(Service[MotionSettings]):
    """Motion control: IK, reachability, streamed jerk-limited motion, the grasp action."""

    name = "motion"
    settings_type = MotionSettings
    capability_issue = 6

    async def run(self) -> None:
        self.arm = load_driver(BACKENDS, self.settings.arm_driver, self.bus)
        await self.arm.connect()
        self.resources.push_async_callback(self.arm.close)
        joint_state = self.bus.publisher(keys.JOINT_STATE)
        self.tasks.create_task(relay_stream(self, "arm", self.arm.read_state, joint_state.put, self.settings.state_timeout_s))
        await super().run()
