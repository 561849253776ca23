"""Vision on twin scenes with ground truth: segmentation quality, 3D localization error, and the
click-to-mask latency over the bus, per backend.

For each seed: the wrist camera's view of the work table; a click at each visible object's most
interior pixel; IoU against the twin's rendered segmentation; ``centre_error_m``: the point the
robot aims at (``point_base_m``, the centre of the object's footprint as seen) against the object's
true centre, across (x, y; arm base frame), with the same for the trusted points' centroid, the
estimate before, in the same run (``centroid_centre_error_m``; ``centre_error_ratio`` the first
over the second); ``centroid_error_m``: that centroid against the true centroid of the object's
visible surface (what it estimates). Latency: this process publishes the
frames on the camera key, and a ``vision`` process in its segment role answers ``vision/segment``
queries by frame reference (the first click on a frame includes the per-frame embedding, later
ones reuse it). The last line is one JSON object. Usage:
``.venv/bin/python bench/vision.py [--seeds 0-9]``.

Clutter: the same clicks on each seed's cluttered table (6-10 objects, about half in contact with
another): ``clutter_median_iou``, ``clutter_iou_p10`` and ``clutter_merged`` (clicks whose mask
covers 30 % or more of another object: two taken for one), with the depth-only baseline in the
same run (the colour part off: ``clutter_depth_only_*``, ``clutter_merged_ratio`` the first over it).

Tracking: on the first five seeds, the arm sways (all joints) for 40 frames while the tracker
follows the first visible object: ``track_lost_rate`` over the frames where it is in view,
``track_error_m`` its point against the object's true centre (x, y), ``track_hz`` from the update time on this CPU.
Networks: ``encoder_ms`` (per frame) and ``decoder_ms`` (per click) of MobileSAM (``vit_t``) and
``sam_vit_b_*`` of SAM ViT-B, with random weights (the same compute as the official checkpoints)
on this machine (cuda + fp16 where there is a GPU); ``sam_device`` names it. ``encoder_vs_reference``:
our TinyViT's time over that of MobileSAM's own code, same input, same process (when the test-only
reference packaging is installed).

Per backend (``backends``): the click-to-mask latency over the bus for ``rgbd`` and ``mobilesam``
(the vision process loads a random-weight checkpoint file in the official layout; ``--sam-frames``
frames), and the tracker's update time and rate on this CPU (``track_update_ms``, ``track_hz``).
The top-level ``click_to_mask_*`` and ``track_*`` are the embedded default's (``rgbd``).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from bench.stack import router_and  # noqa: E402
from common.bus import Bus, BusConfig, keys  # noqa: E402
from common.robot.kinematics import fk  # noqa: E402
from common.schemas import PromptPoint, SegmentationPrompt, SegmentationRequest  # noqa: E402
from services.sim.truth import iou, true_centre_arm, view, visible_centroid_arm, visible_objects  # noqa: E402
from services.vision.localization import LocalizationError, localize  # noqa: E402
from services.vision.rgbd_segmenter import RGBDSegmenter  # noqa: E402


def seeds(text: str) -> list[int]:
    a, _, b = text.partition("-")
    return list(range(int(a), int(b or a) + 1))


def click(x: float, y: float) -> SegmentationPrompt:
    return SegmentationPrompt(points=(PromptPoint(x_px=x, y_px=y),))


def clutter_quality(views: list, part_by_colour: bool) -> dict:
    """A click on each visible object of the cluttered tables (about half of them in contact
    with another): IoU against the twin's segmentation, and ``merged``, the clicks whose mask
    covers 30 % or more of another object's true pixels (two objects taken for one)."""
    segmenter = RGBDSegmenter(part_by_colour=part_by_colour)
    ious, merged = [], 0
    for frame, _, geoms, twin in views:
        emb = segmenter.set_image(frame)
        seen = list(visible_objects(twin, geoms))
        for obj, truth, (x, y) in seen:
            try:
                mask = segmenter.predict(emb, click(x, y))[0].mask
            except ValueError:
                ious.append(0.0)
                continue
            ious.append(iou(mask, truth))
            merged += any((mask & other).sum() >= 0.3 * other.sum() for o, other, _ in seen if o is not obj)
    return {"median_iou": float(np.median(ious)), "iou_p10": float(np.percentile(ious, 10)), "objects": len(ious), "merged": merged}


