"""Sample data and test doubles for mobigrasp's tests (and services' tests); never imported by
production code.

``sample_messages()`` holds one deterministic, realistic instance of every registered message: the
codec's round-trip table, the golden payloads and the fuzzers all start from it.

The test-double services at the end run as real processes (``python -m common.testing NAME``) on
the real runtime and keys, and misbehave on purpose: a segmentation server that answers late, an
action server that takes its time and honours cancel, a service that crashes.
"""

from __future__ import annotations

import asyncio
import sys

import numpy as np
from pydantic import Field

from common.bus import keys, now_ns
from common.bus.action import ActionServer, GoalContext
from common.errors import ConfigError
from common.runtime.main import run_service
from common.runtime.service import Service
from common.runtime.settings import ServiceSettings
from common.schemas import (
    ActionStatus,
    ArmCommand,
    AudioChunk,
    CancelRequest,
    CancelResponse,
    EStop,
    GoalResponse,
    GraspAttempt,
    GraspFeedback,
    GraspGoal,
    GraspResult,
    GripperCommand,
    GripperMotorCommand,
    GripperMotorState,
    GripperState,
    Heartbeat,
    JointSetpoint,
    JointState,
    JointTrajectory,
    LidarScan,
    LocalizeRequest,
    LocalizeResponse,
    MapRequest,
    Message,
    NavigationFeedback,
    NavigationGoal,
    NavigationResult,
    ObjectDescription,
    OccupancyGridMap,
    Odometry,
    OperatorPrompt,
    Probe,
    RGBDFrame,
    SafetyReleaseRequest,
    SafetyReleaseResponse,
    SafetyState,
    SegmentationRequest,
    SegmentationResult,
    ServiceEvent,
    SimClock,
    SimGroundTruth,
    SimObject,
    SimObjectMotion,
    SimProp,
    SimReset,
    SimResetDone,
    TrackUpdate,
    VelocityCommand,
    VoiceIntent,
    VoiceTranscript,
)
from common.schemas.arm import TrajectoryPoint
from common.schemas.camera import CameraIntrinsics, FrameRef
from common.schemas.grasp import GraspOutcome
from common.schemas.types import HEIGHT_UNSEEN, PixelBox, Pose2D
from common.schemas.vision import HeightMap, PromptPoint, PromptStroke, SegmentationPrompt, SegmentMask

STAMP_NS = 1_718_000_000_123_456_789
"""A fixed robot-clock time the samples are stamped around."""

ARM_JOINTS = ("joint1", "joint2", "joint3", "joint4", "joint5")

# (x0, y0, x1, y1) as fractions of the image, RGB, distance in mm: a mug, a box, a bottle.
_OBJECTS = (
    ((0.18, 0.45, 0.34, 0.78), (200, 40, 35), 520),
    ((0.45, 0.35, 0.70, 0.72), (40, 90, 190), 610),
    ((0.76, 0.20, 0.86, 0.80), (30, 160, 70), 560),
)


def _joint_state(stamp_ns: int) -> JointState:
    return JointState(
        stamp_ns=stamp_ns,
        names=ARM_JOINTS,
        position=(0.12, -0.85, 1.31, 0.42, 0.031),
        velocity=(0.0, 0.01, -0.02, 0.0, 0.0),
        effort=(0.05, 1.9, 0.8, 0.12, 2.5),
    )


