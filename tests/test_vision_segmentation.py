"""The embedded RGB-D segmenter and 3D localization on twin frames, scored against the twin's
ground truth (rendered segmentation and noise-free depth: test-only)."""

from __future__ import annotations

import numpy as np
import pytest

from common.schemas import (
    FrameRef,
    PixelBox,
    PromptPoint,
    PromptStroke,
    SegmentationPrompt,
    SegmentationRequest,
)
from services.sim.truth import iou, view, visible_centroid_arm, visible_objects
from services.vision.localization import LocalizationError, localize
from services.vision.rgbd_segmenter import RGBDSegmenter
from services.vision.segmentation import SegmentationError
from services.vision.server import FrameCache, SegmentationServer


def twin_view(seed: int):
    return view(seed)


def click(x: float, y: float, positive: bool = True) -> SegmentationPrompt:
    return SegmentationPrompt(points=(PromptPoint(x_px=x, y_px=y, positive=positive),))


@pytest.fixture(scope="module")
def views():
    return [twin_view(seed) for seed in range(6)]


def test_clicks_segment_objects_and_localize_them(views):
    segmenter = RGBDSegmenter()
    ious, errors = [], []
    for frame, z, geoms, twin in views:
        emb = segmenter.set_image(frame)
        for obj, truth, (x, y) in visible_objects(twin, geoms):
            mask = segmenter.predict(emb, click(x, y))[0].mask
            ious.append(iou(mask, truth))
            if obj.color == "black":
                continue  # dark surfaces leave most depth missing: localization may refuse, tested below
            loc = localize(frame, mask)
            errors.append(np.linalg.norm(np.array(loc.point_base_m) - visible_centroid_arm(frame, z, truth)))
            assert 0 < loc.quality <= 1 and loc.valid_px >= 50
    assert len(ious) >= 15
    assert np.median(ious) >= 0.90, f"median IoU {np.median(ious):.3f}"
    assert np.median(errors) <= 0.01, f"median centroid error {np.median(errors) * 1000:.1f} mm"


def test_localization_finds_the_objects_top_and_the_surface_under_it(views):
    """The heights a grasp goes by: the object's top (its highest trusted points) and the table
    (the ring of depth around the mask), against the twin's truth, arm base frame."""
    from common.robot.kinematics import T_base_arm

    offset = T_base_arm()[2, 3]  # base_link z of the arm base frame (a pure translation)
    tops, supports = [], []
    for frame, _, geoms, twin in views:
        table = twin.spec.table_height_m - offset
        for obj, truth, _ in visible_objects(twin, geoms):
            loc = localize(frame, truth)
            if loc.top_z_m is None or loc.support_z_m is None:
                continue
            tops.append(abs(loc.top_z_m - (table + 2 * obj.half_size_m[2])))
            supports.append(abs(loc.support_z_m - table))
    assert len(tops) >= 15
    assert np.median(tops) <= 0.003 and np.median(supports) <= 0.002, (np.median(tops), np.median(supports))


def test_box_scribble_lasso_and_negative_clicks(views):
    frame, _, geoms, twin = views[1]
    segmenter = RGBDSegmenter()
    emb = segmenter.set_image(frame)
    objects = list(visible_objects(twin, geoms))
    (_, truth_a, (xa, ya)), (_, truth_b, (xb, yb)) = objects[0], objects[1]
    ys, xs = np.nonzero(truth_a)
    box = PixelBox(x0_px=float(xs.min()), y0_px=float(ys.min()), x1_px=float(xs.max() + 1), y1_px=float(ys.max() + 1))
    assert iou(segmenter.predict(emb, SegmentationPrompt(box=box))[0].mask, truth_a) > 0.85
    scribble = PromptStroke(kind="scribble", points_px=((xa - 3, ya), (xa + 3, ya + 2)))
    assert iou(segmenter.predict(emb, SegmentationPrompt(strokes=(scribble,)))[0].mask, truth_a) > 0.85
    pad = 6
    lasso = PromptStroke(kind="lasso", points_px=((xs.min() - pad, ys.min() - pad), (xs.max() + pad, ys.min() - pad),
                                                 (xs.max() + pad, ys.max() + pad), (xs.min() - pad, ys.max() + pad)))
    assert iou(segmenter.predict(emb, SegmentationPrompt(strokes=(lasso,)))[0].mask, truth_a) > 0.85
    both = SegmentationPrompt(points=(PromptPoint(x_px=xa, y_px=ya), PromptPoint(x_px=xb, y_px=yb)))
    union = segmenter.predict(emb, both)[0].mask
    assert iou(union, truth_a | truth_b) > 0.85
    minus_b = SegmentationPrompt(points=(PromptPoint(x_px=xa, y_px=ya), PromptPoint(x_px=xb, y_px=yb),
                                         PromptPoint(x_px=xb, y_px=yb, positive=False)))
    assert iou(segmenter.predict(emb, minus_b)[0].mask, truth_a) > 0.85