def local_quality(views: list) -> dict:
    segmenter = RGBDSegmenter()
    ious, errors, refused, set_ms, predict_ms = [], [], 0, [], []
    centre_errors, centroid_centre_errors = [], []
    for frame, z, geoms, twin in views:
        t0 = time.perf_counter()
        emb = segmenter.set_image(frame)
        set_ms.append((time.perf_counter() - t0) * 1e3)
        for obj, truth, (x, y) in visible_objects(twin, geoms):
            name = obj.name
            t0 = time.perf_counter()
            try:
                mask = segmenter.predict(emb, click(x, y))[0].mask
            except ValueError:
                ious.append(0.0)
                continue
            predict_ms.append((time.perf_counter() - t0) * 1e3)
            ious.append(iou(mask, truth))
            try:
                loc = localize(frame, mask)
            except LocalizationError:
                refused += 1
                continue
            T_arm_camera = fk(frame.joint_state.position, "camera")
            centroid = T_arm_camera[:3, :3] @ np.array(loc.point_camera_m) + T_arm_camera[:3, 3]  # the trusted points' centroid
            errors.append(float(np.linalg.norm(centroid - visible_centroid_arm(frame, z, truth))))
            centre = true_centre_arm(twin, name)
            centre_errors.append(float(np.linalg.norm(np.array(loc.point_base_m[:2]) - centre[:2])))
            centroid_centre_errors.append(float(np.linalg.norm(centroid[:2] - centre[:2])))
    return {"median_iou": float(np.median(ious)), "iou_p10": float(np.percentile(ious, 10)), "objects": len(ious),
            "centroid_error_m": float(np.median(errors)), "centroid_error_p90_m": float(np.percentile(errors, 90)),
            "centre_error_m": float(np.median(centre_errors)), "centre_error_p90_m": float(np.percentile(centre_errors, 90)),
            "centroid_centre_error_m": float(np.median(centroid_centre_errors)),
            "centre_error_ratio": float(np.median(centre_errors) / np.median(centroid_centre_errors)),
            "localization_refused": refused, "set_image_ms": float(np.median(set_ms)), "predict_ms": float(np.median(predict_ms))}


async def bus_latency(port: int, views: list, timeout_s: float = 10.0) -> dict:
    config = BusConfig(robot="bench", connect=(f"tcp/127.0.0.1:{port}",))
    first, cached = [], []
    async with await Bus.open(config, retry_until_s=10) as bus:
        frames = bus.publisher(keys.CAMERA_RGBD, camera="wrist")
        for _ in range(200):  # until the vision process is up and serving
            if await bus.alive(keys.ALIVE.wildcard(bus.robot, service="vision")):
                break
            await asyncio.sleep(0.1)
        for n, (frame, _, geoms, twin) in enumerate(views):
            frame = frame.model_copy(update={"sequence": 1000 + n})
            frames.put(frame)
            await asyncio.sleep(0.1)  # the cache takes it in
            ref = frame.ref()
            for k, (_, _, (x, y)) in enumerate(visible_objects(twin, geoms)):
                t0 = time.perf_counter()
                try:
                    await bus.query(keys.SEGMENT, SegmentationRequest(request_id=f"b{n}-{k}", frame_ref=ref, prompt=click(x, y)), timeout_s=timeout_s)
                except Exception:  # noqa: BLE001 - a refused prompt still took its round trip
                    pass
                (first if k == 0 else cached).append((time.perf_counter() - t0) * 1e3)
    return {"click_to_mask_ms_p50": float(np.median(first)), "click_to_mask_ms_p99": float(np.percentile(first, 99)),
            "click_to_mask_cached_ms_p50": float(np.median(cached)), "click_to_mask_cached_ms_p99": float(np.percentile(cached, 99))}