def sample_rgbd_frame(width: int = 640, height: int = 480, seed: int = 0) -> RGBDFrame:
    """A D415-like frame of a table with three box-shaped objects: smooth shading, sensor noise,
    and 2-3 % depth holes (zeros) at object edges and scattered. Depth in mm (``depth_scale_m``
    0.001); intrinsics scaled from fx = 615 px at 640 px wide."""
    rng = np.random.default_rng(seed)
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    u, v = xs / width, ys / height
    # A tilted table: farther at the top of the image, a slight left-right slope.
    depth_mm = 900.0 - 350.0 * v + 40.0 * u
    shade = 0.75 + 0.25 * (1.0 - v)
    color = np.empty((height, width, 3), np.float32)
    color[..., 0] = 150.0 * shade + 30.0 * u
    color[..., 1] = 120.0 * shade
    color[..., 2] = 90.0 * shade + 20.0 * v
    edges = np.zeros((height, width), bool)
    for (fx0, fy0, fx1, fy1), rgb, dist in _OBJECTS:
        x0, x1 = int(fx0 * width), max(int(fx1 * width), int(fx0 * width) + 2)
        y0, y1 = int(fy0 * height), max(int(fy1 * height), int(fy0 * height) + 2)
        light = (0.85 + 0.15 * (1.0 - u[y0:y1, x0:x1]))[..., None]
        color[y0:y1, x0:x1] = np.asarray(rgb, np.float32) * light
        depth_mm[y0:y1, x0:x1] = dist + 15.0 * (v[y0:y1, x0:x1] - fy0)
        edges[y0:y1, x0] = edges[y0:y1, x1 - 1] = True
    color += rng.normal(0.0, 1.5, color.shape).astype(np.float32)
    depth_mm += rng.normal(0.0, 1.5, depth_mm.shape).astype(np.float32)
    depth = np.clip(np.rint(depth_mm), 0, 65535).astype(np.uint16)
    # Holes: the shadow side of every object and 2 % scattered speckle, as stereo depth shows.
    holes = edges | (rng.random(depth.shape) < 0.02)
    depth[holes] = 0
    scale = width / 640.0
    intrinsics = CameraIntrinsics(
        width_px=width,
        height_px=height,
        fx_px=615.3 * scale,
        fy_px=615.6 * (height / 480.0),
        cx_px=width / 2.0 - 0.5 + 4.2 * scale,
        cy_px=height / 2.0 - 0.5 - 2.7 * scale,
        model="inverse_brown_conrady",
        distortion=(0.0, 0.0, 0.0, 0.0, 0.0),
    )
    return RGBDFrame(
        stamp_ns=STAMP_NS + seed,
        sequence=1200 + seed,
        camera_id="wrist",
        frame_id="camera_color_optical",
        color=np.clip(np.rint(color), 0, 255).astype(np.uint8),
        depth=depth,
        depth_scale_m=0.001,
        intrinsics=intrinsics,
        joint_state=_joint_state(STAMP_NS + seed - 2_000_000),
    )


def _box_mask(height: int, width: int, box: PixelBox, rng: np.random.Generator) -> np.ndarray:
    mask = np.zeros((height, width), bool)
    mask[int(box.y0_px) : int(box.y1_px), int(box.x0_px) : int(box.x1_px)] = True
    return mask & (rng.random(mask.shape) > 0.03)  # a ragged, not quite solid mask


def _vision_samples(frame: RGBDFrame, rng: np.random.Generator) -> list[Message]:
    h, w = frame.depth.shape
    ref = frame.ref()
    prompt = SegmentationPrompt(
        points=(PromptPoint(x_px=18.5, y_px=30.0), PromptPoint(x_px=5.0, y_px=4.0, positive=False)),
        box=PixelBox(x0_px=10.0, y0_px=20.0, x1_px=23.0, y1_px=38.0),
        strokes=(PromptStroke(kind="lasso", points_px=((9.0, 19.0), (24.0, 19.5), (24.0, 39.0))),),
        text="the red mug",
    )
    boxes = (PixelBox(x0_px=11.0, y0_px=21.0, x1_px=22.0, y1_px=37.0),
             PixelBox(x0_px=28.0, y0_px=16.0, x1_px=45.0, y1_px=35.0))
    masks = tuple(
        SegmentMask(mask=(m := _box_mask(h, w, b, rng)), score=s, box=b, area_px=int(m.sum()))
        for b, s in zip(boxes, (0.953, 0.412))
    )
    return [
        SegmentationRequest(request_id="seg-0042", frame=frame, prompt=prompt, multimask=True),
        SegmentationResult(
            request_id="seg-0042", frame_ref=ref, masks=masks, backend="sam2-hiera-tiny",
            embedding_cached=True, encoder_ms=41.7, decoder_ms=6.25,
        ),
        TrackUpdate(
            stamp_ns=STAMP_NS + 33_000_000, track_id="track-7", frame_ref=ref, mask=masks[0].mask,
            box=boxes[0], point_camera_m=(-0.061, 0.048, 0.523), point_base_m=(0.412, 0.087, 0.035),
            extent_m=(0.095, 0.082, 0.11), major_axis_base=(0.98, 0.199, 0.0), top_z_m=0.087, support_z_m=-0.024, clear_m=(0.052, 0.07), clear_by_view=(False, True),
            surroundings=HeightMap(origin_m=(0.342, 0.017), cell_m=0.005, heights_mm=_heights()),
            confidence=0.87, age_ms=33.3, lost=False,
        ),
        OperatorPrompt(
            stamp_ns=STAMP_NS, prompt_id="op-13", source="draw", intent="select", prompt=prompt,
            frame_ref=ref, profile="fragile", operator_id="console-alice", needs_confirmation=True,
        ),
        GraspGoal(prompt=prompt, profile="fragile", approach="top", lift_height_m=0.15,
                  allow_base_motion=False, speed_scale=0.6),
    ]


