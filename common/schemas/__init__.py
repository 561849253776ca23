"""Every message mobigrasp exchanges, and the one codec that turns them into bytes.

Importing this package registers all message types (``REGISTRY``, by ``mg.<Name>.v<N>``).
"""

from common.schemas.action import ActionStatus, CancelRequest, CancelResponse, GoalResponse
from common.schemas.arm import ArmCommand, JointSetpoint, JointState, JointTrajectory, TrajectoryPoint
from common.schemas.camera import CameraIntrinsics, FrameRef, RGBDFrame
from common.schemas.grasp import GraspAttempt, GraspFeedback, GraspGoal, GraspOutcome, GraspResult
from common.schemas.gripper import GripperCommand, GripperState
from common.schemas.health import Heartbeat, Probe, ServiceEvent
from common.schemas.message import REGISTRY, Message, Struct, message_type
from common.schemas.mobile_base import (
    LidarScan,
    LocalizeRequest,
    LocalizeResponse,
    MapRequest,
    NavigationFeedback,
    NavigationGoal,
    NavigationResult,
    OccupancyGridMap,
    Odometry,
    VelocityCommand,
)
from common.schemas.operator import AudioChunk, EStop, ObjectDescription, OperatorPrompt, VoiceIntent, VoiceTranscript
from common.schemas.safety import SafetyReleaseRequest, SafetyReleaseResponse, SafetyState
from common.schemas.sim import (
    GripperMotorCommand,
    GripperMotorState,
    SimClock,
    SimGroundTruth,
    SimObject,
    SimObjectMotion,
    SimProp,
    SimReset,
    SimResetDone,
)
from common.schemas.types import PixelBox, Pose2D, Pose3D
from common.schemas.vision import (
    HeightMap,
    PromptPoint,
    PromptStroke,
    SegmentationPrompt,
    SegmentationRequest,
    SegmentationResult,
    SegmentMask,
    TrackUpdate,
)

__all__ = [
    "REGISTRY", "Message", "Struct", "message_type",
    "ActionStatus", "CancelRequest", "CancelResponse", "GoalResponse",
    "ArmCommand", "JointSetpoint", "JointState", "JointTrajectory", "TrajectoryPoint",
    "CameraIntrinsics", "FrameRef", "RGBDFrame",
    "GraspAttempt", "GraspFeedback", "GraspGoal", "GraspOutcome", "GraspResult",
    "GripperCommand", "GripperState",
    "Heartbeat", "Probe", "ServiceEvent",
    "LidarScan", "LocalizeRequest", "LocalizeResponse", "MapRequest", "NavigationFeedback", "NavigationGoal",
    "NavigationResult", "OccupancyGridMap", "Odometry", "VelocityCommand",
    "AudioChunk", "EStop", "ObjectDescription", "OperatorPrompt", "VoiceIntent", "VoiceTranscript",
    "SafetyReleaseRequest", "SafetyReleaseResponse", "SafetyState",
    "GripperMotorCommand", "GripperMotorState", "SimClock", "SimGroundTruth", "SimObject", "SimObjectMotion", "SimProp", "SimReset", "SimResetDone",
    "PixelBox", "Pose2D", "Pose3D",
    "HeightMap", "PromptPoint", "PromptStroke", "SegmentationPrompt", "SegmentationRequest", "SegmentationResult",
    "SegmentMask", "TrackUpdate",
]
