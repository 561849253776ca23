"""The grasp's track filter on synthetic track updates: what counts as a fresh view, the jump gate,
lost and found, and the estimate from the most confident of the newest views."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.robot.kinematics import T_base_arm
from common.schemas import FrameRef, TrackUpdate
from services.motion.track_filter import TrackFilter

MARGIN_M = 0.02


def update(x: float = 0.3, y: float = 0.0, z: float = -0.1, *, track: str = "t", confidence: float = 0.9, age_ms: float = 0.0,
           lost: bool = False, extent=(0.06, 0.04, 0.05), top: float | None = None, support: float | None = None, seq: int = 1) -> TrackUpdate:
    return TrackUpdate(stamp_ns=seq, track_id=track, frame_ref=FrameRef(sequence=seq, stamp_ns=seq), point_base_m=(x, y, z), extent_m=extent,
                       major_axis_base=(1.0, 0.0, 0.0), top_z_m=top, support_z_m=support, confidence=confidence, age_ms=age_ms, lost=lost)


def tcp_x_in_arm(geometry) -> float:
    """The grasp point back in the arm's frame (the filter's inputs are there; the grasp is in base_link)."""
    return float((np.linalg.inv(T_base_arm()) @ np.append(geometry.grasp_m, 1.0))[0])


@pytest.fixture
def track() -> TrackFilter:
    return TrackFilter("t", min_confidence=0.5, max_jump_m=0.05)


def test_only_fresh_confident_views_of_this_track_count(track):
    assert not track.offer(update(track="other"), 1.0)
    assert not track.offer(update(age_ms=40.0), 1.0)  # a miss: the last estimate, aged
    assert not track.offer(update(confidence=0.3), 1.0)
    assert not track.offer(update().model_copy(update={"point_base_m": None}), 1.0)
    assert track.accepted == 0 and track.fresh_at == -math.inf
    assert track.offer(update(), 2.5)
    assert track.accepted == 1 and track.fresh_at == 2.5


def test_a_jump_is_set_aside_twice_and_taken_the_third_time(track):
    assert track.offer(update(x=0.30), 1.0)
    assert not track.offer(update(x=0.40), 1.1)
    assert not track.offer(update(x=0.40), 1.2)
    assert track.offer(update(x=0.40), 1.3)  # three in a row: the object moved
    assert track.updates[-1].point_base_m[0] == pytest.approx(0.40)
    assert not track.offer(update(x=0.50), 1.4)  # a new jump counts from one again
    assert track.offer(update(x=0.41), 1.5)  # a view near the last accepted resets the count
    assert not track.offer(update(x=0.60), 1.6) and not track.offer(update(x=0.60), 1.7)


def test_lost_until_the_next_fresh_view(track):
    track.offer(update(), 1.0)
    track.offer(update(lost=True), 1.1)
    assert track.lost == "the tracker lost t"
    track.offer(update(age_ms=30.0), 1.2)
    assert track.lost  # an aged repeat does not find it again
    track.offer(update(), 1.3)
    assert track.lost == ""


def test_where_to_look_is_the_newest_estimate_fresh_or_carried(track):
    assert track.latest is None
    track.offer(update(x=0.30), 1.0)
    track.offer(update(x=0.35, age_ms=200.0, confidence=0.2), 1.1)  # a miss, carried by the base's odometry
    assert track.latest is not None and track.latest.point_base_m[0] == pytest.approx(0.35)
    assert track.updates[-1].point_base_m[0] == pytest.approx(0.30)  # not a view: the estimate is the fresh ones'
    track.offer(update(x=0.9, track="other"), 1.2)
    assert track.latest.point_base_m[0] == pytest.approx(0.35)


def test_the_estimate_is_the_median_of_the_most_confident_newest_views(track):
    with pytest.raises(ValueError, match="no fresh view of track t"):
        track.estimate(MARGIN_M)
    xs = [0.300, 0.302, 0.301, 0.330, 0.299, 0.303]
    confidences = [0.9, 0.9, 0.9, 0.6, 0.9, 0.9]  # the outlier is the doubtful view
    for i, (x, c) in enumerate(zip(xs, confidences)):
        assert track.offer(update(x=x, confidence=c, seq=i), float(i))
    three = track.estimate(MARGIN_M, last=3)  # the 3 most confident of the newest 9: all but the outlier ranked above it
    assert tcp_x_in_arm(three) == pytest.approx(float(np.median([0.301, 0.299, 0.303])), abs=1e-6)
    one = track.estimate(MARGIN_M)  # the best of the newest 3 (newer first among equal confidence)
    assert tcp_x_in_arm(one) == pytest.approx(0.303, abs=1e-6)
    assert one.open_width_m == pytest.approx(max(0.04 + MARGIN_M, 0.05))


def test_the_support_is_a_low_percentile_of_the_surfaces_seen(track):
    for i, support in enumerate([-0.15, -0.15, -0.15, -0.15, -0.11]):  # the last view's ring lay on the object itself
        track.offer(update(top=-0.10, support=support, seq=i), float(i))
    geometry = track.estimate(MARGIN_M)
    table = float((T_base_arm() @ np.array([0.3, 0.0, -0.15, 1.0]))[2])
    assert geometry.bottom_z_m == pytest.approx(table, abs=1e-6)


def test_the_width_and_the_finger_room_are_not_what_one_close_view_says():
    """Close up, a view may show part of the object's width, or miss the neighbour beside it:
    the grasp's width is at least most views' (80th percentile), the room a low percentile."""
    partial = TrackFilter("t", min_confidence=0.5, max_jump_m=0.05)
    for i in range(5):
        partial.offer(update(extent=(0.06, 0.04, 0.05), seq=i), float(i))
    partial.offer(update(extent=(0.06, 0.02, 0.05), seq=5), 5.0)  # close up: part of its width
    assert partial.estimate(MARGIN_M).open_width_m == pytest.approx(0.04 + MARGIN_M)  # not the close view's 2 cm + margin
    neighbour = TrackFilter("t", min_confidence=0.5, max_jump_m=0.05)
    for i in range(6):  # a neighbour 3.5 cm from the centre across the narrow side, missed by the last two views
        neighbour.offer(update(extent=(0.06, 0.04, 0.05), seq=i).model_copy(update={"clear_m": (0.035 if i < 4 else 0.06, 0.06)}), float(i))
    geometry = neighbour.estimate(MARGIN_M)
    assert math.cos(geometry.closing_yaw_rad) == pytest.approx(1.0, abs=1e-6) or math.cos(geometry.closing_yaw_rad) == pytest.approx(-1.0, abs=1e-6)
    assert geometry.fingers == "across the long side"  # the fingers close along x: off the neighbour beside it in y


def test_a_room_cut_by_the_image_edge_gives_way_to_a_view_that_showed_more():
    """Views whose room along an axis ended at the image's edge (``clear_by_view``: at least that
    much room) do not take from what the views that saw beside the object found; where every
    view's ended at the edge, the room is theirs (nothing more is known)."""
    from services.motion.track_filter import finger_room

    def room(clear, by_view, seq):
        return update(seq=seq).model_copy(update={"clear_m": clear, "clear_by_view": by_view})

    far = [room((0.05, 0.06), (False, False), i) for i in range(3)]  # the look pose: the table beside it in view
    near = [room((0.025, 0.06), (True, False), i) for i in range(3, 10)]  # close up: the view ends 25 mm out across it
    assert finger_room(far + near) == pytest.approx((0.05, 0.06))
    assert finger_room(near) == pytest.approx((0.025, 0.06))
    seen_near = [room((0.03, 0.06), (False, False), 10)]  # a neighbour seen 30 mm out: that counts
    assert finger_room(far + near + seen_near)[0] == pytest.approx(float(np.percentile([0.05] * 3 + [0.03], 20)))
    assert finger_room([update(seq=0)]) is None
    old = update(seq=0).model_copy(update={"clear_m": (0.04, 0.05)})  # no clear_by_view (from before it was sent): seen
    assert finger_room([old, *near]) == pytest.approx((0.04, 0.06))


