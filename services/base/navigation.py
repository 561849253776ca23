"""One navigation goal, ticked by the base's control loop: plan, drive, recover, align.

``pose`` goals plan on the costmap (the map plus the live scan), follow the path with regulated
pure pursuit and replan every ``replan_s``. ``approach`` goals stand off a tracked target: the
stand pose is computed from the target's latest position in the map (median of the newest fresh
views) at every tick, so the goal moves with the track; it lies on the line from the base to the
target, or, where the footprint has no room at its end (a table's side too near the target), on
the nearest line round the target where the footprint grown by the collision monitor's stop margin
has (a near goal's line from the base needs room for the bare footprint only); a far
approach's line (``reach_m``) has room at the reach the base must come to next too, and where no line
has room, the base goes where it stops nearest. Far from it the base plans there, close to it
(within ``direct_m``, where the footprint is free on it) it drives the straight line, slowly,
facing the target, so the wrist camera keeps it in view. A target the tracker reports lost stops the base until it is seen again (the
tracker searches wider meanwhile); not found within ``lost_wait_s`` of standing, the goal ends
``lost_target``.

No progress along the path (nor in a turn in place) for ``progress_timeout_s`` (blocked by the
collision monitor, or circling), no plan, or a command the controller finds would touch something starts a recovery:
stop, then back off (0.3 m), or turn in place, in turn, each followed by a fresh plan; after
``max_recoveries`` the goal ends ``blocked``. An approach held while it drives its last straight
line (within ``held_near_m``, 15 cm: the collision monitor holds it at a table's edge) ends ``blocked`` at
once, saying how far short: backing off and creeping up again ends where it stopped; so does one
within ``AT_STAND_M`` of its stand pose whose turn in place is held (the arm turns the rest). One held while
it turns in place on the way (its corners would sweep the table) backs off first, to turn. Nothing here touches the bus or the motors: ``tick`` returns the
command, and the collision monitor has the last word on it.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable

import numpy as np

from common.schemas import NavigationGoal
from services.base.controller import CollisionAheadError, PurePursuitParams, RegulatedPurePursuit
from services.base.frames import wrap
from services.base.path import Path
from services.base.planner import Costmap, PlanningError, plan_path

log = logging.getLogger("mobigrasp.base.navigation")

RECOVERIES = ("back off", "turn in place")
STAND_SLACK_M = 0.08
"""A line of approach has room if the footprint, grown by the collision monitor's stop margin
(``stand_padding_m``), is free of the costmap's obstacle cells at most this far back along it from
the stand pose: the cells (5 cm) make a stand a few centimetres from a table edge look blocked, and
the base creeps up as far as it can (the arm's tilted grasp makes up 12 cm); a table's side 20 cm
into the stand is what rules a line out. A near goal's (no ``reach_m``: the base by the table
already, a few centimetres to go) line from the base looks at the bare footprint: the margin would
send it round the table, a metre's drive, for the centimetres it keeps it back (a block pushed 2 cm
out of the tilted reach, whose base went 90 degrees round and spent its time). A line round the
target keeps the margin, near goal or far: one the bare footprint only just fits, off the base's
heading, is one it cannot turn onto without touching the table's edge (a black block behind a cup,
whose base, on such a line 10 degrees round, turned and was blocked where it stood)."""
SHORT_STEP_M = 0.02
SHORT_SCAN_M = 0.4
"""How far back along a line with no room its shortfall is looked for (``_short_of``), in steps of
``SHORT_STEP_M``: where no line has room, the one the base gets nearest on is taken."""
AT_STAND_M = 0.1
"""An approach this near its stand pose whose turn in place is held (its corners would sweep the
table) is as near as it gets: it ends ``blocked`` there, and the arm turns the rest."""
MAX_DETOUR_M = 2.0
"""A plan longer than the straight line the time budget was given for (round a table, to a line of
approach on its other side) adds its time (``time_per_m_s``) for up to this much more."""
STAND_STEP_RAD = math.radians(10.0)
"""The lines of approach tried round the target where the one from the base has no room."""


@dataclass(frozen=True)
class NavigationParams:
    max_linear_m_s: float = 0.5
    max_angular_rad_s: float = 1.0
    approach_speed_m_s: float = 0.2
    replan_s: float = 1.0
    direct_m: float = 0.6
    """Approach: this close to the stand pose, drive the straight line instead of a plan (where it is free), m."""
    held_near_m: float = 0.15
    """Approach: held on the straight line this near the stand pose, it ends ``blocked`` (no recoveries), m."""
    progress_m: float = 0.05
    progress_rad: float = 0.1
    """A turn in place (to face the path, or to the goal's heading) closing the angle left by this is progress too, rad."""
    progress_timeout_s: float = 6.0
    max_recoveries: int = 3
    backoff_m_s: float = 0.1
    backoff_s: float = 3.0
    """Backing off: 0.3 m, room for the base to turn where it stopped close to something."""
    settle_max_s: float = 2.0
    turn_rad_s: float = 0.6
    turn_s: float = 2.0
    track_stale_s: float = 3.0
    """Approach: no fresh view for this long while driving (still 0.3 m or more from the stand): ``lost_target``, s."""
    lost_wait_s: float = 4.0
    """Approach: the tracker reports the target lost: the base stands this long while it searches
    wider (a wide search of a dark object takes about a second a frame), then ``lost_target``, s."""
    time_budget_s: float = 40.0
    time_per_m_s: float = 8.0
    """A goal ends ``failed`` when it has taken ``time_budget_s`` plus this per metre of the
    straight line to it (or of a longer plan, by ``MAX_DETOUR_M`` at most): a goal never runs for
    ever, whatever its recoveries keep trying."""
    switch_m: float = 0.3
    """A new plan replaces a path still free only if it is this much shorter, m."""
    settle_s: float = 0.3
    """Arrived: the base must have stood still this long (the views after it are sharp), s."""
    stand_padding_m: float = 0.03
    """A stand has room if the footprint grown by this is free (the collision monitor's stop
    margin: nearer than that the base is stopped; a near goal's line from the base excepted, see
    ``STAND_SLACK_M``), m."""


@dataclass
class Tick:
    linear_m_s: float
    angular_rad_s: float
    phase: str  # planning | driving | recovering | aligning
    distance_remaining_m: float


class NavigationEnded(Exception):
    """Raised by ``tick`` when the goal is over: ``outcome`` and ``reason`` go into the result."""

    def __init__(self, outcome: str, reason: str = "") -> None:
        super().__init__(f"{outcome}: {reason}")
        self.outcome, self.reason = outcome, reason


class NavigationRun:
    """The state of one goal between ticks. ``target`` gives an approach goal's target in the map
    as ``(xy, age_s, lost)`` or None before the first view."""

    def __init__(self, goal: NavigationGoal, params: NavigationParams, target: Callable[[], tuple[np.ndarray, float, bool] | None] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.goal, self.p, self.target, self.clock = goal, params, target, clock
        speed = min(params.max_linear_m_s, goal.max_speed_m_s or math.inf)
        if goal.mode == "approach":
            speed = min(speed, params.approach_speed_m_s)
        self.controller = RegulatedPurePursuit(PurePursuitParams().replace(
            desired_linear_m_s=speed, max_linear_m_s=speed, max_angular_rad_s=params.max_angular_rad_s,
            goal_position_tolerance_m=goal.position_tolerance_m, goal_yaw_tolerance_rad=goal.yaw_tolerance_rad))
        self.path: Path | None = None
        self._planned_at = -math.inf
        self._planned_goal: np.ndarray | None = None
        self._best = math.inf
        self._best_at = clock()
        self._turn_best = math.inf
        """The least angle left of the present turn in place (``progress_rad``): a base turning slowly by a wall is not stuck."""
        self._status = "driving"
        """What the last command did (the controller's ``ControlStatus``): a held approach ends by it."""
        self.recoveries = 0
        self._recovery: tuple[str, float | None, float] | None = None  # (kind, until, stop waiting for stillness at)
        self._still_since: float | None = None
        self._last_view = clock()
        self.stand: np.ndarray | None = None
        self._started = clock()
        self._deadline: float | None = None
        self._budget_m = 0.0
        """The length the time budget was given for: the first straight line, then the longest plan (``_plan``)."""
        self._first_m = 0.0
        self._targets: deque[np.ndarray] = deque(maxlen=5)
        self._line: float | None = None
        """The line of approach chosen round the target where the one from the base had no room (``_free_heading``)."""
        self._line_at = -math.inf
        self._line_target: np.ndarray | None = None
        """When that line was chosen, and where the target was then (the search is not repeated every tick)."""
        self.target_lost = False
        """The tracker says it lost the target: the base stands until a fresh view (``track_stale_s`` at most)."""
        self._lost_at = -math.inf

    # ------------------------------------------------------------------------ the goal pose
    def goal_pose(self, pose: np.ndarray, costmap: Callable[[], Costmap] | None = None) -> np.ndarray:
        """Where the base should end, (x, y, yaw) in the map. An approach's stand pose is on the
        line from the base to the target, unless the base could not stand there (``costmap``:
        the side of a table too near the target); then on the nearest line round it where it can
        (``_free_heading``)."""
        g = self.goal
        if g.mode == "pose":
            return np.array([g.pose.x_m, g.pose.y_m, g.pose.yaw_rad])  # type: ignore[union-attr]
        seen = self.target() if self.target is not None else None
        now = self.clock()
        if seen is not None:
            xy, age_s, lost = seen
            if lost and not self.target_lost:
                self._lost_at = now
            self.target_lost = lost
            if lost:  # the base holds while the tracker searches wider; it ends only if that does not find it
                if now - self._lost_at > self.p.lost_wait_s:
                    raise NavigationEnded("lost_target", f"the tracker lost {g.track_id} and did not find it again "
                                                         f"in {now - self._lost_at:.1f} s with the base standing")
                return self.stand if self.stand is not None else np.asarray(pose, dtype=float)
            if age_s <= 0.0 and (not self._targets or not np.array_equal(xy, self._targets[-1])):
                self._targets.append(np.asarray(xy, dtype=float))
                self._last_view = now
        if not self._targets:
            if now - self._last_view > self.p.track_stale_s:
                raise NavigationEnded("lost_target", f"no fresh view of {g.track_id} for {self.p.track_stale_s:g} s")
            return np.asarray(pose, dtype=float)
        if now - self._last_view > self.p.track_stale_s and self.stand is not None and self._distance(pose, self.stand) > 0.3:
            raise NavigationEnded("lost_target", f"no fresh view of {g.track_id} for {now - self._last_view:.1f} s")
        target = np.median(np.array(self._targets), axis=0)
        # face the target (at the goal's bearing) from where the base is; stand standoff_m from it
        heading = math.atan2(target[1] - pose[1], target[0] - pose[0])
        if self.stand is not None and self._distance(pose, self.stand) < 0.15:
            heading = float(self.stand[2]) + g.standoff_bearing_rad  # close in: the line of approach stands
        elif costmap is not None:
            heading = self._free_heading(target, heading, costmap())
        stand = np.array(self._stand_at(target, heading))
        self.stand = stand
        return stand

    def _stand_at(self, target: np.ndarray, heading: float, standoff_m: float | None = None) -> tuple[float, float, float]:
        """The stand pose ``standoff_m`` (the goal's) short of ``target`` on the line ``heading``, at the goal's bearing to it."""
        g = self.goal
        d = g.standoff_m if standoff_m is None else standoff_m
        return (float(target[0] - d * math.cos(heading)), float(target[1] - d * math.sin(heading)),
                wrap(heading - g.standoff_bearing_rad))

    def _free_heading(self, target: np.ndarray, heading: float, costmap: Costmap) -> float:
        """The line of approach (the direction from the stand pose to the target): ``heading``
        (from where the base is) if the footprint has room on it (``_room``); else the line last
        chosen, if it still has; else the one with room nearest the line last chosen (or
        ``heading``, the first time), in steps of ``STAND_STEP_RAD`` either way: a line that the
        live scan closes moves to its neighbour, not to the far side of the target. Nowhere with
        room: the line the base would stop nearest on (``_short_of``). The full search runs at most
        once a ``replan_s`` while the target stays where it was."""
        if self._room(target, heading, costmap, bare=self.goal.reach_m is None) <= STAND_SLACK_M:
            self._line = None
            return heading
        now = self.clock()
        if self._line is not None and (now - self._line_at < self.p.replan_s and self._line_target is not None
                                       and self._distance(target, self._line_target) < 0.05
                                       or self._room(target, self._line, costmap) <= STAND_SLACK_M):
            return self._line
        steps = int(round(math.pi / STAND_STEP_RAD))
        centre = heading if self._line is None else self._line
        best, best_short = heading, self._room(target, heading, costmap)
        for k in range(1, steps + 1):
            for side in (1.0, -1.0) if k < steps else (1.0,):
                h = wrap(centre + side * k * STAND_STEP_RAD)
                short = self._room(target, h, costmap)
                if short < best_short:
                    best, best_short = h, short
                if short <= STAND_SLACK_M:
                    break
            if best_short <= STAND_SLACK_M:
                break
        if self._line is None or abs(wrap(best - self._line)) > 1e-6:
            log.info("approach %s: no room to stand on the line from the base: %.0f deg round the target instead (%s)",
                     self.goal.track_id, math.degrees(wrap(best - heading)),
                     "room" if best_short <= STAND_SLACK_M else
                     f"nowhere has room: {best_short:.2f} m short at best" if best_short < math.inf else "nowhere has room")
        self._line, self._line_at, self._line_target = best, now, np.array(target, dtype=float)
        return best

    def _room(self, target: np.ndarray, heading: float, costmap: Costmap, bare: bool = False) -> float:
        """How far short of its stand pose on the line ``heading`` the base would stop (``_short_of``)
        at the goal's standoff, for the footprint grown by the stop margin (bare: the footprint
        itself); where that has room and the goal comes from far (``reach_m``), the larger of that
        and how far short of the reach it must come to next."""
        padding = 0.0 if bare else self.p.stand_padding_m
        short = self._short_of(target, heading, self.goal.standoff_m, costmap, padding)
        reach = self.goal.reach_m
        if reach is not None and reach < self.goal.standoff_m and short <= STAND_SLACK_M:
            short = max(short, self._short_of(target, heading, reach, costmap, padding))
        return short

    def _short_of(self, target: np.ndarray, heading: float, standoff_m: float, costmap: Costmap, padding_m: float) -> float:
        """The least distance back along the line ``heading`` from the stand ``standoff_m`` off
        ``target`` at which the footprint grown by ``padding_m`` is free, in steps of
        ``SHORT_STEP_M`` up to ``SHORT_SCAN_M`` (beyond: infinite)."""
        x, y, yaw = self._stand_at(target, heading, standoff_m)
        c, s = math.cos(heading), math.sin(heading)
        for step in range(int(round(SHORT_SCAN_M / SHORT_STEP_M)) + 1):
            back = step * SHORT_STEP_M
            if not costmap.pose_collides(x - back * c, y - back * s, yaw, padding_m):
                return back
        return math.inf

    @staticmethod
    def _distance(pose, goal) -> float:
        return math.hypot(goal[0] - pose[0], goal[1] - pose[1])

    # ------------------------------------------------------------------------ the tick
    def tick(self, pose, velocity, costmap: Callable[[], Costmap], dt: float) -> Tick:
        """The command for now; raises ``NavigationEnded`` when the goal is over."""
        pose = np.asarray(pose, dtype=float)
        now = self.clock()
        goal = self.goal_pose(pose, costmap)
        remaining = self._distance(pose, goal)
        if self.goal.mode == "approach" and (not self._targets or self.target_lost):
            return Tick(0.0, 0.0, "planning", remaining if self._targets else 0.0)  # waiting for a (first) view of the target
        if self._deadline is None:  # from the first goal pose known
            self._deadline = now + self.p.time_budget_s + self.p.time_per_m_s * remaining
            self._budget_m = self._first_m = remaining
        elif now > self._deadline:
            raise NavigationEnded("failed", f"not there after {now - self._started:.0f} s ({remaining:.2f} m to go): "
                                            f"the time budget for this goal is spent")
        if self._recovery is not None:
            return self._recover(now, remaining, velocity)
        direct = self.goal.mode == "approach" and remaining < self.p.direct_m and self._line_free(pose, goal, costmap)
        if direct:
            if self.path is None or self._planned_goal is None or self._distance(goal, self._planned_goal) > 0.005 \
                    or abs(wrap(goal[2] - self._planned_goal[2])) > 0.01 or len(self.path) < 2:
                self._straight(pose, goal)
        elif self.path is None or now - self._planned_at > self.p.replan_s or self._distance(goal, self._planned_goal) > 0.05:
            try:
                self._plan(pose, goal, costmap())
            except PlanningError as exc:
                return self._start_recovery(now, remaining, f"no plan: {exc}")
        # progress is along the path: a detour (a new plan around something) is not a lack of it
        to_go = self.path.remaining_length_m(self.path.project(pose[0], pose[1])[1]) if self.path is not None else remaining
        if to_go < self._best - self.p.progress_m:
            self._best, self._best_at = to_go, now
        elif to_go > self._best + 2 * self.p.progress_m and now - self._planned_at < 1e-6:
            self._best, self._best_at = to_go, now  # a longer way round was just planned
        elif now - self._best_at > self.p.progress_timeout_s:
            near = direct and remaining < self.p.held_near_m
            if near and self._status == "driving":  # creeping up to the target, held: as near as it gets (a table's edge)
                raise NavigationEnded("blocked", f"stopped {remaining:.2f} m short of the stand pose, no progress for "
                                                 f"{self.p.progress_timeout_s:g} s on the straight line to it")
            if near and self._status in ("aligning", "rotating") and remaining < AT_STAND_M:  # there, its last turn held: the arm's yaw makes up the rest
                raise NavigationEnded("blocked", f"at the stand pose ({remaining:.2f} m), {abs(wrap(goal[2] - pose[2])):.2f} rad off its "
                                                 f"heading: the turn to it is held")
            return self._start_recovery(now, remaining, f"no progress for {self.p.progress_timeout_s:g} s")
        try:
            out = self.controller.compute(tuple(pose), tuple(velocity), self.path, None if direct else costmap(), dt)  # type: ignore[arg-type]
        except CollisionAheadError as exc:
            return self._start_recovery(now, remaining, str(exc))
        self._status = out.status
        if out.status in ("rotating", "aligning"):
            if self._turn_best == math.inf:
                self._turn_best = out.turn_left_rad
            elif out.turn_left_rad < self._turn_best - self.p.progress_rad:
                self._turn_best, self._best_at = out.turn_left_rad, now
        else:
            self._turn_best = math.inf
        if out.status == "arrived":
            v = abs(float(velocity[0])) + abs(float(velocity[1]))
            if v < 0.02:
                self._still_since = self._still_since if self._still_since is not None else now
                if now - self._still_since >= self.p.settle_s:
                    raise NavigationEnded("succeeded", f"within {remaining * 1000:.0f} mm and {abs(wrap(goal[2] - pose[2])):.3f} rad")
            return Tick(0.0, 0.0, "aligning", remaining)
        self._still_since = None
        phase = "aligning" if out.status in ("aligning", "rotating") and remaining < 0.2 else "driving"
        return Tick(out.linear_m_s, out.angular_rad_s, phase, remaining if self.path is None else max(remaining, 0.0))

    def _plan(self, pose, goal, costmap: Costmap) -> None:
        """A new plan, unless the path being followed is still free, still ends at the goal, and
        is not much longer (``switch_m``): two ways round an obstacle about as long as each other
        must not take turns, or the base turns back and forth in front of it."""
        path = plan_path(costmap, (pose[0], pose[1]), (goal[0], goal[1]), goal_yaw_rad=float(goal[2]),
                         goal_tolerance_m=0.3 if self.goal.mode == "approach" else 0.0)
        old = self.path
        if old is not None and self._planned_goal is not None and self._distance(goal, self._planned_goal) <= 0.05:
            _, s = old.project(pose[0], pose[1])
            ahead = old.points_xy_m[np.searchsorted(old.arc_length_m, s):]
            if len(ahead) and not costmap.lethal_at(ahead[:, 0], ahead[:, 1]).any() and old.remaining_length_m(s) <= path.length_m + self.p.switch_m:
                self._planned_at = self.clock()
                return
        self.path = path
        self._planned_at, self._planned_goal = self.clock(), goal.copy()
        longer = min(path.length_m, self._first_m + MAX_DETOUR_M) - self._budget_m
        if self._deadline is not None and longer > 0.0:  # the way round a table: its time, within MAX_DETOUR_M
            self._deadline += self.p.time_per_m_s * longer
            self._budget_m += longer

    def _line_free(self, pose, goal, costmap: Callable[[], Costmap]) -> bool:
        """Whether the footprint, facing along it, is free on the straight line from ``pose`` to
        ``goal`` (but its last ``STAND_SLACK_M``, where the stand meets the table's edge): a stand
        round a table's corner is planned to, not driven at through the corner."""
        length = self._distance(pose, goal) - STAND_SLACK_M
        if length <= 0.0:
            return True
        heading = math.atan2(goal[1] - pose[1], goal[0] - pose[0])
        grid = costmap()
        c, s = math.cos(heading), math.sin(heading)
        return not any(grid.pose_collides(pose[0] + d * c, pose[1] + d * s, heading) for d in np.arange(0.05, length + 1e-9, 0.05))

    def _straight(self, pose, goal) -> None:
        n = max(2, int(self._distance(pose, goal) / 0.05) + 1)
        points = np.linspace(pose[:2], goal[:2], n)
        if n == 2 and np.allclose(points[0], points[1]):
            points[1] = points[0] + 1e-3 * np.array([math.cos(goal[2]), math.sin(goal[2])])
        self.path = Path(points, goal_yaw_rad=float(goal[2]))
        self._planned_at, self._planned_goal = self.clock(), goal.copy()

    # ------------------------------------------------------------------------ recoveries
    def _start_recovery(self, now: float, remaining: float, why: str) -> Tick:
        """Stop (until still, at most ``settle_max_s``), then the next recovery in ``RECOVERIES``:
        back off (room to turn: a base 5 cm from a wall cannot), turn in place, back off again;
        each ends with a fresh plan. After ``max_recoveries`` the goal ends ``blocked``."""
        if self.recoveries >= self.p.max_recoveries:
            raise NavigationEnded("blocked", f"{why}; {self.recoveries} recoveries did not help")
        kind = RECOVERIES[self.recoveries % len(RECOVERIES)]
        self.recoveries += 1
        log.info("recovery %d (%s): %s", self.recoveries, kind, why)
        self.path = None
        self.controller.reset()
        self._recovery = (kind, None, now + self.p.settle_max_s)
        self._best, self._best_at = math.inf, math.inf
        return Tick(0.0, 0.0, "recovering", remaining)

    def _recover(self, now: float, remaining: float, velocity) -> Tick:
        kind, until, settle_until = self._recovery  # type: ignore[misc]
        if until is None:  # first, stand still: braking from speed takes a while
            if abs(float(velocity[0])) > 0.02 and now < settle_until:
                return Tick(0.0, 0.0, "recovering", remaining)
            until = now + {"back off": self.p.backoff_s, "turn in place": self.p.turn_s}[kind]
            self._recovery = (kind, until, settle_until)
        if now >= until:
            self._recovery = None
            self.controller.reset()
            self._best, self._best_at = math.inf, now
            return Tick(0.0, 0.0, "recovering", remaining)
        if kind == "back off":
            return Tick(-self.p.backoff_m_s, 0.0, "recovering", remaining)
        return Tick(0.0, self.p.turn_rad_s, "recovering", remaining)