def test_bad_prompts_and_unusable_depth_are_refused_with_a_reason(views):
    frame, _, _, _ = views[0]
    segmenter = RGBDSegmenter()
    emb = segmenter.set_image(frame)
    with pytest.raises(SegmentationError, match="outside the 640x480 image"):
        segmenter.predict(emb, click(700, 10))
    with pytest.raises(SegmentationError, match="nothing stands out"):
        segmenter.predict(emb, click(320, 470))  # the floor in front of the table
    no_depth = frame.model_copy(update={"depth": np.zeros_like(frame.depth)})
    mask = np.zeros(frame.depth.shape, bool)
    mask[100:140, 100:140] = True
    with pytest.raises(LocalizationError, match="have depth"):
        localize(no_depth, mask)
    with pytest.raises(LocalizationError, match="does not match"):
        localize(frame, mask[:10])


async def test_server_caches_the_embedding_and_serves_frames_by_reference(views):
    frame = views[2][0]
    cache = FrameCache()
    cache.add_frame(frame)
    server = SegmentationServer(RGBDSegmenter(), cache)
    _, _, geoms, twin = views[2]
    obj, truth, (x, y) = next(visible_objects(twin, geoms))
    ref = frame.ref()
    first = await server.handle(SegmentationRequest(request_id="r1", frame_ref=ref, prompt=click(x, y)))
    second = await server.handle(SegmentationRequest(request_id="r2", frame_ref=ref, prompt=click(x, y), multimask=True))
    assert not first.embedding_cached and first.encoder_ms > 0 and second.embedding_cached and second.encoder_ms == 0
    assert iou(first.masks[0].mask, truth) > 0.85 and len(second.masks) == 2 and first.backend == "rgbd"
    # each mask says what it looks like, in words the text grounding finds it by again
    assert first.masks[0].looks == f"the {obj.color} object", first.masks[0].looks
    again = await server.handle(SegmentationRequest(request_id="r1b", frame_ref=ref, prompt=SegmentationPrompt(text=first.masks[0].looks),
                                                    multimask=True))
    assert max(iou(m.mask, truth) for m in again.masks) > 0.85
    other, _, other_geoms, other_twin = views[3]
    _, _, (x3, y3) = next(visible_objects(other_twin, other_geoms))
    inline = await server.handle(SegmentationRequest(request_id="r3", frame=other, prompt=click(x3, y3)))
    assert inline.frame_ref.sequence == views[3][0].sequence
    with pytest.raises(SegmentationError, match="not in the cache"):
        await server.handle(SegmentationRequest(request_id="r4", frame_ref=FrameRef(sequence=999, stamp_ns=1), prompt=click(x, y)))
    with pytest.raises(SegmentationError, match="stamp"):
        await server.handle(SegmentationRequest(request_id="r5", frame_ref=FrameRef(sequence=frame.sequence, stamp_ns=1), prompt=click(x, y)))