def test_clear_forgets_the_views_before_a_drive(track):
    track.offer(update(x=0.30), 1.0)
    track.clear()
    assert not track.updates
    assert track.offer(update(x=0.60), 2.0)  # from a new base pose: no jump against the old frame


def test_a_lost_click_is_looked_for_where_the_track_last_placed_the_target():
    """After a miss whose track does not come back, a click, box or drawing is segmented again as
    a click at the track's newest estimate (carried by odometry while unseen), projected into the
    wrist camera as the arm stands: the pixel that looks at that point, None off the image."""
    from types import SimpleNamespace

    from common.robot import ROBOT
    from common.robot.description import LOOK_NEAR_RAD
    from common.robot.kinematics import fk
    from services.motion.grasp import GraspRun

    q = np.array(LOOK_NEAR_RAD)
    T = fk(q, "camera")
    point = T[:3, :3] @ np.array([0.03, -0.02, 0.35]) + T[:3, 3]  # 35 cm in front of the camera, off its axis
    track = TrackFilter("t", 0.5, 0.05)
    run = SimpleNamespace(track=track, arm=SimpleNamespace(current_q=lambda: q))
    assert GraspRun.click_at_estimate(run) is None  # nothing seen yet
    track.offer(update(*point), 0.0)
    click = GraspRun.click_at_estimate(run)
    assert click is not None and len(click.points) == 1 and click.points[0].positive
    k = ROBOT.camera.intrinsics()
    u, v = click.points[0].x_px, click.points[0].y_px
    assert (u - k.cx_px) / k.fx_px * 0.35 == pytest.approx(0.03) and (v - k.cy_px) / k.fy_px * 0.35 == pytest.approx(-0.02)
    behind = T[:3, :3] @ np.array([0.0, 0.0, -0.2]) + T[:3, 3]
    aside = T[:3, :3] @ np.array([0.5, 0.0, 0.3]) + T[:3, 3]  # far off the image's side
    for elsewhere in (behind, aside):
        track.offer(update(*elsewhere, age_ms=40.0), 1.0)  # a miss still moves the estimate
        assert GraspRun.click_at_estimate(run) is None


