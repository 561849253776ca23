"""Every key expression of mobigrasp, declared once, with the message it carries.

Keys read ``mg/<robot>/<area>/...``. Nobody writes a key as a string literal elsewhere: services
build keys from these declarations (``CAMERA_RGBD.key(robot, camera="wrist")``), tools list them
(``mobigrasp keys``), and docs/architecture.md is checked against them.
"""

from __future__ import annotations

import re
import string
from dataclasses import dataclass
from typing import Generic, Literal, TypeVar

from common.errors import MobigraspError
from common.schemas import (
    ActionStatus,
    ArmCommand,
    AudioChunk,
    CancelRequest,
    CancelResponse,
    EStop,
    GoalResponse,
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
    SimObjectMotion,
    SimProp,
    SimReset,
    SimResetDone,
    TrackUpdate,
    VelocityCommand,
    VoiceTranscript,
)

M = TypeVar("M", bound=Message)
Req = TypeVar("Req", bound=Message)
Resp = TypeVar("Resp", bound=Message)
G = TypeVar("G", bound=Message)
F = TypeVar("F", bound=Message)
R = TypeVar("R", bound=Message)

ROOT = "mg"
_PART = re.compile(r"^[A-Za-z0-9_.:@-]{1,64}$")
Policy = Literal["latest", "fifo"]


class InvalidKeyError(MobigraspError, ValueError):
    """A key part (robot name, id) is not usable in a key expression."""


def check_part(name: str, value: str) -> str:
    """Reject key parts that would change the key's meaning (``/``, ``*``, ``$``, ``?``, ``#``)."""
    if not isinstance(value, str) or not _PART.match(value):
        raise InvalidKeyError(f"{name}={value!r} is not a valid key part (letters, digits, _ . : @ -)")
    return value


def _fields(pattern: str) -> tuple[str, ...]:
    return tuple(f for _, f, _, _ in string.Formatter().parse(pattern) if f)


@dataclass(frozen=True)
class _Key:
    pattern: str
    description: str

    @property
    def parts(self) -> tuple[str, ...]:
        return _fields(self.pattern)

    def key(self, robot: str, **parts: str) -> str:
        """The concrete key for ``robot``; every ``{part}`` of the pattern must be given."""
        values = {"robot": check_part("robot", robot)}
        for name in self.parts:
            if name == "robot":
                continue
            if name not in parts:
                raise InvalidKeyError(f"key {self.pattern} needs {name}=")
            values[name] = check_part(name, parts[name])
        extra = set(parts) - set(self.parts)
        if extra:
            raise InvalidKeyError(f"key {self.pattern} has no part {sorted(extra)}")
        return self.pattern.format(**values)

    def wildcard(self, robot: str = "*", **parts: str) -> str:
        """A key expression matching every instance: missing parts become ``*``."""
        values = {name: parts.get(name, "*") for name in self.parts}
        values["robot"] = robot
        return self.pattern.format(**values)


@dataclass(frozen=True)
class Topic(_Key, Generic[M]):
    """A pub/sub key. ``policy`` is the default for subscribers: ``latest`` keeps only the newest
    sample (streams, setpoints), ``fifo`` a bounded queue of ``depth`` (commands, events).
    ``reliable_block`` makes publishers wait rather than drop under congestion (commands)."""

    message: type[M] = Message  # type: ignore[assignment]
    policy: Policy = "latest"
    depth: int = 16
    reliable_block: bool = False
    express: bool = False
    priority: Literal["realtime", "interactive", "data", "background"] = "data"


@dataclass(frozen=True)
class Query(_Key, Generic[Req, Resp]):
    """A queryable key: ``request`` in, ``response`` out, within ``timeout_s`` by default."""

    request: type[Req] = Message  # type: ignore[assignment]
    response: type[Resp] = Message  # type: ignore[assignment]
    timeout_s: float = 2.0


@dataclass(frozen=True)
class Action(_Key, Generic[G, F, R]):
    """A long-running action under ``pattern``: goals are queries on ``.../goal/<id>``, feedback,
    status and result are published on ``.../{feedback,status,result}/<id>``, cancel is a query on
    ``.../cancel/<id>``."""

    goal: type[G] = Message  # type: ignore[assignment]
    feedback: type[F] = Message  # type: ignore[assignment]
    result: type[R] = Message  # type: ignore[assignment]

    @property
    def goal_query(self) -> Query:
        return Query(f"{self.pattern}/goal/{{goal_id}}", f"{self.description}: send a goal", self.goal, GoalResponse)

    @property
    def cancel_query(self) -> Query:
        return Query(f"{self.pattern}/cancel/{{goal_id}}", f"{self.description}: cancel a goal", CancelRequest, CancelResponse)

    @property
    def feedback_topic(self) -> Topic:
        return Topic(f"{self.pattern}/feedback/{{goal_id}}", f"{self.description}: feedback", self.feedback, policy="fifo", depth=64)

    @property
    def status_topic(self) -> Topic:
        return Topic(f"{self.pattern}/status/{{goal_id}}", f"{self.description}: status", ActionStatus, policy="fifo", depth=64, reliable_block=True)

    @property
    def result_topic(self) -> Topic:
        return Topic(f"{self.pattern}/result/{{goal_id}}", f"{self.description}: result", self.result, policy="fifo", depth=4, reliable_block=True)