def test_frame_cache_keeps_encoded_frames_and_decodes_on_request(views):
    from types import SimpleNamespace

    from common.bus.channel import RawSample
    from common.schemas.codec import encode

    cache = FrameCache(size=3)
    frames = [v[0] for v in views[:4]]
    for frame in frames:
        payload = SimpleNamespace(to_bytes=lambda data=encode(frame): data)
        cache.add_raw(RawSample(SimpleNamespace(payload=payload, key_expr="mg/t/vision/camera/wrist/rgbd", encoding="")))
    newest = frames[-1]
    got = cache.get(newest.ref())
    assert got.sequence == newest.sequence and got.depth.shape == newest.depth.shape
    with pytest.raises(SegmentationError, match="not in the cache"):  # the oldest fell out
        cache.get(FrameRef(sequence=frames[0].sequence, stamp_ns=frames[0].stamp_ns))


def text_hits(views, text_for) -> tuple[int, int, list[str]]:
    """Over the objects of ``views`` seen whole enough (400 px) and alone in their colour: how
    many the text ``text_for(obj)`` segments (IoU over 0.7 with the twin's truth), of how many, and
    which it missed, why."""
    segmenter = RGBDSegmenter()
    hits, total, missed = 0, 0, []
    for frame, _, geoms, twin in views:
        emb = segmenter.set_image(frame)
        visible = list(visible_objects(twin, geoms, 400))
        for obj, truth, _ in visible:
            if sum(o.color == obj.color for o, _, _ in visible) > 1:
                continue  # ambiguous by colour alone
            total += 1
            try:
                found = iou(segmenter.predict(emb, SegmentationPrompt(text=text_for(obj)))[0].mask, truth)
            except SegmentationError as exc:
                found, why = 0.0, str(exc)
            else:
                why = f"IoU {found:.2f}"
            hits += found > 0.7
            if found <= 0.7:
                missed.append(f"seed {twin.spec.seed}: {obj.name} ({why})")
    return hits, total, missed


def test_colour_words_pick_the_object(views):
    hits, total, missed = text_hits(views, lambda obj: f"pick up the {obj.color} one")
    assert total >= 10 and hits / total >= 0.8, f"{hits}/{total}; missed {missed}"


def test_colour_and_kind_find_each_object_from_a_metre_back():
    """The far look from 1-1.4 m off the objects: the depth noise there (the D415's grows with the
    depth squared) must not join the objects to the walls, a ball just behind a cube is its own
    object, and a dark cube's depth fragments are one. 22 of 32 before those three."""
    from common.robot.description import LOOK_FAR_RAD

    far = [view(seed, pose=LOOK_FAR_RAD, base_pose=(back, 0.0, 0.0), settle_steps=50) for seed in range(6) for back in (-0.5, -0.8)]
    hits, total, missed = text_hits(far, lambda obj: f"the {obj.color} {obj.kind}")
    assert total >= 25 and hits / total >= 0.9, f"{hits}/{total}; missed {missed}"


def test_cube_and_block_tell_a_cube_from_a_block_standing_up(views):
    """Seed 1 has a yellow cube and a yellow block (a box half again as tall as wide): colour
    alone cannot tell them apart, the depth's height over width does. Over seeds 0-5, every cube
    or block seen whole (600 px, not at the image's border) measures on its side of ``CUBE_RATIO``."""
    from services.vision.grounding import CUBE_RATIO

    segmenter = RGBDSegmenter()
    frame, _, geoms, twin = views[1]
    emb = segmenter.set_image(frame)
    truth = {obj.name: mask for obj, mask, _ in visible_objects(twin, geoms, 400)}
    assert iou(segmenter.predict(emb, SegmentationPrompt(text="the yellow cube"))[0].mask, truth["obj0_cube"]) > 0.7
    assert iou(segmenter.predict(emb, SegmentationPrompt(text="the yellow block"))[0].mask, truth["obj2_block"]) > 0.7
    measured = []
    for frame, _, geoms, twin in views:
        emb = segmenter.set_image(frame)
        masks = segmenter.objects(emb)
        for obj, mask, _ in visible_objects(twin, geoms, 600):
            ys, xs = np.nonzero(mask)
            if obj.kind not in ("cube", "block") or xs.min() <= 2 or ys.min() <= 2 or xs.max() >= 637 or ys.max() >= 477:
                continue
            found = max(masks, key=lambda m: iou(m, mask))
            ratio = segmenter._shape_ratio(emb, found)
            assert ratio is not None and (ratio < CUBE_RATIO) == (obj.kind == "cube"), (twin.spec.seed, obj.name, ratio)
            measured.append(obj.kind)
    assert measured.count("cube") >= 4 and measured.count("block") >= 2  # seeds 0-5 show 4 cubes and 2 blocks whole