def tracking(seed_list: list[int], frames_per_seed: int = 40, make_segmenter=RGBDSegmenter) -> dict:
    """The arm sways while the tracker follows the first visible object of each scene."""
    from services.sim.sensors import WristCamera
    from services.sim.truth import capture, sway
    from services.vision.tracker import Tracker

    errors, lost, total, update_ms = [], 0, 0, []
    for seed in seed_list:
        frame, _, geoms, twin = view(seed)
        visible = list(visible_objects(twin, geoms, 1000))
        if not visible:
            continue
        obj, _, (x, y) = visible[0]
        confirm = RGBDSegmenter()  # the operator's confirmed mask; the tracker then runs on the backend
        tracker = Tracker(make_segmenter())
        try:
            tracker.start(f"t{seed}", frame, confirm.predict(confirm.set_image(frame), click(x, y))[0].mask)
        except (ValueError, LocalizationError):
            continue
        camera = WristCamera(twin.model)
        for i in range(frames_per_seed):
            twin.set_arm_target(sway(i))
            twin.step(17)
            f, z, g = capture(twin, camera, i + 2)
            t0 = time.perf_counter()
            update = tracker.update(f)
            update_ms.append((time.perf_counter() - t0) * 1e3)
            truth = g == twin.model.geom(obj.name).id
            if truth.sum() < 200:
                continue  # out of view: not counted
            total += 1
            lost += update.lost
            errors.append(float(np.linalg.norm(np.array(update.point_base_m[:2]) - true_centre_arm(twin, obj.name)[:2])))
        camera.close()
    return {"track_lost_rate": lost / max(total, 1), "track_error_m": float(np.median(errors)) if errors else None,
            "track_frames": total, "track_update_ms": float(np.median(update_ms)), "track_hz": 1000.0 / float(np.median(update_ms))}


def sam_timing(frame, variant: str, repeats: int = 2) -> dict:
    """A SAM variant with random weights (same compute as the real checkpoint): encoder per frame,
    decoder per click, on this machine's device (CPU here; cuda + fp16 where there is a GPU)."""
    import torch

    from services.vision.sam.backend import SamSegmenter
    from services.vision.segmentation import SegmentationError

    sam = SamSegmenter(variant=variant, random_weights=True)
    sam.set_image(frame)  # warm-up
    t0 = time.perf_counter()
    for _ in range(repeats):
        emb = sam.set_image(frame)
    encoder_ms = (time.perf_counter() - t0) / repeats * 1e3
    times = []
    for k in range(10):
        t0 = time.perf_counter()
        try:
            sam.predict(emb, click(200 + 20 * k, 240))
        except SegmentationError:
            pass  # random weights may give an empty mask: the decoder ran all the same
        times.append((time.perf_counter() - t0) * 1e3)
    device = torch.cuda.get_device_name(0) if sam.device.type == "cuda" else f"cpu ({os.cpu_count()} cores)"
    return {"encoder_ms": encoder_ms, "decoder_ms": float(np.median(times)), "sam_device": device}


def mobilesam_over_the_bus(views: list, seed_list: list[int], frames: int, mobile: dict) -> dict:
    """The ``mobilesam`` backend, as deployed: a vision process with a checkpoint file (random
    weights, official layout); and its tracker's update rate in this process."""
    import torch

    from services.vision.sam.backend import MobileSamSegmenter, load_sam

    with tempfile.TemporaryDirectory() as tmp:
        ckpt = Path(tmp) / "mobile_sam_random.pt"
        torch.save(load_sam(None, "vit_t", random_weights=True).state_dict(), ckpt)
        argv = ["services.vision", "--set", "role=segment", "--set", "segmenter=mobilesam", "--set", f"segmenter_checkpoint={ckpt}"]
        with router_and(argv) as (port, _):
            latency = asyncio.run(bus_latency(port, views[:frames], timeout_s=60))
    sam = MobileSamSegmenter(random_weights=True)
    tracked = tracking(seed_list[:1], frames_per_seed=4, make_segmenter=lambda: sam)
    # random weights never find the target, so each update is the tracker's full search (its
    # slowest case); the bound is one encoder and one decoder pass per frame (found at once)
    return {**latency, "track_update_ms": tracked["track_update_ms"], "track_hz": tracked["track_hz"],
            "track_hz_bound": 1000.0 / (mobile["encoder_ms"] + mobile["decoder_ms"])}