@dataclass(frozen=True)
class Liveliness(_Key):
    """A liveliness token key: present while the process that declared it is alive."""


# ------------------------------------------------------------------------------------- vision
CAMERA_RGBD = Topic(f"{ROOT}/{{robot}}/vision/camera/{{camera}}/rgbd", "RGB-D frames, depth aligned to color", RGBDFrame, priority="interactive")
SEGMENT = Query(f"{ROOT}/{{robot}}/vision/segment", "promptable segmentation (may run on the GPU box)", SegmentationRequest, SegmentationResult, timeout_s=10.0)
TRACK = Topic(f"{ROOT}/{{robot}}/vision/track", "the tracked target, once per frame", TrackUpdate, priority="interactive")

# ------------------------------------------------------------------------------------- arm / motion
JOINT_STATE = Topic(f"{ROOT}/{{robot}}/arm/joint_state", "measured arm joint state", JointState, priority="realtime", express=True)
ARM_APPLIED = Topic(f"{ROOT}/{{robot}}/arm/applied", "setpoint the arm driver applied, after clamping", JointSetpoint, priority="realtime")
ARM_TRAJECTORY = Topic(f"{ROOT}/{{robot}}/motion/trajectory", "planned trajectory, for preview and checking", JointTrajectory)
ARM_COMMAND = Topic(f"{ROOT}/{{robot}}/motion/command", "halt / hold / move commands to the motion service", ArmCommand, policy="fifo", reliable_block=True, priority="interactive")
GRASP = Action(f"{ROOT}/{{robot}}/motion/grasp", "the grasp action", GraspGoal, GraspFeedback, GraspResult)

# ------------------------------------------------------------------------------------- base
ODOMETRY = Topic(f"{ROOT}/{{robot}}/base/odom", "base pose and velocity", Odometry, priority="realtime")
LIDAR_SCAN = Topic(f"{ROOT}/{{robot}}/base/scan", "planar lidar scans", LidarScan, priority="interactive")
CMD_VEL = Topic(f"{ROOT}/{{robot}}/base/cmd_vel", "velocity commands (stopped by the driver's watchdog)", VelocityCommand, priority="realtime", express=True)
BASE_POSE = Topic(f"{ROOT}/{{robot}}/base/pose", "the base pose in the map (SLAM or localization on a saved map), per scan", Odometry, priority="realtime")
BASE_MAP = Query(f"{ROOT}/{{robot}}/base/map", "the occupancy map and the path driven", MapRequest, OccupancyGridMap, timeout_s=5.0)
BASE_LOCALIZE = Query(f"{ROOT}/{{robot}}/base/localize", "set the base's pose in the map, or restart mapping there", LocalizeRequest, LocalizeResponse)
NAVIGATE = Action(f"{ROOT}/{{robot}}/base/navigate", "navigate to a pose / approach a target", NavigationGoal, NavigationFeedback, NavigationResult)

# ------------------------------------------------------------------------------------- gripper
GRIPPER_COMMAND = Topic(f"{ROOT}/{{robot}}/gripper/command", "gripper commands", GripperCommand, policy="fifo", reliable_block=True, priority="interactive")
GRIPPER_STATE = Topic(f"{ROOT}/{{robot}}/gripper/state", "gripper state at >= 100 Hz", GripperState, priority="realtime")

# ------------------------------------------------------------------------------------- operator
VOICE_AUDIO = Topic(f"{ROOT}/{{robot}}/voice/audio/{{stream}}", "audio to the voice service (console push-to-talk, remote microphones)", AudioChunk, policy="fifo", depth=128, priority="interactive")
VOICE_TRANSCRIPT = Topic(f"{ROOT}/{{robot}}/voice/transcript", "speech recognized by the voice service", VoiceTranscript, policy="fifo")
OPERATOR_PROMPT = Topic(f"{ROOT}/{{robot}}/operator/prompt", "operator requests (console, voice)", OperatorPrompt, policy="fifo", reliable_block=True, priority="interactive")
ESTOP = Topic(f"{ROOT}/{{robot}}/safety/estop", "engage the e-stop (anyone; the safety service latches it)", EStop, policy="fifo", reliable_block=True, express=True, priority="realtime")
SAFETY_STATE = Topic(f"{ROOT}/{{robot}}/safety/state", "the latched e-stop state (on change and >= 10 Hz; none fresh = stopped)", SafetyState, express=True, priority="realtime")
SAFETY_RELEASE = Query(f"{ROOT}/{{robot}}/safety/release", "release the e-stop latch (refused while anything moves)", SafetyReleaseRequest, SafetyReleaseResponse)