def test_the_surroundings_are_the_highest_any_view_used_saw():
    """Two views' height maps, offset by half a cell-row's worth: the estimate's map is on the
    newest one's grid, with a neighbour one view missed, and unseen only where neither saw."""
    from common.schemas import HeightMap
    from common.schemas.types import HEIGHT_UNSEEN
    from services.motion.track_filter import merged

    a = np.full((4, 4), 10, dtype=np.int16)
    a[0, 0] = 90  # a neighbour only the first view saw
    a[3, :] = HEIGHT_UNSEEN
    b = np.full((4, 4), 12, dtype=np.int16)
    b[3, 3] = HEIGHT_UNSEEN
    first = HeightMap(origin_m=(0.0, 0.0), cell_m=0.01, heights_mm=a)
    newest = HeightMap(origin_m=(0.0, 0.0), cell_m=0.01, heights_mm=b)
    both = merged([first, newest])
    assert both.origin_m == newest.origin_m and both.heights_mm[0, 0] == 90 and both.heights_mm[1, 1] == 12
    assert both.heights_mm[3, 3] == HEIGHT_UNSEEN and both.heights_mm[3, 0] == 12
    shifted = HeightMap(origin_m=(0.01, 0.0), cell_m=0.01, heights_mm=b)  # one cell over: the neighbour falls off its grid
    assert merged([first, shifted]).heights_mm[0, 0] == 12
    # in the estimate: a neighbour 35 mm over the object's top under the palm either way, seen by the older view only
    def around(tall: bool) -> HeightMap:
        heights = np.full((28, 28), -125, dtype=np.int16)  # the support, arm frame mm
        if tall:
            heights[10:18, 18:24] = -40  # x 0.32-0.35, y -0.02-0.02
        return HeightMap(origin_m=(0.23, -0.07), cell_m=0.005, heights_mm=heights)

    track = TrackFilter("t", 0.5, 0.05)
    for seq, tall in ((1, True), (2, False)):
        track.offer(update(seq=seq, top=-0.075).model_copy(update={"surroundings": around(tall)}), float(seq))
    newest_only, both_views = track.estimate(MARGIN_M, last=1), track.estimate(MARGIN_M, last=2)
    assert "palm" not in newest_only.fingers and "the palm may meet something" in both_views.fingers, both_views.fingers


