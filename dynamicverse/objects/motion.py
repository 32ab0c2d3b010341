"""Offline motion segmentation into objects: residual motion against the rigid background,
grouped by coherence over space and time, scored, and only confident objects kept.

The epipolar dynamic masks that the reconstruction uses to keep movers out of its fits are
built to be generous, not to delimit objects: on real video they cover rippling water,
parallax edges and flow noise as much as the mover (DAVIS 2016: IoU 0.04-0.31 with the
annotated object), and tracking their connected regions gives one "object" per fragment (150
on a 60-frame clip of one dog). :func:`motion_objects` finds objects instead:

1. **Residual motion** (:func:`background_residual`): per frame pair, the rigid background's
   flow is modelled by a homography fitted with RANSAC to the flow on a grid (the image motion
   of a distant or planar background under any camera rotation and moderate translation);
   the residual flow ``flow - background flow`` (median filtered, 5 x 5) is what the rigid
   background does not explain. Each frame gets the residual to the next frame and to the
   previous one; its motion magnitude is the smaller of the two, so the occlusion halo that
   forward flow drags ahead of a mover (and backward flow behind it) is not counted.
2. **Candidate parts per frame** (:func:`frame_parts`): connected regions above a low threshold
   ``max(low_px, low_frac * q)``, ``q`` the frame's 99.5th percentile of the magnitude, that
   hold at least ``min_part_px`` seed pixels above ``max(high_px, high_frac * q)`` (hysteresis);
   inside a region only pixels whose residual vectors (forward and backward) lie within
   ``coherence`` x its length of the motion the seeds predict there are kept (the seeds'
   residual spread by a Gaussian of ``local_px``, normalised convolution: a mover's pixels move
   like the seeds next to them, even a non-rigid one; water ripples and noise point anywhere);
   parts closer than ``merge_px`` whose median residual vectors agree are one part (an object
   split by a thin occluder or a textureless patch).
3. **Objects over time**: a part of frame ``t`` carried into frame ``t - 1`` by the backward
   flow links to the part there that it overlaps for at least ``min_overlap`` of the smaller
   of the two, when their residual vectors agree; linked parts are one object (union-find over
   the whole video, so fragments that split and rejoin stay one object).
4. **Confidence**: ``persistence x area x motion``, each in [0, 1]: the frames the object is
   seen in over ``persistence_frac x T``, its median area over ``min_area_frac`` of the image,
   its median residual magnitude over ``2 x high_px``. Objects seen in fewer than
   ``min_track_frames`` frames or with a confidence under ``min_confidence`` are not objects.
5. **Masks from appearance** (``refine``, when the frames are given): each kept object's mask
   is refined from the frames' colour (:mod:`dynamicverse.objects.refine`: a colour model of
   the object against a ring around it over the whole video, the motion evidence, a guided
   filter), which cuts what moves with the object but does not look like it and fills the parts
   of it that move little.

Everything is deterministic (RANSAC seeded per frame). Conventions: flow (H, W, 2) ``(du, dv)``
pixels, ``uv_t2 = uv_t + flow[v, u]``; masks (H, W) in each frame's pixels.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from dynamicverse.errors import SchemaError
from dynamicverse.objects.motion_config import MotionConfig
from dynamicverse.objects.refine import flow_consistency, refine_instances
from dynamicverse.reconstruction.state import FlowProvider

__all__ = ["MotionObject", "background_residual", "frame_parts", "motion_objects"]


def _within_epipolar_distance(res: np.ndarray, flow: np.ndarray, sample_step: int, seed: int) -> np.ndarray:
    """``res`` (H, W, 2) shortened, where the flow has parallax that a fundamental matrix
    explains (:func:`~dynamicverse.reconstruction.masking.fit_pair` finds one), to at most
    sqrt(2) x each pixel's Sampson distance from its epipolar line: a static point seen from a
    translating camera moves along its epipolar line, off the homography."""
    from dynamicverse.reconstruction.masking import fit_pair, sampson_error_map

    fit = fit_pair(flow, sample_step=sample_step, seed=seed)
    if fit.F is None:
        return res
    allowed = np.sqrt(2.0) * sampson_error_map(fit.F, flow)
    length = np.linalg.norm(res, axis=-1)
    scale = np.where(length > allowed, np.nan_to_num(allowed, posinf=np.inf) / np.maximum(length, 1e-9), 1.0)
    return (res * np.minimum(scale, 1.0)[..., None]).astype(np.float32)


def background_residual(flow: np.ndarray, *, sample_step: int = 8, ransac_threshold_px: float = 1.0, seed: int = 0,
                        epipolar: bool = False) -> np.ndarray:
    """(H, W, 2) float32 residual flow: ``flow`` (H, W, 2) minus the flow of a homography fitted
    to it with RANSAC (grid samples every ``sample_step`` pixels, inlier threshold
    ``ransac_threshold_px``), median filtered 5 x 5. Non-finite flow counts as zero residual;
    too few samples or a failed fit fall back to the median flow (a pure translation). With
    ``epipolar`` the residual is also shortened to what the two-view epipolar geometry leaves
    unexplained, where there is one (:func:`_within_epipolar_distance`)."""
    flow = np.asarray(flow, dtype=np.float32)
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise SchemaError(f"expected flow of shape (H, W, 2), got {flow.shape}", field="flow")
    H, W = flow.shape[:2]
    finite = np.isfinite(flow).all(axis=-1)
    flow = np.where(finite[..., None], flow, 0.0).astype(np.float32)
    step = max(1, int(sample_step))
    vv, uu = np.mgrid[step // 2 : H : step, step // 2 : W : step]
    keep = finite[vv, uu].ravel()
    p1 = np.stack([uu, vv], axis=-1).reshape(-1, 2).astype(np.float32)[keep]
    p2 = p1 + flow[vv, uu].reshape(-1, 2)[keep]
    hom = None
    if len(p1) >= 16:
        cv2.setRNGSeed(int(seed))
        hom, _ = cv2.findHomography(p1, p2, cv2.RANSAC, float(ransac_threshold_px), maxIters=2000, confidence=0.999)
    if hom is None or not np.isfinite(hom).all():
        background = np.broadcast_to(np.median(flow[finite], axis=0) if finite.any() else np.zeros(2, np.float32), flow.shape)
    else:
        u = np.arange(W, dtype=np.float32)[None, :]
        v = np.arange(H, dtype=np.float32)[:, None]
        h = hom.astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            z = h[2, 0] * u + h[2, 1] * v + h[2, 2]
            background = np.stack([(h[0, 0] * u + h[0, 1] * v + h[0, 2]) / z - u, (h[1, 0] * u + h[1, 1] * v + h[1, 2]) / z - v], axis=-1)
    res = np.where(np.isfinite(background), flow - background, 0.0).astype(np.float32)
    res[~finite] = 0.0
    if epipolar:
        res = _within_epipolar_distance(res, flow, sample_step, seed)
    return np.stack([cv2.medianBlur(np.ascontiguousarray(res[..., i]), 5) for i in range(2)], axis=-1)


@dataclass
class _Part:
    """A candidate part of one frame: its pixels and its motion."""

    t: int
    pixels: np.ndarray
    """(N,) int64 flat indices of its pixels in the (H, W) frame."""
    forward: np.ndarray | None
    """(2,) median residual flow to the next frame, pixels (None in the last frame)."""
    backward: np.ndarray | None
    """(2,) median residual flow to the previous frame, pixels (None in the first frame)."""
    magnitude: float
    """Median residual magnitude of its pixels, pixels."""


def _parts_agree(a: _Part, b: _Part, coherence: float) -> bool:
    """Whether two parts of consecutive frames move alike: their forward residuals, else their
    backward ones, else one's backward against the other's reversed forward."""
    if a.forward is not None and b.forward is not None:
        return _agree(a.forward, b.forward, coherence)
    if a.backward is not None and b.backward is not None:
        return _agree(a.backward, b.backward, coherence)
    x, y = (a.backward, b.forward) if a.backward is not None else (b.backward, a.forward)
    return _agree(x, -y, coherence)


def _agree(a: np.ndarray, b: np.ndarray, coherence: float) -> bool:
    """True when two median residual vectors agree within ``coherence`` of the longer one
    (plus half a pixel of flow noise)."""
    return float(np.linalg.norm(a - b)) <= coherence * max(float(np.linalg.norm(a)), float(np.linalg.norm(b))) + 0.5


def frame_parts(
    forward: np.ndarray | None,
    backward: np.ndarray | None,
    config: MotionConfig | None = None,
) -> tuple[list[np.ndarray], list[np.ndarray], list[float], np.ndarray]:
    """Candidate moving parts of one frame from its residual flows (module docstring, step 2).

    Args:
        forward, backward: (H, W, 2) residual flow to the next / previous frame
            (:func:`background_residual`), either None at the ends of the video (not both).
        config: the thresholds (:class:`MotionConfig`: ``high_px``, ``low_px``, ``high_frac``,
            ``low_frac``, ``coherence``, ``min_part_px``, ``merge_px``, ``local_px``).

    Returns:
        ``(masks, vectors, magnitudes, residual)``: one (H, W) bool mask, median residual
        vector ((2,) or (4,) forward then backward) and median magnitude (pixels) per part, in
        raster order of their first pixel, and the frame's (H, W) residual magnitude.
    """
    c = config or MotionConfig()
    high_px, low_px, high_frac, low_frac = c.high_px, c.low_px, c.high_frac, c.low_frac
    coherence, min_part_px, merge_px, local_px = c.coherence, c.min_part_px, c.merge_px, c.local_px
    fields = [r for r in (forward, backward) if r is not None]
    if not fields:
        raise ValueError("frame_parts needs a forward or a backward residual")
    mag = np.min([np.linalg.norm(r, axis=-1) for r in fields], axis=0)
    q = float(np.quantile(mag, 0.995))
    high, low = max(high_px, high_frac * q), max(low_px, low_frac * q)
    count, labels, stats, _ = cv2.connectedComponentsWithStats((mag > low).astype(np.uint8), connectivity=8)
    strong = mag > high
    kept = np.zeros(mag.shape, dtype=bool)
    vectors_of: dict[int, np.ndarray] = {}
    for k in range(1, count):
        if stats[k, cv2.CC_STAT_AREA] < min_part_px:
            continue
        x, y, w, h = (int(stats[k, i]) for i in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH, cv2.CC_STAT_HEIGHT))
        box = (slice(y, y + h), slice(x, x + w))
        region = labels[box] == k
        seeds = region & strong[box]
        if np.count_nonzero(seeds) < min_part_px:
            continue
        ok = region.copy()
        for r in fields:
            if local_px:
                # the seeds' residual spread over the region by normalised convolution: the
                # motion expected at each pixel from the seeds near it (non-rigid movers)
                weight = cv2.GaussianBlur(seeds.astype(np.float32), (0, 0), local_px)
                expected = np.stack([cv2.GaussianBlur(np.where(seeds, r[box][..., i], 0).astype(np.float32), (0, 0), local_px) for i in range(2)], -1)
                expected /= np.maximum(weight, 1e-6)[..., None]
                ok &= (weight > 1e-3) & (np.linalg.norm(r[box] - expected, axis=-1) <= coherence * np.linalg.norm(expected, axis=-1))
            else:
                med = np.median(r[box][seeds], axis=0)
                ok &= np.linalg.norm(r[box] - med, axis=-1) <= coherence * max(float(np.linalg.norm(med)), 1e-6)
        if np.count_nonzero(ok) >= min_part_px:
            kept[box] |= ok
    # parts: connected regions of what was kept, joined when close (merge_px) and moving alike
    count, labels, stats, _ = cv2.connectedComponentsWithStats(kept.astype(np.uint8), connectivity=8)
    pieces = [k for k in range(1, count) if stats[k, cv2.CC_STAT_AREA] >= min_part_px]
    for k in pieces:
        vectors_of[k] = np.concatenate([np.median(r[labels == k], axis=0) for r in fields])
    if merge_px > 0 and len(pieces) > 1:
        size = 2 * int(merge_px) + 1
        near = cv2.dilate(kept.astype(np.uint8), np.ones((size, size), np.uint8))
        _, groups = cv2.connectedComponents(near, connectivity=8)
        parent = {k: k for k in pieces}

        def find(k: int) -> int:
            while parent[k] != k:
                parent[k] = parent[parent[k]]
                k = parent[k]
            return k

        by_group: dict[int, list[int]] = {}
        for k in pieces:
            v, u = np.argwhere(labels == k)[0]
            by_group.setdefault(int(groups[v, u]), []).append(k)
        for members in by_group.values():
            for i, a in enumerate(members):
                for b in members[i + 1 :]:
                    if _agree(vectors_of[a], vectors_of[b], coherence):
                        parent[find(b)] = find(a)
        joined: dict[int, list[int]] = {}
        for k in pieces:
            joined.setdefault(find(k), []).append(k)
        groups_of_parts = list(joined.values())
    else:
        groups_of_parts = [[k] for k in pieces]
    masks, vectors, magnitudes = [], [], []
    for members in groups_of_parts:
        mask = np.isin(labels, members)
        masks.append(mask)
        vectors.append(np.concatenate([np.median(r[mask], axis=0) for r in fields]))
        magnitudes.append(float(np.median(mag[mask])))
    order = sorted(range(len(masks)), key=lambda i: int(np.flatnonzero(masks[i].ravel())[0]))
    return [masks[i] for i in order], [vectors[i] for i in order], [magnitudes[i] for i in order], mag


@dataclass
class MotionObject:
    """An object found by :func:`motion_objects` (before the confidence cut, for inspection)."""

    frames: list[int]
    """Curated frames the object is seen in, ascending."""
    area: float
    """Median fraction of the image it covers in those frames."""
    magnitude: float
    """Median over its frames of its median residual motion, pixels."""
    confidence: float
    """``persistence x area x motion``, in [0, 1] (module docstring, step 4)."""
    parts: list[int] = field(default_factory=list, repr=False)


def _widening_residual(flow, sized, t: int, direction: int, T: int, target_px: float, max_gap: int, seed: int, first=None, epipolar: bool = False):
    """``(residual (H, W, 2), gap)``: :func:`background_residual` of the flow from frame ``t`` to
    ``t + direction * gap``, the gap doubling from 1 while the residual's 99.5th percentile
    magnitude stays under ``target_px`` (slow movers), up to ``max_gap`` frames and the video's
    ends; ``(None, 0)`` when ``t + direction`` is outside the video. ``first``: the sized flow
    at gap 1 when already at hand."""
    gap, best = 1, (None, 0)
    while 0 <= t + direction * gap < T and gap <= max_gap:
        f = first if gap == 1 and first is not None else sized(flow(t, t + direction * gap))
        residual = background_residual(f, seed=seed + t, epipolar=epipolar)
        best = (residual, gap)
        if float(np.quantile(np.linalg.norm(residual, axis=-1), 0.995)) >= target_px:
            break
        gap *= 2
    return best


def _carry(memory: np.ndarray, age: np.ndarray, back: np.ndarray, max_missing: int, grid: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The previous frame's ``memory`` (H, W) int32 part labels (0 = none) and their ``age``
    (frames since seen) looked up along the backward flow ``back`` (H, W, 2) of this frame:
    each pixel takes the label at ``uv + back[v, u]`` in the previous frame, one frame older;
    labels older than ``max_missing`` are forgotten; ``grid`` is ``np.mgrid[:H, :W]`` (v, u)."""
    H, W = memory.shape
    v, u = grid
    b = np.where(np.isfinite(back), back, np.inf)
    ut = np.rint(u + b[..., 0])
    vt = np.rint(v + b[..., 1])
    inside = (ut >= 0) & (ut < W) & (vt >= 0) & (vt < H)
    ut = np.where(inside, ut, 0).astype(np.int64)
    vt = np.where(inside, vt, 0).astype(np.int64)
    carried = np.where(inside, memory[vt, ut], 0)
    older = np.where(inside, age[vt, ut], 0) + 1
    carried[older > max_missing + 1] = 0
    return carried.astype(np.int32), older.astype(np.int32)