def test_size_position_and_distance_words():
    from services.vision.grounding import Region, WordGrounder

    def region(colour: str, area: int, x: float, depth: float, aspect: float = 1.0) -> Region:
        return Region(np.zeros((2, 2), bool), colour, area, x, depth, aspect)

    regions = [region("red", 900, 100, 0.7), region("red", 2500, 500, 0.6, 1.6), region("blue", 1600, 320, 0.5)]
    g = WordGrounder()
    assert g.ground("the biggest red object", regions)[0] == 1
    assert g.ground("the red box", regions)[0] == 0  # a box is not tall: the cup is left out
    assert g.ground("the small red one", regions)[0] == 0
    assert g.ground("the red one on the left", regions)[0] == 0
    assert g.ground("the rightmost object", regions)[0] == 1
    assert g.ground("the nearest object", regions)[0] == 2
    assert g.ground("the red cup", regions)[0] == 1  # tall
    with pytest.raises(SegmentationError, match="nothing green"):
        g.ground("the green ball", regions)


def test_a_ball_or_an_egg_is_told_from_a_box_of_its_colour_by_its_round_outline(views):
    """Measured on the twin's views of seeds 0-5: every ball and egg seen whole (not at the
    image's border) fills its fitted ellipse to ``ROUND_FILL`` or more, every cube, block, can
    and cup less. Grounded: "the black egg" beside a black block is the round one; with only the
    block in view, seen whole, nothing (the search looks on), seen cut by the border, it stays a
    candidate (looked at whole before it is taken)."""
    from services.vision.grounding import ROUND_FILL, Region, WordGrounder, roundness

    segmenter = RGBDSegmenter()
    measured = []
    for frame, _, geoms, twin in views:
        masks = segmenter.objects(segmenter.set_image(frame))
        for obj, mask, _ in visible_objects(twin, geoms, 600):
            found = max(masks, key=lambda m: iou(m, mask))
            r = roundness(found)
            if iou(found, mask) < 0.7 or r is None:
                continue  # cut by the border, or not found whole
            assert (r >= ROUND_FILL) == (obj.kind in ("ball", "egg")), (twin.spec.seed, obj.name, r)
            measured.append(obj.kind)
    assert sum(k in ("ball", "egg") for k in measured) >= 3 and len(measured) >= 12, measured  # 3 round of 13 whole in seeds 0-5

    def region(roundness: float | None, area: int) -> Region:
        return Region(np.zeros((2, 2), bool), "black", area, 320.0, 0.6, 1.0, 1.5, roundness)

    g = WordGrounder()
    egg, block = region(0.99, 900), region(0.85, 2500)
    assert g.ground("the black egg", [block, egg]) == [1]
    assert g.ground("the black block", [block, egg])[0] == 0
    assert g.ground("the black ball", [region(None, 2500), egg]) == [0, 1]  # the biggest first, as ever
    with pytest.raises(SegmentationError, match="no object matches"):
        g.ground("the black egg", [block])
    assert g.ground("the black egg", [region(None, 2500)]) == [0]


def test_an_object_at_the_tables_far_edge_is_one_though_its_outline_carries_the_floors_depth():
    """Seed 2 seen from 1.2 m off the table's side (a far pick's start, the arm turned 80
    degrees): the yellow block stands at the table's far edge, and the pixels grown onto its
    outline by colour carry the floor's depth a metre behind it. It is still an object (measured
    on what the depth puts above the table), and "the yellow block" is it."""
    segmenter = RGBDSegmenter()
    frame, _, geoms, twin = view(2, pose=np.array([1.4, -0.2, 0.9, 1.2, 0.0]), base_pose=(0.228, 0.993, -2.629))
    truth = geoms == twin.model.geom("obj2_block").id
    emb = segmenter.set_image(frame)
    assert max(iou(m, truth) for m in segmenter.objects(emb)) > 0.8
    assert iou(segmenter.predict(emb, SegmentationPrompt(text="the yellow block"))[0].mask, truth) > 0.8