async def test_what_is_found_where_the_target_was_last_seen_must_be_near_it():
    """The click at the last estimate finds something: it is taken as the target again only
    within ``REFIND_M`` of that estimate; a neighbour farther off (the target fell or was pushed
    away) or a find without depth is not, so the grasp never goes on to another object."""
    from types import SimpleNamespace

    from common.robot.description import LOOK_NEAR_RAD
    from common.robot.kinematics import fk
    from services.motion.grasp import REFIND_M, GraspRun

    q = np.array(LOOK_NEAR_RAD)
    T = fk(q, "camera")
    point = T[:3, :3] @ np.array([0.0, 0.0, 0.35]) + T[:3, 3]
    track = TrackFilter("t", 0.5, 0.05)
    track.offer(update(*point), 0.0)
    confirmed: list = []

    async def run_with(found) -> bool:
        async def segment(prompt, where=False):
            assert where and len(prompt.points) == 1
            return ("ref", found)

        async def nothing(*args, **kwargs):
            return None

        async def confirm(ref, prompt):
            confirmed.append(ref)

        run = SimpleNamespace(track=track, arm=SimpleNamespace(current_q=lambda: q), _segment=segment, feedback=nothing, wait=nothing,
                              confirm=confirm, ctx=SimpleNamespace(goal_id="g"), s=SimpleNamespace(settle_updates=3, locate_timeout_s=1.0))
        run.click_at_estimate = lambda: GraspRun.click_at_estimate(run)
        return await GraspRun.click_where_last_seen(run)

    assert await run_with(point + (0.0, REFIND_M * 0.5, 0.0)) and confirmed == ["ref"]
    assert not await run_with(point + (0.07, 0.0, 0.0))  # the neighbour beside it
    assert not await run_with(np.full(3, np.nan))  # no depth there to tell
    assert confirmed == ["ref"]


def test_the_speed_of_a_pushed_target_from_its_newest_views(track):
    """A target pushed at 3 cm/s along y, seen at 30 frames a second with 2 mm of jitter: the
    speed over the newest 0.6 s is 3 cm/s; at rest (the same jitter) under the 1 cm/s that
    counts as moving; from too few views, or views spanning too little time, none."""
    from services.motion.grasp import MOVING_M_S, STILL_WINDOW_S

    rng = np.random.default_rng(0)
    assert track.speed_m_s(STILL_WINDOW_S) is None
    frame_ns = 33_333_333
    for i in range(30):  # a second of the push
        jitter = rng.normal(0.0, 0.002, 2)
        view = update(0.3 + jitter[0], 0.03 * i * frame_ns / 1e9 + jitter[1], seq=1 + i * frame_ns)
        assert track.offer(view, i / 30)
    assert track.speed_m_s(STILL_WINDOW_S) == pytest.approx(0.03, abs=0.006)
    for i in range(30, 60):  # then at rest where the push left it
        jitter = rng.normal(0.0, 0.002, 2)
        track.offer(update(0.3 + jitter[0], 0.03 + jitter[1], seq=1 + i * frame_ns), i / 30)
    speed = track.speed_m_s(STILL_WINDOW_S)
    assert speed is not None and speed < MOVING_M_S
    few = TrackFilter("t", min_confidence=0.5, max_jump_m=0.05)
    for i in range(5):  # five views 10 ms apart: too short a time to tell
        few.offer(update(0.3, 0.01 * i, seq=1 + i * 10_000_000), i / 100)
    assert few.speed_m_s(STILL_WINDOW_S) is None