def _links(mask: np.ndarray, reach: np.ndarray, sizes: np.ndarray, min_overlap: float) -> list[int]:
    """Labels of ``reach`` (H, W) int32 (0 = none; ``sizes[label]`` its pixels before any
    dilation) that cover at least ``min_overlap`` of the smaller of ``mask`` and that label."""
    hit = reach[mask]
    labels, counts = np.unique(hit[hit > 0], return_counts=True)
    n = int(mask.sum())
    return [int(a) for a, c in zip(labels, counts) if c >= min_overlap * min(n, int(sizes[a]))]


def motion_objects(
    flow: FlowProvider,
    shape: tuple[int, int, int],
    config: MotionConfig | None = None,
    *,
    min_track_frames: int = 3,
    seed: int = 0,
    frames: np.ndarray | None = None,
) -> tuple[np.ndarray, list[MotionObject]]:
    """Moving objects of a video from its optical flow (module docstring).

    Args:
        flow: ``flow(t, t2) -> (H, W, 2)`` forward flow in pixels; asked for ``(t, t + 1)`` and
            ``(t, t - 1)`` of every frame (a :class:`~dynamicverse.models.FlowCache` computes
            each once).
        shape: ``(T, H, W)`` of the video.
        config: the grouping's settings (:class:`MotionConfig`, every length in pixels of the
            flow resized to ``work_side``; the instance masks are resized back, nearest, or
            their refinement's scores, bilinear).
        min_track_frames: objects seen in fewer frames are dropped (at most T is required).
        seed: RANSAC seed (frame pair ``t`` uses ``seed + t``).
        frames: (T, H, W, 3) uint8 RGB frames of the video: with ``config.refine`` each kept
            object's mask is refined from their colour (step 5,
            :func:`~dynamicverse.objects.refine.refine_instances`); None: the grouping's masks.

    Returns:
        ``(instance (T, H, W) uint16, objects)``: the kept objects numbered ``1..N`` in the
        order they first appear (raster order of their first pixel in their first frame), and
        every candidate object with its confidence, kept ones first in id order, then the
        dropped ones by decreasing confidence.
    """
    c = config or MotionConfig()
    work_side, target_px, max_gap, epipolar, max_missing = c.work_side, c.target_px, c.max_gap, c.epipolar, c.max_missing
    link_px, min_overlap, link_coherence = c.link_px, c.min_overlap, c.link_coherence
    T, H0, W0 = (int(n) for n in shape)
    if T < 2:
        return np.zeros((T, H0, W0), dtype=np.uint16), []
    s = 1.0 if work_side is None else int(work_side) / max(H0, W0)
    H, W = max(1, round(H0 * s)), max(1, round(W0 * s))

    def sized(f: np.ndarray) -> np.ndarray:
        f = np.asarray(f, dtype=np.float32)
        if (H, W) == (H0, W0):
            return f
        interpolation = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
        return cv2.resize(f, (W, H), interpolation=interpolation) * np.float32(W / W0)

    grid = np.mgrid[:H, :W]
    parts: list[_Part] = []
    parent: list[int] = []

    def find(k: int) -> int:
        while parent[k] != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k

    memory = np.zeros((H, W), dtype=np.int32)  # part index + 1 last seen at each pixel, in this frame
    age = np.zeros((H, W), dtype=np.int32)
    refine = c.refine and frames is not None
    small = _frames_at(frames, (T, H0, W0), (W, H)) if refine else None
    residuals = np.zeros((T, H, W), np.float32) if refine else None
    consistency = np.full((T, H, W), np.inf, np.float32) if refine else None
    previous_forward = None
    for t in range(T):
        back_flow = sized(flow(t, t - 1)) if t > 0 else None
        forward_flow = sized(flow(t, t + 1)) if t < T - 1 else None
        forward, gf = _widening_residual(flow, sized, t, +1, T, target_px, max_gap, seed, first=forward_flow, epipolar=epipolar)
        backward, gb = _widening_residual(flow, sized, t, -1, T, target_px, max_gap, seed, first=back_flow, epipolar=epipolar)
        masks, vectors, magnitudes, residual = frame_parts(forward, backward, c)
        if refine:
            residuals[t] = residual
            if back_flow is not None:  # the pair (t - 1, t) both ways: each frame's error, the smaller of its two pairs
                consistency[t] = flow_consistency(back_flow, previous_forward)
                consistency[t - 1] = np.minimum(consistency[t - 1], flow_consistency(previous_forward, back_flow))
            previous_forward = forward_flow
        reach = np.zeros((H, W), dtype=np.int32)
        if back_flow is not None:
            memory, age = _carry(memory, age, back_flow, max_missing, grid)
            sizes = np.bincount(memory.ravel(), minlength=len(parts) + 1)
            reach = memory.copy()
            if link_px > 0 and memory.any():
                size = 2 * int(link_px) + 1
                reach = cv2.dilate(memory.astype(np.float32), np.ones((size, size), np.uint8)).astype(np.int32)  # exact below 2**24 parts
        for mask, vector, magnitude in zip(masks, vectors, magnitudes):
            k = len(parts)
            fwd = vector[:2] / gf if forward is not None else None  # per frame, to compare across gaps
            bwd = vector[-2:] / gb if backward is not None else None
            parts.append(_Part(t, np.flatnonzero(mask.ravel()), fwd, bwd, magnitude))
            parent.append(k)
            if reach.any():
                for label in _links(mask, reach, sizes, min_overlap):
                    other = label - 1
                    if link_coherence is None or parts[other].t < t - 1 or _parts_agree(parts[k], parts[other], link_coherence):
                        parent[find(k)] = find(other)
            memory[mask], age[mask] = k + 1, 0
    instance, objects = _objects(parts, find, (T, H, W), min_track_frames, c.persistence_frac, c.min_area_frac, c.min_confidence, c.high_px)
    if refine:
        return refine_instances(instance, small, residuals, consistency, (H0, W0), c), objects
    if (H, W) != (H0, W0):
        instance = np.stack([cv2.resize(m, (W0, H0), interpolation=cv2.INTER_NEAREST) for m in instance])
    return instance, objects


