"""Appearance refinement of the motion objects' masks (:mod:`dynamicverse.objects.motion`, step 5).

The motion grouping decides *which* objects there are; its masks delimit them poorly on real
video: the residual is smoothed (a 5 x 5 median, the seeds' Gaussian spread) and what moves with
a mover spills into its mask (a swan's reflection and wake, a surfer's spray), while parts of a
non-rigid mover that move little are left out (a dancer's limbs). Each object's mask is refined
from the frames, per object, on the grouping's working size:

1. **Motion evidence** per frame: the mask times ``min(1, r / (refine_motion_frac x m))``,
   ``r`` the residual magnitude, ``m`` its median over the object's pixels in that frame (what
   moves less than the object's own pixels does is less likely to be it).
2. **Colour model over the whole video**: a joint RGB histogram (``BINS`` per channel) of the
   object's pixels in every frame it is seen in, against one of a ring around it (its mask
   dilated by ``refine_ring_px``, minus the mask); each object pixel counts with its motion
   evidence times ``exp(-(e / refine_consistency_px)^2)``, ``e`` the forward-backward error
   of the flow there (pixels; spray and water change from frame to frame and their flow does
   not come back, a mover's does). ``P(object | colour)`` of the two (Laplace-smoothed)
   histograms.
3. **Score** ``(1 - w) x motion + w x P(object | colour)``, ``w`` = ``refine_colour_weight``,
   inside the ring, edge-aware smoothed by a colour guided filter (He et al. 2013) of radius
   ``refine_radius_px`` on the frame; the object is where the score exceeds 0.5. Steps 2-3 run
   ``refine_iterations`` times, the colour model learnt again from the refined mask and its
   ring (the motion evidence stays the grouping's).
4. **The most stable cut** (:func:`stable_cut`): the last round's scores are cut at the
   threshold in ``[0.5, refine_max_cut]`` (steps of ``CUT_STEP``) where the object's area over
   the whole video shrinks least per step, a plateau between the object's own scores and those
   of what spills into it (a wake or spray that moves with it and looks a little like it);
   where the area shrinks least at an end of the range there is no plateau and the cut is 0.5.

Several objects: each pixel goes to the object whose score is highest over its cut. The score
is resized back to the video's size (bilinear) before the cut, so the boundary is not the
working size's staircase. Deterministic. Conventions: frames (T, H, W, 3) uint8 RGB; masks and
maps (T, H, W) in each frame's pixels; flow (H, W, 2) ``(du, dv)`` pixels.
"""

from __future__ import annotations

import cv2
import numpy as np

from dynamicverse.objects.motion_config import MotionConfig

__all__ = ["colour_codes", "colour_posterior", "flow_consistency", "guided_filter", "refine_instances", "stable_cut"]

#: Histogram bins per RGB channel of the colour model.
BINS = 16
#: Regularisation of the guided filter (image in [0, 1]).
GUIDED_EPS = 1e-3
#: Step of the thresholds :func:`stable_cut` tries.
CUT_STEP = 0.025