def reference_encoder_ratio(repeats: int = 3) -> dict:
    """Our MobileSAM encoder against MobileSAM's own TinyViT code (test-only packaging, when it is
    installed) on the same 1024x1024 input in this process: the speed ratio, ours / reference."""
    try:
        from tests.support.sam_reference import ReferenceTinyViT
    except ImportError:
        return {"encoder_vs_reference": None}
    import torch

    from services.vision.sam.tiny_vit import TinyViT

    ref = ReferenceTinyViT(img_size=1024, embed_dims=[64, 128, 160, 320], depths=[2, 2, 6, 2], num_heads=[2, 4, 5, 10],
                           window_sizes=[7, 7, 14, 7], drop_path_rate=0.0, layer_lr_decay=0.8).eval()
    ours = TinyViT()
    ours.load_state_dict({k: v for k, v in ref.state_dict().items() if not k.startswith(("head.", "norm_head."))})
    ours.prepare_for_inference_()
    x = torch.randn(1, 3, 1024, 1024)

    def best(f) -> float:
        with torch.inference_mode():
            f(x)
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                f(x)
                times.append(time.perf_counter() - t0)
        return min(times) * 1e3

    ref_ms, ours_ms = best(ref), best(ours)
    return {"reference_encoder_ms": ref_ms, "encoder_vs_reference": ours_ms / ref_ms}


def rounded(d: dict) -> dict:
    return {k: rounded(v) if isinstance(v, dict) else (round(v, 4) if isinstance(v, float) else v) for k, v in d.items()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", default="0-9")
    parser.add_argument("--sam-frames", type=int, default=3, help="frames for the mobilesam bus latency")
    args = parser.parse_args()
    seed_list = seeds(args.seeds)
    views = [view(seed) for seed in seed_list]
    quality = local_quality(views)
    print("bench/vision: clutter", file=sys.stderr, flush=True)
    cluttered = [view(seed, layout="clutter") for seed in seed_list]
    parted, depth_only = clutter_quality(cluttered, True), clutter_quality(cluttered, False)
    clutter = {"clutter_median_iou": parted["median_iou"], "clutter_iou_p10": parted["iou_p10"], "clutter_objects": parted["objects"],
               "clutter_merged": parted["merged"], "clutter_depth_only_iou_p10": depth_only["iou_p10"],
               "clutter_depth_only_merged": depth_only["merged"],
               "clutter_merged_ratio": parted["merged"] / depth_only["merged"] if depth_only["merged"] else None}
    with router_and(["services.vision", "--set", "role=segment"]) as (port, _):
        latency = asyncio.run(bus_latency(port, views))
    tracked = tracking(seed_list[:5])
    mobile = {**sam_timing(views[0][0], "vit_t", repeats=3), **reference_encoder_ratio()}
    vit_b = sam_timing(views[0][0], "vit_b", repeats=1)
    backends = {"rgbd": {**latency, "track_update_ms": tracked["track_update_ms"], "track_hz": tracked["track_hz"]},
                "mobilesam": mobilesam_over_the_bus(views, seed_list, args.sam_frames, mobile)}
    report = rounded({**quality, **clutter, **latency, **tracked, **mobile, "sam_vit_b_encoder_ms": vit_b["encoder_ms"],
                      "sam_vit_b_decoder_ms": vit_b["decoder_ms"], "backends": backends})
    report.update(backend="rgbd", seeds=args.seeds,
                  targets_met={"median_iou>=0.90": quality["median_iou"] >= 0.90, "centroid_error_m<=0.01": quality["centroid_error_m"] <= 0.01,
                               "centre_error_m<=0.01": quality["centre_error_m"] <= 0.01},
                  iou_ratio=round(quality["median_iou"] / 0.90, 3), centroid_error_ratio=round(quality["centroid_error_m"] / 0.01, 3))
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