def _frames_at(frames: np.ndarray, shape: tuple[int, int, int], size: tuple[int, int]) -> np.ndarray:
    """(T, h, w, 3) uint8: ``frames`` (T, H, W, 3) uint8 RGB, checked against the video's
    ``shape`` (T, H, W), resized to ``size`` ``(w, h)`` (area averaging)."""
    frames = np.asarray(frames)
    if frames.shape != (*shape, 3) or frames.dtype != np.uint8:
        raise SchemaError(f"expected frames of shape {(*shape, 3)} uint8 for the refinement, got {frames.dtype} {frames.shape}", field="frames")
    if frames.shape[1:3] == (size[1], size[0]):
        return frames
    return np.stack([cv2.resize(f, size, interpolation=cv2.INTER_AREA) for f in frames])


def _objects(parts, find, shape, min_track_frames, persistence_frac, min_area_frac, min_confidence, high_px):
    T, H, W = shape
    groups: dict[int, list[int]] = {}
    for k in range(len(parts)):
        groups.setdefault(find(k), []).append(k)
    candidates: list[MotionObject] = []
    for members in groups.values():
        per_frame: dict[int, list[int]] = {}
        for k in members:
            per_frame.setdefault(parts[k].t, []).append(k)
        frames = sorted(per_frame)
        areas = [sum(parts[k].pixels.size for k in per_frame[t]) / (H * W) for t in frames]
        magnitude = float(np.median([max(parts[k].magnitude for k in per_frame[t]) for t in frames]))
        area = float(np.median(areas))
        confidence = min(1.0, len(frames) / max(1.0, persistence_frac * T)) * min(1.0, area / min_area_frac) * min(1.0, magnitude / (2 * high_px))
        candidates.append(MotionObject(frames, area, magnitude, float(confidence), sorted(members)))
    need = min(int(min_track_frames), T)
    kept = [c for c in candidates if len(c.frames) >= need and c.confidence >= min_confidence]
    first = {id(c): (c.frames[0], int(parts[c.parts[0]].pixels[0])) for c in kept}
    kept.sort(key=lambda c: first[id(c)])
    dropped = sorted((c for c in candidates if not any(c is k for k in kept)), key=lambda c: -c.confidence)
    instance = np.zeros((T, H * W), dtype=np.uint16)
    for i, obj in enumerate(kept, start=1):
        for k in obj.parts:
            instance[parts[k].t, parts[k].pixels] = i
    return instance.reshape(shape), kept + dropped