def flow_consistency(forward: np.ndarray, backward: np.ndarray) -> np.ndarray:
    """(H, W) float32 forward-backward error, pixels: ``|f(x) + b(x + f(x))|`` for the flow
    ``forward`` (H, W, 2) from frame ``t`` to ``t2`` and ``backward`` (H, W, 2) from ``t2`` to
    ``t``, in frame ``t``'s pixels (``backward`` sampled bilinearly, replicated at the border;
    non-finite forward flow gives an infinite error, non-finite backward flow counts as 0)."""
    H, W = forward.shape[:2]
    v, u = np.mgrid[:H, :W].astype(np.float32)
    finite = np.isfinite(forward).all(axis=-1)
    f = np.where(finite[..., None], forward, 0.0).astype(np.float32)
    b = np.nan_to_num(backward.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    carried = cv2.remap(b, u + f[..., 0], v + f[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.where(finite, np.linalg.norm(f + carried, axis=-1), np.inf).astype(np.float32)


def guided_filter(image: np.ndarray, p: np.ndarray, radius: int, eps: float = GUIDED_EPS) -> np.ndarray:
    """(h, w) float32: ``p`` (h, w) smoothed by the colour guided filter of ``image`` (h, w, 3)
    float32 in [0, 1] (He, Sun and Tang, "Guided Image Filtering", 2013): locally an affine
    function of the image's colour, so edges of ``p`` that follow the image's edges stay sharp;
    windows of ``2 radius + 1`` pixels, ``eps`` the regularisation."""
    size = (2 * int(radius) + 1,) * 2

    def box(x: np.ndarray) -> np.ndarray:
        return cv2.boxFilter(x, -1, size, borderType=cv2.BORDER_REFLECT)

    image, p = image.astype(np.float32), p.astype(np.float32)
    mean_i, mean_p = box(image), box(p)
    cov = box(image * p[..., None]) - mean_i * mean_p[..., None]
    var = {}
    for i in range(3):
        for j in range(i, 3):
            var[i, j] = box(image[..., i] * image[..., j]) - mean_i[..., i] * mean_i[..., j] + (np.float32(eps) if i == j else 0)
    a = _solve_symmetric3(var, cov)
    b = mean_p - np.einsum("hwc,hwc->hw", a, mean_i)
    return (np.einsum("hwc,hwc->hw", box(a), image) + box(b)).astype(np.float32)


def _solve_symmetric3(m: dict, y: np.ndarray) -> np.ndarray:
    """(h, w, 3): per pixel the solution ``x`` of ``M x = y`` for the symmetric positive
    definite 3 x 3 ``M`` given by its upper entries ``m[i, j]`` (h, w) and ``y`` (h, w, 3), by
    the adjugate (a batched ``np.linalg.solve`` is ten times slower)."""
    a, b, c, d, e, f = m[0, 0], m[0, 1], m[0, 2], m[1, 1], m[1, 2], m[2, 2]
    i00, i01, i02 = d * f - e * e, c * e - b * f, b * e - c * d
    i11, i12, i22 = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * i00 + b * i01 + c * i02
    y0, y1, y2 = y[..., 0], y[..., 1], y[..., 2]
    return np.stack([i00 * y0 + i01 * y1 + i02 * y2, i01 * y0 + i11 * y1 + i12 * y2, i02 * y0 + i12 * y1 + i22 * y2], axis=-1) / det[..., None]


def colour_codes(frames: np.ndarray) -> np.ndarray:
    """(T, H, W) int32 joint RGB histogram bin of every pixel of ``frames`` (T, H, W, 3) uint8."""
    q = ((frames.astype(np.uint16) * BINS) >> 8).astype(np.int32)
    return (q[..., 0] * BINS + q[..., 1]) * BINS + q[..., 2]


def colour_posterior(codes: np.ndarray, masks: np.ndarray, rings: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """(BINS**3,) float32 ``P(object | colour bin)`` from the object's pixels ``masks`` (T, H, W)
    bool, each weighted by ``weights`` (T, H, W) (None: 1), against the ring's pixels ``rings``
    (T, H, W) bool, over the whole video; ``codes`` (T, H, W) from :func:`colour_codes`. Each
    histogram is Laplace-smoothed and normalised, so the two count alike whatever their sizes."""
    n = BINS**3
    inside = np.bincount(codes[masks], weights=None if weights is None else weights[masks], minlength=n)
    outside = np.bincount(codes[rings], minlength=n).astype(np.float64)
    p_in = (inside + 1.0) / (inside.sum() + n)
    p_out = (outside + 1.0) / (outside.sum() + n)
    return (p_in / (p_in + p_out)).astype(np.float32)


def _object_scores(frames, codes, masks, magnitude, consistency, c: MotionConfig) -> list[tuple[tuple[slice, slice], np.ndarray] | None]:
    """Per frame, ``(box, score)`` of one object (module docstring, steps 1-3): its score in the
    bounding box of its ring (grown by the filter's radius), or None where it is not seen."""
    T = len(masks)
    size = 2 * int(c.refine_ring_px) + 1
    ring_kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))
    H, W = masks.shape[1:]
    motion = np.zeros(masks.shape, np.float32)
    for t in range(T):
        if masks[t].any():
            m = float(np.median(magnitude[t][masks[t]]))
            motion[t] = masks[t] * np.clip(magnitude[t] / max(c.refine_motion_frac * m, 1e-6), 0.0, 1.0)
    weights = motion * np.exp(-np.square(consistency / c.refine_consistency_px)).astype(np.float32)
    current = masks
    for _ in range(int(c.refine_iterations)):
        zones = np.stack([cv2.dilate(m.astype(np.uint8), ring_kernel).astype(bool) if m.any() else m for m in current])
        posterior = colour_posterior(codes, current, zones & ~current, weights)
        scores: list = []
        refined = np.zeros_like(masks)
        for t in range(T):
            if not masks[t].any():
                scores.append(None)
                continue
            v, u = np.nonzero(zones[t])
            r = int(c.refine_radius_px)
            box = (slice(max(v.min() - r, 0), min(v.max() + r + 1, H)), slice(max(u.min() - r, 0), min(u.max() + r + 1, W)))
            zone = zones[t][box]
            score = np.where(zone, (1 - c.refine_colour_weight) * motion[t][box] + c.refine_colour_weight * posterior[codes[t][box]], 0.0)
            if r > 0:
                score = guided_filter(frames[t][box].astype(np.float32) / 255.0, score, r)
            score = np.where(zone, score, 0.0).astype(np.float32)
            scores.append((box, score))
            refined[t][box] = score > 0.5
        # a frame the round emptied keeps the grouping's mask for the next round's rings
        current = np.where(refined.any(axis=(1, 2))[:, None, None], refined, masks)
    return scores


def stable_cut(scores: list[np.ndarray], highest: float) -> float:
    """The threshold in ``[0.5, highest]`` (steps of ``CUT_STEP``) where the pixels of
    ``scores`` (arrays of one object's scores, any shapes: its frames) above it are fewest to
    go per step, relative to their number: the middle of the flattest step of the area curve;
    0.5 when the flattest step is the first or the last one (no plateau inside the range) or
    the range holds fewer than three steps."""
    grid = np.arange(0.5, float(highest) + 1e-9, CUT_STEP)
    if len(grid) < 4:
        return 0.5
    values = np.sort(np.concatenate([np.ravel(s) for s in scores])) if scores else np.zeros(0)
    above = (len(values) - np.searchsorted(values, grid, side="right")).astype(np.float64)
    drop = (above[:-1] - above[1:]) / np.maximum((above[:-1] + above[1:]) / 2, 1.0)
    i = int(np.argmin(drop))
    return float((grid[i] + grid[i + 1]) / 2) if 0 < i < len(drop) - 1 else 0.5


def refine_instances(
    instance: np.ndarray,
    frames: np.ndarray,
    magnitude: np.ndarray,
    consistency: np.ndarray,
    out_size: tuple[int, int],
    config: MotionConfig | None = None,
) -> np.ndarray:
    """Refined instance masks (module docstring).

    Args:
        instance: (T, h, w) uint16 object ids 1..N of the grouping, working size.
        frames: (T, h, w, 3) uint8 RGB frames at the working size.
        magnitude: (T, h, w) residual motion magnitude (pixels) the grouping measured.
        consistency: (T, h, w) forward-backward flow error (pixels, :func:`flow_consistency`).
        out_size: ``(H, W)`` of the returned masks (the video's).
        config: the ``refine_*`` settings of :class:`MotionConfig` (lengths in pixels of the
            working size).

    Returns:
        (T, H, W) uint16 ids: every object keeps its id and the frames it is seen in (where
        its refined mask is empty, or taken by other objects, it keeps its grouping mask).
    """
    c = config or MotionConfig()
    T = len(instance)
    H, W = (int(n) for n in out_size)
    h, w = instance.shape[1:]
    codes = colour_codes(frames)
    best = np.zeros((T, H, W), np.float32)  # each pixel's highest score over its object's cut
    out = np.zeros((T, H, W), np.uint16)
    sy, sx = H / h, W / w
    for k in range(1, int(instance.max()) + 1):
        items = _object_scores(frames, codes, instance == k, magnitude, consistency, c)
        cut = stable_cut([item[1] for item in items if item is not None], c.refine_max_cut)
        for t, item in enumerate(items):
            if item is None:
                continue
            (rows, cols), score = item
            # the box in the video's pixels, the score resized onto it
            y0, y1 = int(round(rows.start * sy)), int(round(rows.stop * sy))
            x0, x1 = int(round(cols.start * sx)), int(round(cols.stop * sx))
            big = cv2.resize(score, (x1 - x0, y1 - y0), interpolation=cv2.INTER_LINEAR) - np.float32(cut)
            region = best[t, y0:y1, x0:x1]
            wins = big > region
            region[wins] = big[wins]
            out[t, y0:y1, x0:x1][wins] = k
    for t in range(T):  # an object the refinement empties in a frame keeps its grouping mask there
        for k in set(np.unique(instance[t]).tolist()) - set(np.unique(out[t]).tolist()) - {0}:
            grouped = cv2.resize((instance[t] == k).astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST).astype(bool)
            out[t][grouped & (out[t] == 0)] = k
    return out