def _look_view(scene, name: str):
    """The wrist frame of ``scene`` from the look pose, settled, and the mask of object ``name`` (the twin's truth)."""
    from services.sim.config import LOOK_POSE_RAD
    from services.sim.sensors import WristCamera
    from services.sim.truth import capture
    from services.sim.twin import Twin

    twin = Twin(scene)
    twin.place_arm(LOOK_POSE_RAD)
    twin.step(200)
    camera = WristCamera(twin.model)
    frame, _, geoms = capture(twin, camera, 1)
    camera.close()
    return frame, geoms == twin.model.geom(name).id


@pytest.mark.parametrize("colour", ["blue", "black"])
def test_the_finger_room_beside_an_object_is_the_gap_to_its_neighbour(colour):
    """How far from an object's centre the fingers may open, along its two axes, in the strip
    the fingers go down in: from the depth around its mask, against the twin's truth. A block
    stands 8 mm beside a cube's face (a black one too: its depth is mostly missing, and the
    blank it leaves counts): the room across that face is the gap; across the other, free."""
    import dataclasses

    from services.sim.scene import make_scene
    from services.vision.localization import ROOM_M, finger_room
    from services.vision.tracker import FINGER_STRIP_M

    base = make_scene(0)
    x0, y0 = 0.56, 0.03  # near the middle of the wrist view from the look pose
    cube = dataclasses.replace(base.objects[0], position_m=(x0, y0, base.objects[0].position_m[2]), yaw_rad=0.0, color="orange")
    half = cube.half_size_m[0]
    block = dataclasses.replace(cube, name="obj1_block", kind="block", color=colour, half_size_m=(0.02, 0.03, half),
                                position_m=(x0, y0 - (half + 0.008 + 0.03), cube.position_m[2]))
    frame, mask = _look_view(dataclasses.replace(base, objects=(cube, block)), cube.name)
    loc = localize(frame, mask)
    room = finger_room(frame, mask, loc, FINGER_STRIP_M)
    assert room is not None
    gap = loc.point_base_m[1] - (y0 - half - 0.008)  # to the block's face, from the seen centre (the arm frame's y is the world's)
    axis_y = abs(loc.major_axis[1]) > 0.7  # which of the cube's axes points at the block
    across_block, across_free = (room.clear_m[1], room.clear_m[0]) if axis_y else (room.clear_m[0], room.clear_m[1])
    assert across_block == pytest.approx(gap, abs=0.004), room
    assert across_free == pytest.approx(ROOM_M), room
    assert room.by_view == (False, False)  # mid-view: both rooms end at what was seen (or as far as was looked)
    # what the palm would meet: the block as tall as it is over its footprint, the table elsewhere
    from common.robot.kinematics import T_base_arm
    from services.vision.localization import hand_room

    clear, around = hand_room(frame, mask, loc, FINGER_STRIP_M)
    assert clear == room and around is not None
    T = T_base_arm()  # the scene's world is the base frame here: into the arm frame, where the map is
    inv = np.linalg.inv(T)
    ax, ay = (inv @ np.array([x0, block.position_m[1], 0.0, 1.0]))[:2]
    block_top = (inv @ np.array([0.0, 0.0, block.position_m[2] + block.half_size_m[2], 1.0]))[2]
    over_block = around.highest_m(ax + np.linspace(-0.015, 0.015, 7), np.full(7, ay))
    assert np.nanmax(over_block) == pytest.approx(block_top, abs=0.006), over_block
    fx, fy = (inv @ np.array([x0 - 0.05, y0 + 0.05, 0.0, 1.0]))[:2]  # bare table, nearer the camera, off to the side
    assert float(around.highest_m([fx], [fy])[0]) == pytest.approx(loc.support_z_m, abs=0.005)