# ------------------------------------------------------------------------------------- health
HEARTBEAT = Topic(f"{ROOT}/{{robot}}/health/{{service}}/{{instance}}", "heartbeat of each service process", Heartbeat, policy="fifo", depth=256, priority="background")
SUPERVISOR_EVENTS = Topic(f"{ROOT}/{{robot}}/supervisor/events", "child process started / crashed / restarted", ServiceEvent, policy="fifo", depth=256, reliable_block=True, priority="background")
# ------------------------------------------------------------------------------------- the twin
# Device-level keys between the twin and the services' sim drivers (a real robot has no such keys),
# the twin's clock, and ground truth (tests and benchmarks only: no service reads it).
SIM_CLOCK = Topic(f"{ROOT}/{{robot}}/sim/clock", "the twin's time (services' clock in sim deployments)", SimClock, priority="realtime")
SIM_CAMERA = Topic(f"{ROOT}/{{robot}}/sim/camera/{{camera}}/rgbd", "simulated D415 frames (to the vision sim driver)", RGBDFrame, priority="interactive")
SIM_LIDAR = Topic(f"{ROOT}/{{robot}}/sim/lidar", "simulated UTM-30LX scans (to the base sim driver)", LidarScan, priority="interactive")
SIM_ARM_STATE = Topic(f"{ROOT}/{{robot}}/sim/arm/state", "simulated arm servos' measured state", JointState, priority="realtime")
SIM_ARM_COMMAND = Topic(f"{ROOT}/{{robot}}/sim/arm/command", "position setpoints to the simulated servos", JointSetpoint, priority="realtime", express=True)
SIM_BASE_ODOM = Topic(f"{ROOT}/{{robot}}/sim/base/odom", "simulated wheel odometry (drifts)", Odometry, priority="realtime")
SIM_BASE_COMMAND = Topic(f"{ROOT}/{{robot}}/sim/base/command", "velocity commands to the simulated tracks", VelocityCommand, priority="realtime", express=True)
SIM_GRIPPER_STATE = Topic(f"{ROOT}/{{robot}}/sim/gripper/state", "simulated gripper motor: width, current", GripperMotorState, priority="realtime")
SIM_GRIPPER_COMMAND = Topic(f"{ROOT}/{{robot}}/sim/gripper/command", "commands to the simulated gripper motor", GripperMotorCommand, priority="realtime", express=True)
SIM_TRUTH = Topic(f"{ROOT}/{{robot}}/sim/truth", "ground truth: object poses, crushed flags (tests only)", SimGroundTruth, priority="background")
SIM_PROP = Query(f"{ROOT}/{{robot}}/sim/prop", "put the twin's crate in the robot's way, or take it away (tests only)", SimProp, SimProp)
SIM_OBJECT_MOTION = Query(f"{ROOT}/{{robot}}/sim/object_motion", "push an object of the twin, or turn or carry it (tests and benchmarks only)",
                          SimObjectMotion, SimObjectMotion)
SIM_RESET = Query(f"{ROOT}/{{robot}}/sim/reset", "rebuild the twin's world from a seed", SimReset, SimResetDone, timeout_s=30.0)

PROBE_PING = Topic(f"{ROOT}/{{robot}}/diag/{{service}}/ping", "round-trip probe to a service (diagnostics, tests, bench)", Probe, policy="fifo", depth=64)
PROBE_PONG = Topic(f"{ROOT}/{{robot}}/diag/{{service}}/pong", "a service's answer to a probe", Probe, policy="fifo", depth=64)
PROBE_QUERY = Query(f"{ROOT}/{{robot}}/diag/{{service}}/echo", "probe a service by query", Probe, Probe)
ALIVE = Liveliness(f"{ROOT}/{{robot}}/alive/{{service}}/{{instance}}", "liveliness token of each service process")



def all_keys() -> list[_Key]:
    """Every declaration above, for tools and docs."""
    return [v for v in globals().values() if isinstance(v, _Key)]


def topic_for_key(key: str) -> Topic | None:
    """The topic whose wildcard matches a concrete ``key`` (used by ``echo``/``hz``)."""
    for decl in all_keys():
        if isinstance(decl, Topic) and _matches(decl.wildcard(), key):
            return decl
    return None


def _matches(wildcard: str, key: str) -> bool:
    a, b = wildcard.split("/"), key.split("/")
    return len(a) == len(b) and all(x == "*" or x == y for x, y in zip(a, b))