def _heights() -> np.ndarray:
    """A 28 x 28 height map (mm): the support at -24, a neighbour at 110 in one corner, unseen behind."""
    heights = np.full((28, 28), -24, dtype=np.int16)
    heights[20:, 22:] = 110
    heights[:4, :] = HEIGHT_UNSEEN
    return heights


def _lidar_scan(rng: np.random.Generator) -> LidarScan:
    beams = 1081  # a 270 degree scan at 0.25 degree, like a Hokuyo UST-10LX
    angles = np.linspace(-3 * np.pi / 4, 3 * np.pi / 4, beams)
    ranges = (2.0 + 0.8 * np.cos(2 * angles) + rng.normal(0.0, 0.01, beams)).astype(np.float32)
    ranges[rng.random(beams) < 0.05] = np.nan  # no return
    intensities = rng.uniform(200.0, 3000.0, beams).astype(np.float32)
    return LidarScan(
        stamp_ns=STAMP_NS + 25_000_000, sequence=88, frame_id="lidar", angle_min_rad=float(angles[0]),
        angle_increment_rad=float(angles[1] - angles[0]), range_min_m=0.06, range_max_m=10.0,
        scan_time_s=0.025, ranges_m=ranges, intensities=intensities,
    )


def sample_messages() -> dict[str, Message]:
    """One deterministic, realistic instance of every registered message, by schema id (the
    round-trip test fails for a message in ``REGISTRY`` that has none here)."""
    rng = np.random.default_rng(20240611)
    frame = sample_rgbd_frame(64, 48, seed=1)
    pose = Pose2D(x_m=1.25, y_m=-0.4, yaw_rad=0.785)
    t = STAMP_NS
    samples: list[Message] = [
        frame,
        *_vision_samples(frame, rng),
        _lidar_scan(rng),
        _joint_state(t),
        GoalResponse(stamp_ns=t, goal_id="grasp-0001", accepted=False, reason="arm is in fault"),
        ActionStatus(stamp_ns=t, goal_id="grasp-0001", state="succeeded", detail="held", has_result=True),
        CancelRequest(stamp_ns=t, goal_id="nav-0002", reason="operator pressed stop"),
        CancelResponse(stamp_ns=t, goal_id="nav-0002", accepted=True, reason="stopping"),
        JointSetpoint(
            stamp_ns=t, sequence=5001, names=ARM_JOINTS, position=(0.1, -0.8, 1.3, 0.4, 0.02),
            velocity=(0.1, 0.0, -0.1, 0.0, 0.0), acceleration=(0.5, 0.0, -0.5, 0.0, 0.0), clamped=True,
        ),
        JointTrajectory(
            stamp_ns=t, plan_id="plan-17", names=ARM_JOINTS,
            points=tuple(
                TrajectoryPoint(
                    time_from_start_s=0.1 * i, position=tuple(0.05 * i + 0.01 * j for j in range(5)),
                    velocity=(0.5,) * 5, acceleration=(0.0,) * 5,
                )
                for i in range(4)
            ),
        ),
        ArmCommand(stamp_ns=t, command_id="cmd-9", mode="point", point_base_m=(0.35, -0.05, 0.12),
                   approach="front", speed_scale=0.5),
        GraspFeedback(stamp_ns=t, phase="approach", detail="closing in", target_base_m=(0.41, 0.09, 0.03),
                      distance_to_target_m=0.062),
        GraspResult(stamp_ns=t, outcome=GraspOutcome.OUT_OF_REACH, phase="ik", reason="0.9 m beyond reach",
                    held=False, standoff=pose,
                    attempts=(GraspAttempt(phase="verify", outcome=GraspOutcome.FAILED, reason="the fingers closed to 2 mm: nothing between them"),
                              GraspAttempt(phase="ik", outcome=GraspOutcome.OUT_OF_REACH, reason="0.9 m beyond reach"))),
        GripperCommand(stamp_ns=t, command_id="grip-3", mode="grip", width_m=0.04, speed_m_s=0.02,
                       profile="firm", current_target_a=1.8),
        GripperState(stamp_ns=t, width_m=0.0412, velocity_m_s=-0.003, current_a=1.62, current_setpoint_a=1.8,
                     phase="holding", contact=True, holding=True, faults=("overcurrent_warning",)),
        Heartbeat(
            stamp_ns=t, sequence=314, service="vision", instance="vision@robot1", state="degraded",
            host="robot1.local", pid=4242, uptime_s=3600.5, period_s=0.5, version="0.1.0",
            rates_hz={keys.TRACK.key("robot1"): 29.7, keys.CAMERA_RGBD.key("robot1", camera="wrist"): 30.0}, detail="camera frames late",
        ),
        ServiceEvent(stamp_ns=t, service="gripper", event="restarting", pid=4311, exit_code=-11,
                     restarts=2, backoff_s=4.0, detail="segfault in can driver"),
        Odometry(stamp_ns=t, frame_id="map", pose=pose, linear_m_s=0.21, angular_rad_s=-0.05),
        VelocityCommand(stamp_ns=t, linear_m_s=0.3, angular_rad_s=-0.4, source="teleop"),
        NavigationGoal(mode="approach", pose=pose, track_id="track-7", standoff_m=0.75, standoff_bearing_rad=0.1, reach_m=0.5,
                       position_tolerance_m=0.03, yaw_tolerance_rad=0.05, max_speed_m_s=0.25),
        OccupancyGridMap(stamp_ns=t, resolution_m=0.05, origin_x_m=-4.0, origin_y_m=-3.5,
                         cells=np.array([[-1, 0, 100], [100, 0, -1]], np.int8), path_xy_m=np.array([0.0, 0.0, 0.1, 0.02], np.float32),
                         surface_xy_m=np.array([-3.87, -3.48, -4.0, -3.43], np.float32)),
        MapRequest(include_path=False),
        LocalizeRequest(pose=pose, reset_map=True),
        LocalizeResponse(stamp_ns=t, accepted=False, pose=pose, reason="no scan yet"),
        NavigationFeedback(stamp_ns=t, phase="aligning", pose=pose, distance_remaining_m=0.35),
        NavigationResult(stamp_ns=t, outcome="blocked", pose=pose, reason="person in the way"),
        VoiceTranscript(stamp_ns=t, utterance_id="utt-55", text="pick up the red mug gently", confidence=0.91,
                        is_final=True, backend="whisper-small", speech_end_ns=t - 150_000_000, grammar_match=True,
                        intent=VoiceIntent(action="grasp", object=ObjectDescription(kind="mug", colour="red"), profile="fragile"),
                        needs_confirmation=False),
        AudioChunk(stamp_ns=t, stream_id="console-1", sequence=12, sample_rate_hz=16000,
                   samples=rng.integers(-3000, 3000, 320).astype(np.int16), push_to_talk=True),
        EStop(stamp_ns=t, engaged=True, source="console", reason="operator e-stop button"),
        SafetyState(stamp_ns=t, sequence=812, engaged=True, since_ns=t - 4_000_000_000, by="console:v3", reason="STOP pressed",
                    latch_sequence=5, publish_hz=20.0),
        SafetyReleaseRequest(stamp_ns=t, requester="cli:operator", reason="area checked, work resumes"),
        SafetyReleaseResponse(stamp_ns=t, released=False, reason="still moving: the base (0.120 m/s, 0.000 rad/s)",
                              state=SafetyState(stamp_ns=t, sequence=813, engaged=True, since_ns=t - 4_000_000_000, by="console:v3",
                                                reason="STOP pressed", latch_sequence=5)),
        Probe(stamp_ns=t, sequence=77, origin="bench@gpu-box",
              payload=rng.integers(0, 256, 300, dtype=np.uint8).tobytes()),
        SimClock(stamp_ns=t, sim_time_ns=12_500_000_000, realtime_factor=0.98),
        GripperMotorCommand(stamp_ns=t, mode="force", force_n=12.5, force_limit_n=30.0),
        GripperMotorState(stamp_ns=t, sequence=4321, width_m=0.052, velocity_m_s=-0.001, current_a=0.71, applied_force_n=-12.5),
        SimGroundTruth(stamp_ns=t, sim_time_ns=12_500_000_000, seed=7, base_position_m=(0.4, -0.1, 0.0), base_yaw_rad=0.3,
                       objects=(SimObject(name="obj0_cube", kind="cube", position_m=(0.62, 0.05, 0.43),
                                          orientation_wxyz=(0.99, 0.0, 0.0, 0.14), segmentation_id=31, crushed=False,
                                          peak_squeeze_n=3.5, crush_force_n=200.0),
                                SimObject(name="obj1_egg", kind="egg", position_m=(0.7, -0.12, 0.42),
                                          orientation_wxyz=(1.0, 0.0, 0.0, 0.0), segmentation_id=32, crushed=True,
                                          peak_squeeze_n=9.1, crush_force_n=6.0)), collisions=2),
        SimReset(seed=7, variant="outdoor", layout="clutter", base_pose=Pose2D(x_m=-0.5, y_m=0.2, yaw_rad=0.3)),
        SimResetDone(stamp_ns=t, seed=7, variant="outdoor", objects=("obj0_cube", "obj1_egg")),
        SimProp(position_m=(0.5, 1.6)),
        SimObjectMotion(name="obj1_egg", velocity_m_s=(0.0, 0.05), yaw_rate_rad_s=0.2, center_m=(0.6, 0.0), duration_s=1.5),
    ]
    return {m.schema_id(): m for m in samples}