def test_a_room_that_ends_at_the_image_edge_is_marked_so():
    """A cube alone on the table, near the image's right edge: the table beside it runs out of
    the view before the room looked for does, so that room is as far as the view shows, marked
    ``by_view``; the other axis, mid-view, is free and not marked."""
    import dataclasses

    from common.robot import ROBOT
    from common.robot.kinematics import T_base_arm, T_flange_camera, fk
    from services.sim.config import LOOK_POSE_RAD
    from services.sim.scene import make_scene
    from services.vision.localization import finger_room
    from services.vision.tracker import FINGER_STRIP_M

    base = make_scene(0)
    cube = base.objects[0]
    z = cube.position_m[2]
    T = T_base_arm() @ fk(np.array(LOOK_POSE_RAD)) @ T_flange_camera()  # the camera in the scene's world (the base frame)
    k = ROBOT.camera.intrinsics()
    def on_table(u: float, v: float) -> np.ndarray:
        ray = T[:3, :3] @ np.array([(u - k.cx_px) / k.fx_px, (v - k.cy_px) / k.fy_px, 1.0])
        return T[:3, 3] + ray * (z - T[2, 3]) / ray[2]

    mid = on_table(k.cx_px, k.cy_px)
    half_px = cube.half_size_m[0] * 1.5 * k.fx_px / float(np.linalg.norm(mid - T[:3, 3]))  # its half width (a diagonal's worth), in pixels
    x, y, _ = on_table(k.width_px - 1 - half_px - 12, k.cy_px)  # its side 12 px or so in from the right edge: the room beyond, out of view
    frame, mask = _look_view(dataclasses.replace(base, objects=(dataclasses.replace(cube, position_m=(float(x), float(y), z), yaw_rad=0.0, color="orange"),)), cube.name)
    assert mask.any() and not mask[:, -1].any()  # whole in view
    loc = localize(frame, mask)
    room = finger_room(frame, mask, loc, FINGER_STRIP_M, room_m=0.1)  # looked for farther than the view shows beside it
    assert room is not None
    cam_x = T[:3, 0][:2] / np.linalg.norm(T[:3, 0][:2])
    major = np.array(loc.major_axis[:2])
    edge_axis = 1 if abs(float(major @ cam_x)) > 0.7 else 0  # the axis that points at the right edge: room index (minor, major)
    assert room.by_view[edge_axis] and not room.by_view[1 - edge_axis], room
    assert 0.03 < room.clear_m[edge_axis] < 0.08 and room.clear_m[1 - edge_axis] == pytest.approx(0.1), room



@pytest.mark.parametrize("seed, clicked, neighbour", [(2, "obj2_cube", "obj1_cup"), (3, "obj0_cube", "obj2_can"),
                                                      (8, "obj1_block", "obj0_cube")])
def test_objects_in_contact_are_parted_by_colour(seed, clicked, neighbour):
    """On a cluttered table two objects in contact can make one depth piece (an orange cube
    against a purple cup's side, seen from above: a bench pick lifted the cup); the click's piece
    is cut to the clicked colour, so the mask is the object alone. Seed 8's block is dark (its
    mask is grown by colour) and at the image's edge, where the neighbour between it and the
    border is no hole to fill."""
    frame, _, geoms, twin = view(seed, layout="clutter")
    seen = {obj.name: (truth, at) for obj, truth, at in visible_objects(twin, geoms)}
    truth, (x, y) = seen[clicked]
    other = seen[neighbour][0]
    depth_only = RGBDSegmenter(part_by_colour=False)
    joined = depth_only.predict(depth_only.set_image(frame), click(x, y))[0].mask
    assert (joined & other).sum() > 0.3 * other.sum()  # the depth alone takes both for one
    segmenter = RGBDSegmenter()
    mask = segmenter.predict(segmenter.set_image(frame), click(x, y))[0].mask
    assert (mask & other).sum() < 0.05 * other.sum() and iou(mask, truth) > 0.85, (int((mask & other).sum()), iou(mask, truth))