async def test_only_views_taken_at_the_pregrasp_pose_say_the_target_moves(track):
    """Views drifting 3 cm/s on the way in (the camera closing in sees more of the object's side)
    whose newest is older than ``UNSEEN_MOVING_S`` on arriving (the camera too close to see it
    now): the views so far are final, nothing is waited for. The same views fresh: the target is
    waited for to come to rest, and the operator is told."""
    import time
    from types import SimpleNamespace

    from services.motion.grasp import UNSEEN_MOVING_S, GraspRun

    frame_ns = 33_333_333
    arrived = time.monotonic()
    for i in range(30):
        track.offer(update(0.3, 0.03 * i / 30, seq=1 + i * frame_ns), arrived - 2 * UNSEEN_MOVING_S - (29 - i) / 30)
    said: list[str] = []
    waited: list[str] = []

    async def feedback(phase: str, detail: str = "") -> None:
        said.append(detail)

    async def wait(condition, timeout_s: float, what: str) -> None:
        waited.append(what)

    run = SimpleNamespace(track=track, s=SimpleNamespace(still_timeout_s=6.0), feedback=feedback, wait=wait, ctx=SimpleNamespace(goal_id="g"))
    await GraspRun.until_still(run)
    assert said == [] and waited == []
    track.fresh_at = time.monotonic()  # the camera still sees it here
    await GraspRun.until_still(run)
    assert waited == ["the target coming to rest"] and "waiting for it to come to rest" in said[0], said


def test_a_look_pose_that_no_longer_shows_the_estimate_is_turned_to_it():
    """A retry goes back to the look pose; one set before the base moved on may not show where the
    track places the target now (the click at the estimate falls off its image): turned to that
    place (``gaze``), the estimate is near the image's middle."""
    from types import SimpleNamespace

    from common.robot import ROBOT
    from common.robot.description import LOOK_NEAR_RAD
    from common.robot.kinematics import fk
    from services.motion.grasp import GraspRun
    from services.motion.grasp_plan import gaze

    q = np.array(LOOK_NEAR_RAD)
    T = fk(q, "camera")
    point = T[:3, :3] @ np.array([0.0, 0.0, 0.4]) + T[:3, 3]
    track = TrackFilter("t", 0.5, 0.05)
    track.offer(update(*point), 0.0)
    run = SimpleNamespace(track=track, arm=SimpleNamespace(current_q=lambda: q))
    away = q.copy()
    away[0] += 1.0  # the base turned the target 57 degrees out of this pose's view
    assert GraspRun.click_at_estimate(run, away) is None
    click = GraspRun.click_at_estimate(run, gaze(away, point, pan=True))
    k = ROBOT.camera.intrinsics()
    assert click is not None and abs(click.points[0].x_px - k.cx_px) < 0.15 * k.width_px and abs(click.points[0].y_px - k.cy_px) < 0.25 * k.height_px


async def test_a_clicked_target_is_looked_for_again_by_its_looks_only_where_the_track_places_it(monkeypatch):
    """A click's track lost after a drive: the target is segmented again by what vision said it
    looks like ("the black object") and, of the matches, only one within ``APPEARANCE_M`` of the
    track's estimate is taken, confirmed by a click inside it; another black object farther off
    is not the target. While the tracker still follows it, nothing is looked for."""
    import time
    from types import SimpleNamespace

    from common.schemas import PromptPoint, SegmentationPrompt
    from services.motion import grasp
    from services.motion.grasp import APPEARANCE_M, GraspRun

    track = TrackFilter("t", 0.5, 0.05)
    track.offer(update(0.5, 0.1, -0.1), time.monotonic() - 5.0)  # last seen 5 s ago
    estimate = np.array(track.latest.point_base_m)
    near, far = np.zeros((48, 64), bool), np.zeros((48, 64), bool)
    near[10:20, 10:20], far[30:40, 40:50] = True, True
    where = {id(near): estimate + (0.0, 0.5 * APPEARANCE_M, 0.0), id(far): estimate + (0.0, 2 * APPEARANCE_M, 0.0)}
    monkeypatch.setattr(grasp, "_mask_point", lambda frame, mask: where[id(mask)])
    asked: list = []
    confirmed: list = []

    async def segmented(prompt=None, multimask=False):
        asked.append((prompt, multimask))
        return SimpleNamespace(ref=lambda: "ref"), [SimpleNamespace(mask=m) for m in masks]

    async def nothing(*args, **kwargs):
        return None

    async def confirm(ref, prompt=None):
        confirmed.append((ref, prompt))

    click = SegmentationPrompt(points=(PromptPoint(x_px=20.0, y_px=20.0),))
    run = SimpleNamespace(goal=SimpleNamespace(prompt=click), appearance="the black object", track=track, s=SimpleNamespace(search_settle_s=0.0),
                          _segmented=segmented, feedback=nothing, confirm=confirm, ctx=SimpleNamespace(goal_id="g"))
    masks = [far, near]  # vision's first is the other black object
    assert await GraspRun.look_again(run)
    assert asked == [(SegmentationPrompt(text="the black object"), True)]
    (ref, prompt), = confirmed
    x, y = prompt.points[0].x_px, prompt.points[0].y_px
    assert ref == "ref" and near[int(y), int(x)] and not track.updates  # the track starts over from the match near the estimate
    confirmed.clear()
    track.offer(update(0.5, 0.1, -0.1, seq=2), time.monotonic() - 5.0)
    masks = [far]  # only the other one in view
    assert not await GraspRun.look_again(run) and not confirmed and track.updates
    track.offer(update(0.5, 0.1, -0.1, seq=3), time.monotonic())  # the tracker follows it
    asked.clear()
    assert not await GraspRun.look_again(run) and asked == []
    run.appearance = None  # nothing said what it looks like: nothing to look for it by
    track.fresh_at -= 5.0
    assert not await GraspRun.look_again(run) and asked == []