# ------------------------------------------------------------------------------ test-double services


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
        server = ActionServer(self.bus, keys.NAVIGATE, self._execute, check=self._check, clock_ns=self.clock.now_ns)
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
    bad_settings: bool = Field(default=False, description="raise a ConfigError instead (as a missing checkpoint does)")


class Crashy(Service[CrashySettings]):
    """Crashes (an unhandled exception in one of its tasks) ``crash_after_s`` after start."""

    name = "crashy"
    settings_type = CrashySettings

    async def run(self) -> None:
        self.set_health("ready")
        self.tasks.create_task(self._crash())

    async def _crash(self) -> None:
        await asyncio.sleep(self.settings.crash_after_s)
        if self.settings.bad_settings:
            raise ConfigError("crashy: its driver's settings are bad, on purpose")
        raise RuntimeError("crashy crashed on purpose")


class ProberSettings(ServiceSettings):
    target: str = Field(default="gripper", description="service to probe")
    period_s: float = Field(default=0.2, gt=0.0, description="time between probes, s")


class Prober(Service[ProberSettings]):
    """Probes another service by query, over and over, and reports the last round trip in its
    health: two services talking through the router."""

    name = "prober"
    settings_type = ProberSettings

    async def run(self) -> None:
        self.set_health("degraded", f"no answer from {self.settings.target} yet")
        self.tasks.create_task(self._probe())

    async def _probe(self) -> None:
        sequence = 0
        while True:
            probe = Probe(stamp_ns=now_ns(), sequence=sequence, origin=self.name)
            try:
                answer = await self.bus.query(keys.PROBE_QUERY, probe, timeout_s=1.0, service=self.settings.target)
                rtt_ms = (now_ns() - answer.stamp_ns) / 1e6
                self.set_health("ready", f"{self.settings.target} answered probe {answer.sequence} in {rtt_ms:.2f} ms")
            except TimeoutError:
                self.set_health("degraded", f"no answer from {self.settings.target}")
            sequence += 1
            await asyncio.sleep(self.settings.period_s)


DOUBLES: dict[str, type[Service]] = {cls.name: cls for cls in (SlowSegmenter, NavigateDouble, Crashy, Prober)}


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in DOUBLES:
        print(f"usage: python -m common.testing {{{','.join(DOUBLES)}}} [service options]", file=sys.stderr)
        return 2
    return run_service(DOUBLES[argv[0]], argv[1:])


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
