"""The embedded segmentation backend: promptable RGB-D segmentation with no weights.

Per frame (``set_image``): metric depth, the 3D point of every pixel, depth discontinuities, the
dominant support plane (the table or the floor, by RANSAC), and each pixel's height above it.
Per prompt (``predict``): the objects are what stands above the plane, split from each other at
depth discontinuities; the prompt picks among those connected pieces (the one under a click, the
one filling a box, the ones a scribble crosses, the one inside a lasso), negative clicks remove
pieces, and the mask is closed over depth holes (dark surfaces, edges) by colour similarity.
Objects in contact whose depths run into each other (a cube against a cup's side, seen from
above) make one piece: a click's piece that holds two clearly different colours is cut to the
clicked one (``_part_by_colour``). Good on tabletops of one-coloured objects; SAM/MobileSAM are
for the rest (a printed label is a second colour to it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from common.robot import ROBOT
from common.schemas import RGBDFrame, SegmentationPrompt
from services.vision.grounding import Grounder, WordGrounder, describe, shape_ratio
from services.vision.segmentation import Candidate, SegmentationError, check_prompt, cut_by_border, stroke_mask

MIN_HEIGHT_M = 0.008  # above the support plane: depth noise at 1 m is ~2.5 mm
NOISE_SIGMAS = 3.5
"""... and farther off, this many times the depth noise there (the D415's grows with the depth
squared: 5.4 mm at 1.5 m); less, and the speckle of a floor seen from a metre or two joins every
object to the walls."""
EDGE_RATIO = 0.02  # a depth jump above 2% of the depth separates two surfaces
MIN_AREA_PX = 40
DEPTH_GAP_M, DEPTH_GAP_SHARE = 0.04, 0.04  # pieces this much apart in depth are two objects, however close in the image
MAX_OBJECT_SPAN_M = 0.35  # an object on the support that spans more than this is not one to grasp
MIN_SUPPORT_SHARE = 0.05  # a second support plane is looked for when this share of the points lies above the first
MIN_TOP_SHARE = 0.05  # ... and this share of those is at one height (a table top), over the span below
MIN_SUPPORT_SPAN_M = 0.2  # a second support plane (a table seen over the floor) spans more than this both ways
GREY_CHROMA = 12.0  # LAB chroma (8-bit a, b about 128) under this: no hue (white, grey, black)
HUE_APART_DEG = 25.0  # two hues this far apart are two colours (the twin's red, orange and yellow are 30-35 apart)
COLOUR_PART_SHARE = 0.05  # a depth piece under a click is cut to the clicked colour where this share of it is another
COLOUR_PART_MIN_PX = 4 * MIN_AREA_PX  # ... and at least this many pixels (an object's worth, not a highlight)


@dataclass
class RGBDEmbedding:
    shape: tuple[int, int]
    z: np.ndarray  # H x W metres, 0 = no data
    points: np.ndarray  # H x W x 3 camera frame
    valid: np.ndarray
    edges: np.ndarray
    height: np.ndarray  # above the support plane (m); NaN where unknown
    plane_inliers: float
    lab: np.ndarray
    rgb: np.ndarray
    labels: np.ndarray  # connected pieces above the plane (0 = none)
    areas: np.ndarray
    normal: np.ndarray | None = None  # the support plane's unit normal (camera frame, towards the camera)


def _object_sized(emb, mask: np.ndarray, piece: np.ndarray) -> bool:
    """Whether ``mask`` could be one graspable object: under a quarter of the image, and its
    points (5th to 95th percentile) within ``MAX_OBJECT_SPAN_M`` every way. The pixels grown onto
    its outline by colour may carry the depth behind it (the floor a metre beyond the table's
    edge it stands at): one seen whole (not cut by the image's border: furniture is) is measured
    on ``piece`` too, what of it the depth puts above the support plane."""
    if mask.sum() > 0.25 * mask.size:
        return False
    points = emb.points[mask & emb.valid]
    if len(points) < 10:
        return True  # too few to say (a dark object's depth): the grounder decides

    def within(p: np.ndarray) -> bool:
        return bool((np.percentile(p, 95, axis=0) - np.percentile(p, 5, axis=0)).max() <= MAX_OBJECT_SPAN_M)
    if within(points):
        return True
    own = emb.points[piece & emb.valid]
    return len(own) >= 10 and not cut_by_border(mask) and within(own)


def _plane_span(points: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """The 5-95 percentile extent of ``points`` along two axes in the plane of ``normal``, m."""
    u = np.cross(normal, [0.0, 1.0, 0.0])
    u = u / np.linalg.norm(u) if np.linalg.norm(u) > 1e-6 else np.array([1.0, 0.0, 0.0])
    v = np.cross(normal, u)
    coords = np.stack([points @ u, points @ v], axis=1)
    return np.percentile(coords, 95, axis=0) - np.percentile(coords, 5, axis=0)


def _fit_plane(points: np.ndarray, rng: np.random.Generator, iters: int = 200, tol: float = 0.006) -> tuple[np.ndarray, float, float]:
    """RANSAC: (unit normal towards the camera, offset, inlier fraction) of the largest plane."""
    best = (np.array([0.0, 0.0, -1.0]), 0.0, 0.0)
    if len(points) < 50:
        return best
    for _ in range(iters):
        a, b, c = points[rng.choice(len(points), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-9:
            continue
        n /= norm
        d = -n @ a
        inliers = np.abs(points @ n + d) < tol
        frac = float(inliers.mean())
        if frac > best[2]:
            if n @ a > 0:  # orient the normal towards the camera (at the origin)
                n, d = -n, -d
            best = (n, float(d), frac)
    n, d, _ = best
    near = np.abs(points @ n + d) < tol  # refine on the inliers by least squares
    if near.sum() >= 3:
        centroid = points[near].mean(axis=0)
        _, _, vt = np.linalg.svd(points[near] - centroid, full_matrices=False)
        n = vt[2] if vt[2] @ centroid < 0 else -vt[2]
        d = float(-n @ centroid)
    return n, d, best[2]


class RGBDSegmenter:
    """Depth-and-colour segmentation of what stands on a support plane."""

    name = "rgbd"

    def __init__(self, seed: int = 0, grounder: Grounder | None = None, part_by_colour: bool = True) -> None:
        self._rng = np.random.default_rng(seed)
        self.grounder: Grounder = grounder or WordGrounder()
        self.part_by_colour = part_by_colour
        """Whether a click's depth piece is cut to the clicked colour (``_part_by_colour``); off,
        the depth alone parts objects (the benchmark's baseline)."""

    def set_image(self, frame: RGBDFrame) -> RGBDEmbedding:
        k = frame.intrinsics
        h, w = frame.depth.shape
        z = frame.depth.astype(np.float32) * np.float32(frame.depth_scale_m)
        valid = z > 0
        xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        points = np.stack([(xs - k.cx_px) / k.fx_px * z, (ys - k.cy_px) / k.fy_px * z, z], axis=-1)
        # a jump between two measured neighbours (a hole beside a pixel is no edge: on a dark
        # object every measured pixel has one)
        jump = np.zeros_like(z)
        jump[:, 1:] = np.where(valid[:, 1:] & valid[:, :-1], np.abs(z[:, 1:] - z[:, :-1]), 0)
        jump[1:] = np.maximum(jump[1:], np.where(valid[1:] & valid[:-1], np.abs(z[1:] - z[:-1]), 0))
        edges = valid & (jump > EDGE_RATIO * np.maximum(z, 0.1))
        sample = points[valid][:: max(1, int(valid.sum()) // 4000)].astype(np.float64)
        n, d, inliers = _fit_plane(sample, self._rng)
        height = np.where(valid, points @ n.astype(np.float32) + np.float32(d), np.nan)
        # seen from farther off, the floor can outweigh the table: a second plane parallel to the
        # first and above it (a table top on the floor) is the support of what stands on it; from
        # 1.5 m back the table is a small part of the view
        above_first = sample[sample @ n + d > 0.05]
        if len(above_first) > max(MIN_SUPPORT_SHARE * len(sample), 100):
            # a plane parallel to the first: the densest height above it (walls and a table's
            # sides spread over many heights; its top is one)
            heights = above_first @ n + d
            counts, bins = np.histogram(heights, bins=np.arange(0.05, max(float(heights.max()), 0.06) + 0.006, 0.006))
            top = int(np.argmax(counts))
            level = float(bins[top] + 0.003)
            on_it = above_first[np.abs(heights - level) < 0.006]
            # a table is wide (both ways in its own plane: seen at a slant, its depth axis is
            # foreshortened in the image); the top of an object seen from close by is not a support
            wide = len(on_it) > 0 and bool(_plane_span(on_it, n).min() > MIN_SUPPORT_SPAN_M)
            share = len(on_it) / len(above_first)
            if share > MIN_TOP_SHARE and len(on_it) >= 50 and wide:
                upper = height - np.float32(level)
                height = np.where(valid & (upper > -0.02), upper, height)
                inliers = max(inliers, len(on_it) / len(sample))
        sigma = z * z * np.float32(ROBOT.camera.depth_sigma_per_m2)
        above = valid & (height > np.maximum(np.float32(MIN_HEIGHT_M), np.float32(NOISE_SIGMAS) * sigma)) & ~edges
        count, labels, stats, _ = cv2.connectedComponentsWithStats(above.astype(np.uint8), connectivity=4)
        lab = cv2.cvtColor(frame.color, cv2.COLOR_RGB2LAB).astype(np.float32)
        return RGBDEmbedding((h, w), z, points, valid, edges, height, inliers, lab, frame.color, labels, stats[:, cv2.CC_STAT_AREA], n)

    # ------------------------------------------------------------------------------------ prompts
    def predict(self, emb: RGBDEmbedding, prompt: SegmentationPrompt, multimask: bool = False) -> list[Candidate]:
        h, w = emb.shape
        check_prompt(prompt, w, h)
        if prompt.text and not (prompt.points or prompt.box or prompt.strokes):
            return self._ground(emb, prompt.text, multimask)
        pieces = self._chosen_pieces(emb, prompt)
        raw = np.isin(emb.labels, list(pieces)) if pieces else np.zeros((h, w), bool)
        for p in prompt.points:  # dark or shiny objects leave depth holes: grow those by colour
            x, y = int(p.x_px), int(p.y_px)
            sparse = emb.valid[max(0, y - 7):y + 8, max(0, x - 7):x + 8].mean() < 0.7
            dark = emb.lab[y, x, 0] < 50  # where stereo depth fails most (L* below ~20)
            if p.positive and (not emb.labels[y, x] or sparse or dark):
                raw |= self._grow_by_colour(emb, x, y)
        clicks = [p for p in prompt.points if p.positive]
        if self.part_by_colour and raw.any() and len(clicks) == 1 and prompt.box is None and not prompt.strokes:
            raw = self._part_by_colour(emb, raw, int(clicks[0].x_px), int(clicks[0].y_px))
        if not raw.any():
            raise SegmentationError("nothing stands out from the support plane where the prompt points")
        for p in prompt.points:
            if not p.positive:
                neg = emb.labels[int(p.y_px), int(p.x_px)]
                if neg:
                    raw &= emb.labels != neg
        for s in prompt.strokes:
            if not s.positive:
                raw &= ~np.isin(emb.labels, list(self._pieces_under(emb, stroke_mask(s.points_px, (h, w), s.kind == "lasso"))))
        if raw.sum() < MIN_AREA_PX:
            raise SegmentationError("the selected region is too small to be an object")
        refined = self._close_holes(emb, raw)
        if prompt.box is not None:
            b = prompt.box
            keep = np.zeros_like(refined)
            keep[int(b.y0_px):int(b.y1_px), int(b.x0_px):int(b.x1_px)] = True
            refined &= keep
        holes = float((~emb.valid & refined).mean() / max(refined.mean(), 1e-9))
        score = float(np.clip(0.5 + 0.5 * emb.plane_inliers * 2, 0, 1) * (1.0 - 0.5 * holes))
        candidates = [Candidate(refined, score)]
        if multimask:
            candidates.append(Candidate(raw, score * 0.9))
        return candidates

    def _ground(self, emb: RGBDEmbedding, text: str, multimask: bool) -> list[Candidate]:
        """A text prompt: every object on the support plane is a candidate; the grounder picks."""
        masks = self.objects(emb)
        if not masks:
            raise SegmentationError("no object stands on the support plane in view")
        regions = [describe(emb.rgb, emb.z, m, self._shape_ratio(emb, m)) for m in masks]
        order = self.grounder.ground(text, regions, emb.rgb)
        scores = np.linspace(0.9, 0.5, num=len(order)) if len(order) > 1 else [0.9]
        chosen = [Candidate(masks[i], float(score)) for i, score in zip(order, scores)]
        return chosen if multimask else chosen[:1]

    @staticmethod
    def _shape_ratio(emb: RGBDEmbedding, mask: np.ndarray) -> float | None:
        """``grounding.shape_ratio`` of the measured points under ``mask``."""
        if emb.normal is None:
            return None
        seen = mask & emb.valid & np.isfinite(emb.height)
        return shape_ratio(emb.points[seen].astype(np.float64), emb.height[seen], emb.normal)

    def objects(self, emb: RGBDEmbedding) -> list[np.ndarray]:
        """Every object on the support plane, as a mask: pieces a few pixels apart are joined
        first (a dark object's depth comes in fragments), big pieces cut by the image border
        (furniture, walls) are left out."""
        h, w = emb.shape
        above = emb.labels > 0
        count, groups = cv2.connectedComponents(cv2.dilate(above.astype(np.uint8), np.ones((9, 9), np.uint8)), connectivity=8)
        border = set(np.unique(np.concatenate([groups[0], groups[-1], groups[:, 0], groups[:, -1]])).tolist())
        masks = []
        for g in range(1, count):
            group = above & (groups == g)
            area = int(group.sum())
            if area < 4 * MIN_AREA_PX or (g in border and area > 0.05 * h * w):
                continue
            for piece in self._split_by_depth(emb, group):
                if int(piece.sum()) < 4 * MIN_AREA_PX:
                    continue
                mask = self._close_holes(emb, piece)
                if not _object_sized(emb, mask, piece):
                    continue  # a wall, a cabinet, the floor seen as "above" a wrong plane: nothing a hand picks up
                masks.append(mask)
        return masks

    @staticmethod
    def _split_by_depth(emb: RGBDEmbedding, group: np.ndarray) -> list[np.ndarray]:
        """The pieces a few pixels apart that the joining put together, parted again where their
        depths differ by more than ``DEPTH_GAP_M`` (or that share of the depth): a ball seen just
        behind a cube is two objects, a dark object's fragments at one depth are one. The pieces
        of ``MIN_AREA_PX / 4`` pixels or more decide the parts; smaller ones (fragments, speckle)
        go to the part nearest them in depth."""
        labels, zs = emb.labels[group], emb.z[group]
        inside = labels > 0
        labels, zs = labels[inside], zs[inside]
        order = np.lexsort((zs, labels))  # by piece, then by depth: each piece's median is its middle
        labels, zs = labels[order], zs[order]
        ids, starts, counts = np.unique(labels, return_index=True, return_counts=True)
        if len(ids) < 2:
            return [group]
        depth = (zs[starts + (counts - 1) // 2] + zs[starts + counts // 2]) / 2

        def gap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
            return np.abs(a - b) > np.maximum(DEPTH_GAP_M, DEPTH_GAP_SHARE * np.maximum(a, b))

        def parts(which: np.ndarray) -> list[np.ndarray]:
            """Indices of ``which`` in runs of depth with no gap between neighbours."""
            order = which[np.argsort(depth[which])]
            cuts = np.flatnonzero(gap(depth[order][1:], depth[order][:-1])) + 1
            return np.split(order, cuts)

        big = np.flatnonzero(counts >= MIN_AREA_PX / 4)
        found = parts(big) if len(big) else []
        centres = np.array([np.median(depth[p]) for p in found])
        loose = []
        for i in np.flatnonzero(counts < MIN_AREA_PX / 4):
            k = int(np.argmin(np.abs(centres - depth[i]))) if len(centres) else -1
            if k >= 0 and not gap(centres[k:k + 1], depth[i:i + 1])[0]:
                found[k] = np.append(found[k], i)
            else:
                loose.append(i)  # fragments at a depth no bigger piece has (a dark object's)
        if loose:
            found += parts(np.array(loose))
        if len(found) < 2:
            return [group]
        return [group & np.isin(emb.labels, ids[p]) for p in found]

    def _chosen_pieces(self, emb: RGBDEmbedding, prompt: SegmentationPrompt) -> set[int]:
        h, w = emb.shape
        chosen: set[int] = set()
        for p in prompt.points:
            if p.positive:
                piece = self._piece_near(emb, int(p.x_px), int(p.y_px))
                if piece:
                    chosen.add(piece)
        for s in prompt.strokes:
            if s.positive:
                region = stroke_mask(s.points_px, (h, w), s.kind == "lasso")
                under = self._pieces_under(emb, region)
                if s.kind == "lasso":  # the pieces mostly inside the loop
                    under = {i for i in under if (region & (emb.labels == i)).sum() > 0.5 * emb.areas[i]}
                chosen |= under
        if prompt.box is not None and not chosen:
            b = prompt.box
            inside = emb.labels[int(b.y0_px):int(b.y1_px), int(b.x0_px):int(b.x1_px)]
            ids, counts = np.unique(inside[inside > 0], return_counts=True)
            if len(ids):
                chosen.add(int(ids[np.argmax(counts)]))
        return {i for i in chosen if emb.areas[i] >= MIN_AREA_PX}

    @staticmethod
    def _part_by_colour(emb: RGBDEmbedding, piece: np.ndarray, x: int, y: int) -> np.ndarray:
        """The part of ``piece`` (what the depth joined under a click at ``x, y``) of the clicked
        colour, where ``COLOUR_PART_SHARE`` of it (and ``COLOUR_PART_MIN_PX``) or more is clearly another colour (a hue
        ``HUE_APART_DEG`` away, or grey against a colour, or a colour against grey): the connected
        part of the clicked colour holding the click (or nearest it). Colours by hue and chroma
        (LAB a, b), not brightness: a box's shaded side faces are its colour. Else ``piece``."""
        ys, xs = np.nonzero(piece)
        if not len(ys) or not (ys.min() <= y <= ys.max() and xs.min() <= x <= xs.max()):
            return piece
        top, left = int(ys.min()), int(xs.min())
        box = piece[top:int(ys.max()) + 1, left:int(xs.max()) + 1]  # the piece's bounding box: the colours are read there only
        lab = emb.lab[top:top + box.shape[0], left:left + box.shape[1]]
        a, b = lab[..., 1] - 128.0, lab[..., 2] - 128.0
        cy, cx = y - top, x - left
        y0, y1, x0, x1 = max(0, cy - 3), cy + 4, max(0, cx - 3), cx + 4
        near = box[y0:y1, x0:x1]
        if not near.any():
            return piece
        ca, cb = float(np.median(a[y0:y1, x0:x1][near])), float(np.median(b[y0:y1, x0:x1][near]))
        chroma = np.hypot(a, b)
        if math.hypot(ca, cb) < GREY_CHROMA:  # the click on white, grey or black: a colour is another (well saturated: not a tinted shade)
            other = chroma > 2 * GREY_CHROMA
            same = chroma < GREY_CHROMA * 1.5
        else:
            turn = np.degrees(np.abs(np.angle(np.exp(1j * (np.arctan2(b, a) - math.atan2(cb, ca))))))
            other = (chroma < GREY_CHROMA) | (turn > HUE_APART_DEG)
            same = (chroma >= GREY_CHROMA) & (turn <= HUE_APART_DEG)
        if (box & other).sum() < max(COLOUR_PART_SHARE * box.sum(), COLOUR_PART_MIN_PX):
            return piece
        count, parts = cv2.connectedComponents((box & same).astype(np.uint8), connectivity=4)
        if count < 2:
            return piece
        if parts[cy, cx]:
            k = int(parts[cy, cx])
        else:
            py, px = np.nonzero(parts)
            nearest = int(np.argmin((py - cy) ** 2 + (px - cx) ** 2))
            k = int(parts[py[nearest], px[nearest]])
        part = np.zeros_like(piece)
        part[top:top + box.shape[0], left:left + box.shape[1]] = parts == k
        return part if part.sum() >= MIN_AREA_PX else piece

    @staticmethod
    def _grow_by_colour(emb: RGBDEmbedding, x: int, y: int) -> np.ndarray:
        """A colour-similar region from the click over pixels not known to be the support plane,
        with the depth pieces it touches (for objects whose depth is mostly missing). Two floods,
        united: within a fixed range of the clicked colour (flat faces of a box), and from
        neighbour to neighbour (the smooth shading of a ball)."""
        h, w = emb.shape
        on_plane = emb.valid & (np.nan_to_num(emb.height, nan=1.0) < MIN_HEIGHT_M / 2)
        if on_plane[y, x]:
            return np.zeros((h, w), bool)
        blocked = on_plane | emb.edges & emb.valid & (np.nan_to_num(emb.height) < MIN_HEIGHT_M)
        lab = np.ascontiguousarray(emb.lab)
        region = np.zeros((h, w), bool)
        for tolerance, flags in ((14.0, cv2.FLOODFILL_FIXED_RANGE), (5.0, 0)):
            flood = np.zeros((h + 2, w + 2), np.uint8)
            flood[1:-1, 1:-1] = blocked
            cv2.floodFill(lab, flood, (x, y), 0, (tolerance,) * 3, (tolerance,) * 3, flags=4 | cv2.FLOODFILL_MASK_ONLY | flags | (255 << 8))
            grown = flood[1:-1, 1:-1] == 255
            if grown.sum() <= 0.25 * h * w:  # a flood into the background is no object: drop it
                region |= grown
        touched = {int(i) for i in np.unique(emb.labels[region]) if i}
        return region | np.isin(emb.labels, list(touched))

    @staticmethod
    def _pieces_under(emb: RGBDEmbedding, region: np.ndarray) -> set[int]:
        return {int(i) for i in np.unique(emb.labels[region]) if i}

    @staticmethod
    def _piece_near(emb: RGBDEmbedding, x: int, y: int, radius: int = 12) -> int:
        """The piece under the click, or the nearest within ``radius`` px (a click on an edge or a hole)."""
        if emb.labels[y, x]:
            return int(emb.labels[y, x])
        h, w = emb.shape
        y0, y1, x0, x1 = max(0, y - radius), min(h, y + radius + 1), max(0, x - radius), min(w, x + radius + 1)
        window = emb.labels[y0:y1, x0:x1]
        ys, xs = np.nonzero(window)
        if not len(ys):
            return 0
        k = np.argmin((ys + y0 - y) ** 2 + (xs + x0 - x) ** 2)
        return int(window[ys[k], xs[k]])

    @staticmethod
    def _close_holes(emb: RGBDEmbedding, mask: np.ndarray) -> np.ndarray:
        """Add the pixels the depth missed (edges, dark spots) that touch the mask and look like it,
        then fill enclosed holes (not what lies between the mask and the image's border: the
        neighbour beside an object at the edge of the view)."""
        m8 = mask.astype(np.uint8)
        ring = cv2.dilate(m8, np.ones((7, 7), np.uint8)).astype(bool) & ~mask
        unknown = ring & (~emb.valid | emb.edges | (emb.height > MIN_HEIGHT_M / 2))
        if mask.any() and unknown.any():
            mean = emb.lab[mask].mean(axis=0)
            spread = max(float(np.linalg.norm(emb.lab[mask] - mean, axis=1).mean()) * 2.0, 12.0)
            similar = np.linalg.norm(emb.lab[unknown] - mean, axis=1) < spread
            grown = mask.copy()
            grown[unknown] = similar
        else:
            grown = mask.copy()
        grown = np.asarray(cv2.morphologyEx(grown.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8)), np.uint8)
        filled = np.pad(grown, 1)  # a frame of background all round: the flood reaches whatever touches the border
        flood = np.zeros((filled.shape[0] + 2, filled.shape[1] + 2), np.uint8)
        cv2.floodFill(filled, flood, (0, 0), 1)
        return (grown | (1 - filled[1:-1, 1:-1])).astype(bool)