async def test_a_text_prompt_looked_for_again_does_not_jump_to_an_object_across_the_room(monkeypatch):
    """Looked for again by the operator's words after a drive: the match within ``LOOK_AGAIN_M``
    of the track's estimate is taken; with none that near, vision's first if it is within
    ``ELSEWHERE_M`` (the drive carried the estimate off); one a metre off is another object the
    words fit ("the black block" across the room), and the track goes on as it is."""
    import time
    from types import SimpleNamespace

    from common.schemas import SegmentationPrompt
    from services.motion import grasp
    from services.motion.grasp import ELSEWHERE_M, LOOK_AGAIN_M, GraspRun

    track = TrackFilter("t", 0.5, 0.05)
    track.offer(update(0.5, 0.1, -0.1), time.monotonic() - 5.0)
    estimate = np.array(track.latest.point_base_m)
    a, b = np.zeros((48, 64), bool), np.zeros((48, 64), bool)
    a[10:20, 10:20], b[30:40, 40:50] = True, True
    where: dict = {}
    monkeypatch.setattr(grasp, "_mask_point", lambda frame, mask: where[id(mask)])
    confirmed: list = []

    async def segmented(prompt=None, multimask=False):
        assert prompt is None and multimask  # the goal's own words
        return SimpleNamespace(ref=lambda: "ref"), [SimpleNamespace(mask=a), SimpleNamespace(mask=b)]

    async def confirm(ref, prompt=None):
        confirmed.append(prompt)

    run = SimpleNamespace(goal=SimpleNamespace(prompt=SegmentationPrompt(text="the black block")), appearance=None, track=track,
                          s=SimpleNamespace(search_settle_s=0.0), _segmented=segmented, confirm=confirm, ctx=SimpleNamespace(goal_id="g"))
    where.update({id(a): estimate + (1.0, 0.0, 0.0), id(b): estimate + (0.0, 1.2, 0.0)})
    assert not await GraspRun.look_again(run) and confirmed == [] and track.updates  # both across the room
    where.update({id(a): estimate + (0.5 * (LOOK_AGAIN_M + ELSEWHERE_M), 0.0, 0.0)})
    assert await GraspRun.look_again(run) and confirmed == [None]  # vision's first, carried off by the drive
    track.offer(update(0.5, 0.1, -0.1, seq=2), time.monotonic() - 5.0)
    where.update({id(b): estimate + (0.0, 0.5 * LOOK_AGAIN_M, 0.0)})
    assert await GraspRun.look_again(run) and confirmed[-1] is not None and b[int(confirmed[-1].points[0].y_px), int(confirmed[-1].points[0].x_px)]
