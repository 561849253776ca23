"""The pre-execution check: a planned joint motion, sampled along the very ruckig trajectory that
will be streamed, run through the kinematic model before the arm moves.

At every sample (every ``stride`` control cycles, and the final pose):

* the joint positions are within the description's limits;
* every arm link, modelled as a capsule between consecutive DH frame origins with the link's
  radius, and the fingers (TCP to finger tips) stay ``clearance_m`` above the floor;
* they stay out of the base's body (chassis and tracks, links 2 onwards: links 0 and 1 sit on
  it) and out of every obstacle box given (a table, from the scene or from perception);
* non-adjacent links keep ``clearance_m`` between their capsules (self-collision).

A rejected plan raises ``PlanRejected`` saying which check failed, where along the motion
(seconds from the start) and by how much. ``plan_motion`` also measures the TCP's speed along the
motion and, in collaborative mode, lowers the speed scale until its peak is under the cap
(250 mm/s by default).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.errors import MobigraspError
from common.robot import ROBOT
from common.robot.kinematics import T_base_arm, T_flange_tcp, fk, link_frames
from services.motion.trajectory import JointStreamer, TrajectoryError

MIN_SPEED_SCALE = 0.02  # the collaborative cap lowers the speed scale no further


class PlanRejected(MobigraspError, ValueError):
    """A planned motion that would hit something or leave the joint range; the message says how."""


@dataclass(frozen=True)
class Box:
    """An axis-aligned box in the ``base_link`` frame."""

    name: str
    lo: tuple[float, float, float]
    hi: tuple[float, float, float]


def base_body() -> Box:
    b = ROBOT.base
    return Box("base", (-b.length_m / 2, -b.width_m / 2 - 0.02, 0.0), (b.length_m / 2, b.width_m / 2 + 0.02, b.height_m))


def _segment_distance(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> float:
    """Shortest distance between segments p0-p1 and q0-q1 (clamped closest points)."""
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a, e, f = d1 @ d1, d2 @ d2, d2 @ r
    if a < 1e-12 and e < 1e-12:
        return float(np.linalg.norm(r))
    if a < 1e-12:
        s, t = 0.0, np.clip(f / e, 0.0, 1.0)
    else:
        c = d1 @ r
        if e < 1e-12:
            s, t = np.clip(-c / a, 0.0, 1.0), 0.0
        else:
            b = d1 @ d2
            denom = a * e - b * b
            s = np.clip((b * f - c * e) / denom, 0.0, 1.0) if denom > 1e-12 else 0.0
            t = (b * s + f) / e
            if t < 0.0:
                s, t = np.clip(-c / a, 0.0, 1.0), 0.0
            elif t > 1.0:
                s, t = np.clip((b - c) / a, 0.0, 1.0), 1.0
    return float(np.linalg.norm((p0 + d1 * s) - (q0 + d2 * t)))


def _segment_box_distance(p0: np.ndarray, p1: np.ndarray, box: Box, samples: int = 12) -> float:
    """Distance from a segment to a box (sampled along the segment; 0 inside)."""
    lo, hi = np.array(box.lo), np.array(box.hi)
    pts = p0 + np.linspace(0.0, 1.0, samples)[:, None] * (p1 - p0)
    outside = np.maximum(np.maximum(lo - pts, pts - hi), 0.0)
    return float(np.linalg.norm(outside, axis=1).min())


def capsules(q) -> list[tuple[str, np.ndarray, np.ndarray, float]]:
    """(name, start, end, radius) of each arm link and of the fingers, ``base_link`` frame."""
    T0 = T_base_arm()
    frames = [T0] + [T0 @ T for T in link_frames(q)]
    out = []
    for i, joint in enumerate(ROBOT.joints):
        a, b = frames[i][:3, 3], frames[i + 1][:3, 3]
        if np.linalg.norm(b - a) > 1e-6:  # a joint with no offset to the next (the wrist) adds no link
            out.append((f"link{i}", a, b, joint.link_radius_m))
    tcp = frames[-1] @ T_flange_tcp()
    tips = tcp[:3, 3] + tcp[:3, 2] * ROBOT.gripper.finger_length_m / 2
    g = ROBOT.gripper
    out.append(("fingers", frames[-1][:3, 3], tips, max(g.finger_depth_m, g.finger_thickness_m) / 2))
    return out


def check_pose(q, obstacles: tuple[Box, ...] = (), clearance_m: float = 0.01, t_s: float = 0.0) -> None:
    """Raise ``PlanRejected`` if the arm at ``q`` breaks a limit or touches something."""
    q = np.asarray(q, dtype=float)
    for j, value in zip(ROBOT.joints, q):
        if not j.lower_rad - 1e-9 <= value <= j.upper_rad + 1e-9:
            raise PlanRejected(f"at t={t_s:.2f} s {j.name}={value:.3f} rad leaves its range [{j.lower_rad:.3f}, {j.upper_rad:.3f}]")
    caps = capsules(q)
    body = base_body()
    for name, a, b, r in caps:
        low = min(a[2], b[2]) - r
        if low < clearance_m:
            raise PlanRejected(f"at t={t_s:.2f} s {name} is {low * 1000:.0f} mm above the floor (needs {clearance_m * 1000:.0f} mm)")
        for box in ((body,) if name not in ("link0", "link1") else ()) + tuple(obstacles):
            gap = _segment_box_distance(a, b, box) - r
            if gap < clearance_m:
                raise PlanRejected(f"at t={t_s:.2f} s {name} comes within {gap * 1000:.0f} mm of the {box.name}")
    for i in range(len(caps)):
        for k in range(i + 2, len(caps)):
            (n1, a1, b1, r1), (n2, a2, b2, r2) = caps[i], caps[k]
            gap = _segment_distance(a1, b1, a2, b2) - r1 - r2
            if gap < clearance_m:
                raise PlanRejected(f"at t={t_s:.2f} s {n1} and {n2} come within {gap * 1000:.0f} mm of each other")


@dataclass(frozen=True)
class CheckedMotion:
    """A motion that passed: its duration, the speed scale to stream it at, the TCP's peak speed
    at that scale (nan where not measured), and the checked samples ``(t, q)`` (for a preview)."""

    duration_s: float
    speed_scale: float
    peak_tool_speed_m_s: float
    samples: tuple[tuple[float, tuple[float, ...]], ...]


def plan_motion(start, target, obstacles: tuple[Box, ...] = (), dt_s: float = 0.01, speed_scale: float = 1.0,
                stride: int = 5, clearance_m: float = 0.01, max_s: float = 30.0, tool_speed_cap_m_s: float | None = None) -> CheckedMotion:
    """Simulate the streamed motion from ``start`` to ``target`` and check it. With
    ``tool_speed_cap_m_s`` (collaborative mode; ``inf`` to measure only) the TCP's speed is
    measured every cycle, and the speed scale comes down until its peak along the motion is under
    the cap; without it ``peak_tool_speed_m_s`` is nan (no FK on the hot path of a plain check).
    Raises ``PlanRejected`` (also where ruckig finds no trajectory: a gaze's retarget that aborted
    a far pick's goal so, in the base's drive)."""
    check_pose(start, obstacles, clearance_m, 0.0)
    measure = tool_speed_cap_m_s is not None
    T0 = T_base_arm()
    while True:
        streamer = JointStreamer(dt_s, speed_scale)
        streamer.reset(start)
        streamer.set_target(target)
        samples: list[tuple[float, tuple[float, ...]]] = [(0.0, tuple(float(v) for v in start))]
        previous, peak = (_tcp(T0, start), 0.0) if measure else (None, math.nan)
        for i in range(1, int(max_s / dt_s) + 1):
            try:
                sp = streamer.step()
            except TrajectoryError as exc:  # ruckig found no trajectory: one this check cannot pass
                raise PlanRejected(f"no trajectory to the target: {exc}") from None
            if measure:
                tcp = _tcp(T0, sp.position)
                peak, previous = max(peak, float(np.linalg.norm(tcp - previous)) / dt_s), tcp
            if sp.finished or i % stride == 0:
                check_pose(sp.position, obstacles, clearance_m, i * dt_s)
                samples.append((i * dt_s, tuple(sp.position.tolist())))
            if sp.finished:
                break
        else:
            raise PlanRejected(f"the motion does not finish within {max_s} s")
        if tool_speed_cap_m_s is None or peak <= tool_speed_cap_m_s or speed_scale <= MIN_SPEED_SCALE:
            return CheckedMotion(i * dt_s, speed_scale, peak, tuple(samples))
        # the tool is about proportional to the joints; each try lowers the scale by 5 % or more
        speed_scale = max(MIN_SPEED_SCALE, speed_scale * 0.95 * tool_speed_cap_m_s / peak)


def _tcp(T0: np.ndarray, q) -> np.ndarray:
    return (T0 @ fk(q, "tcp"))[:3, 3]


def check_motion(start, target, obstacles: tuple[Box, ...] = (), dt_s: float = 0.01, speed_scale: float = 1.0,
                 stride: int = 5, clearance_m: float = 0.01, max_s: float = 30.0) -> float:
    """``plan_motion`` without a speed cap: the motion's duration (s), or ``PlanRejected``."""
    return plan_motion(start, target, obstacles, dt_s, speed_scale, stride, clearance_m, max_s).duration_s
