"""Stage 1 of dynamic bundle adjustment: dynamic masks and track labels (paper section 3.4).

The dynamic mask of frame ``t`` is the union of

- the **semantic mask** (moving-object masks from annotations or the segmentation stage),
  when given and ``MaskingConfig.use_semantic``, and
- the **epipolar (motion) mask**: dense optical flow from frame ``t`` to a partner frame
  gives one correspondence per pixel; a fundamental matrix fitted robustly to the flow of
  the pixels not already known to be dynamic explains every static pixel, so pixels whose
  Sampson distance to their epipolar line is large move on their own (Liu et al. 2023,
  "Robust dynamic radiance fields").

When the camera motion between the two frames has (almost) no translation -- a static or a
purely rotating camera -- the fundamental matrix is not defined by the flow (every
``F = [e']_x H`` fits), and the epipolar error says nothing. Such pairs are detected by
model selection against a homography (see :func:`fundamental_from_flow`) and the motion
mask falls back to the residual of the flow against that homography, which explains every
static pixel of a rotating or static camera (see :func:`epipolar_masks`).

Tracks are then labelled STATIC / DYNAMIC / DISCARDED by sampling the mask and the distance
to its boundary along each track (:func:`label_tracks`).

Conventions: OpenCV camera axes, pixel centres at integer coordinates, ``u`` = column,
``v`` = row; flow ``(H, W, 2)`` holds ``(du, dv)`` in pixels, ``uv_t2 = uv_t + flow[v, u]``.
Fundamental matrices act on homogeneous pixels ``x = (u, v, 1)`` with ``x_t2^T F x_t = 0``.
See docs/reconstruction.md, "Stage 1: dynamic masking".
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass

import cv2
import numpy as np

from dynamicverse.errors import GeometryError
from dynamicverse.reconstruction.config import MaskingConfig
from dynamicverse.reconstruction.state import DISCARDED, DYNAMIC, STATIC, FlowProvider, ReconstructionState, Tracks

__all__ = [
    "PairFit",
    "epipolar_masks",
    "fit_pair",
    "fundamental_from_flow",
    "homography_residual_map",
    "label_tracks",
    "run",
    "sampson_error_map",
]

#: Fewest sampled correspondences for a fundamental-matrix / homography fit.
MIN_POINTS = 32
_RANSAC_CONFIDENCE = 0.999
_RANSAC_ITERS = 2000


# --------------------------------------------------------------------------------------
# Two-view fits on flow
# --------------------------------------------------------------------------------------


@dataclass
class PairFit:
    """Result of :func:`fit_pair` for one flow field (frame ``t`` -> ``t2``).

    ``F`` is None when degenerate (``reason`` says why); ``H`` is the homography fitted to the
    same correspondences (None only when too few points), used by the fallback.
    """

    F: np.ndarray | None
    """(3, 3) float64 fundamental matrix, ``x_t2^T F x_t = 0`` on pixels; or None."""
    H: np.ndarray | None
    """(3, 3) float64 homography ``x_t2 ~ H x_t`` on pixels; or None."""
    inlier_ratio: float
    """Fraction of the sampled correspondences that are RANSAC inliers of ``F`` (0 if no F fit)."""
    homography_ratio: float
    """Homography inliers over fundamental inliers (both at ``ransac_threshold_px``); near 1: no parallax."""
    median_flow_px: float
    """Median flow magnitude of the sampled correspondences, pixels."""
    num_points: int
    """Number of sampled correspondences."""
    parallax_px: float = 0.0
    """75th percentile of the homography transfer error over the F inliers, pixels (0 if not fitted)."""
    reason: str = ""
    """Why ``F`` is None ("" when it is not)."""


def _sample_correspondences(
    flow: np.ndarray, exclude: np.ndarray | None, sample_step: int
) -> tuple[np.ndarray, np.ndarray]:
    """``(p1, p2)``, each (M, 2) float64 ``(u, v)``: grid pixels every ``sample_step`` pixels
    (offset half a step), minus excluded pixels, non-finite flow and targets outside the image."""
    H, W = flow.shape[:2]
    step = max(1, int(sample_step))
    vv, uu = np.mgrid[step // 2 : H : step, step // 2 : W : step]
    f = flow[vv, uu].astype(np.float64)
    keep = np.isfinite(f).all(axis=-1)
    if exclude is not None:
        keep &= ~exclude[vv, uu]
    p1 = np.stack([uu, vv], axis=-1).astype(np.float64)
    p2 = p1 + np.where(np.isfinite(f), f, 0.0)
    keep &= (p2[..., 0] >= -0.5) & (p2[..., 0] <= W - 0.5) & (p2[..., 1] >= -0.5) & (p2[..., 1] <= H - 0.5)
    return p1[keep], p2[keep]


def _check_flow(flow: np.ndarray) -> np.ndarray:
    flow = np.asarray(flow)
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise GeometryError(f"expected flow of shape (H, W, 2), got {flow.shape}", field="flow")
    return flow


def fit_pair(
    flow: np.ndarray,
    *,
    exclude: np.ndarray | None = None,
    sample_step: int = 4,
    ransac_threshold_px: float = 0.5,
    seed: int = 0,
    max_homography_ratio: float = 0.8,
    min_parallax_px: float = 0.4,
) -> PairFit:
    """Fit a fundamental matrix and a homography to the flow correspondences ``u -> u + flow``.

    Both fits use OpenCV RANSAC (``cv2.FM_RANSAC`` then ``cv2.RANSAC`` for the homography)
    with the RNG seeded by ``cv2.setRNGSeed(seed)`` right before each, so results are
    deterministic. ``F`` is declared degenerate (None) when

    - fewer than :data:`MIN_POINTS` correspondences remain ("too few points"), or
    - a homography explains nearly everything F explains: the number of homography inliers
      is at least ``max_homography_ratio`` times the number of F inliers, both at
      ``ransac_threshold_px``, or the 75th percentile of the homography transfer error over
      the F inliers is below ``min_parallax_px`` ("no parallax"). This is the case for a static camera, a
      purely rotating one, or translation too small relative to the flow noise (or a planar
      scene), where F is not determined by the data (model selection as in GRIC / ORB-SLAM
      initialisation).

    Args:
        flow: (H, W, 2) forward flow in pixels from frame t to t2.
        exclude: (H, W) bool pixels to leave out (already known dynamic), or None.
        sample_step: grid spacing of the sampled correspondences, pixels.
        ransac_threshold_px: RANSAC inlier threshold, pixels (F: distance to the epipolar
            line; H: transfer error).
        seed: RANSAC seed.
        max_homography_ratio: degeneracy threshold on homography inliers / F inliers.
        min_parallax_px: degeneracy threshold on the parallax, pixels.

    Returns:
        A :class:`PairFit`.
    """
    flow = _check_flow(flow)
    if exclude is not None:
        exclude = np.asarray(exclude, dtype=bool)
        if exclude.shape != flow.shape[:2]:
            raise GeometryError(f"expected exclude of shape {flow.shape[:2]}, got {exclude.shape}", field="exclude")
    p1, p2 = _sample_correspondences(flow, exclude, sample_step)
    n = len(p1)
    med = float(np.median(np.linalg.norm(p2 - p1, axis=1))) if n else 0.0
    if n < MIN_POINTS:
        return PairFit(None, None, 0.0, 1.0, med, n, 0.0, f"too few points ({n} < {MIN_POINTS})")
    thr = float(ransac_threshold_px)
    cv2.setRNGSeed(int(seed))
    Hm, hmask = cv2.findHomography(p1, p2, cv2.RANSAC, thr, maxIters=_RANSAC_ITERS, confidence=_RANSAC_CONFIDENCE)
    if Hm is None or not np.all(np.isfinite(Hm)):
        Hm, h_in = None, 0
    else:
        h_in = int(np.count_nonzero(hmask))
    cv2.setRNGSeed(int(seed))
    F, fmask = cv2.findFundamentalMat(p1, p2, cv2.FM_RANSAC, thr, _RANSAC_CONFIDENCE, _RANSAC_ITERS)
    if F is None or F.shape != (3, 3) or not np.all(np.isfinite(F)) or fmask is None:
        return PairFit(None, Hm, 0.0, 1.0, med, n, 0.0, "fundamental matrix fit failed")
    fmask = fmask.ravel() > 0
    f_in = int(np.count_nonzero(fmask))
    ratio = h_in / max(f_in, 1)
    if Hm is not None and f_in:
        q = np.c_[p1[fmask], np.ones(f_in)] @ Hm.T
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.linalg.norm(q[:, :2] / q[:, 2:] - p2[fmask], axis=1)
        parallax = float(np.quantile(np.where(np.isfinite(r), r, np.inf), 0.75))
    else:
        parallax = np.inf
    F = F / np.linalg.norm(F)
    if ratio >= max_homography_ratio or parallax < min_parallax_px:
        return PairFit(None, Hm, f_in / n, ratio, med, n, parallax,
                       f"no parallax (homography inliers / F inliers {ratio:.2f}, parallax {parallax:.2f} px)")
    return PairFit(F.astype(np.float64), Hm, f_in / n, ratio, med, n, parallax)


def fundamental_from_flow(
    flow: np.ndarray,
    *,
    exclude: np.ndarray | None = None,
    sample_step: int = 4,
    ransac_threshold_px: float = 0.5,
    seed: int = 0,
    max_homography_ratio: float = 0.8,
    min_parallax_px: float = 0.4,
) -> tuple[np.ndarray | None, float]:
    """Robust fundamental matrix of the flow correspondences ``u -> u + flow``.

    Correspondences are taken on a grid every ``sample_step`` pixels, leaving out
    ``exclude`` pixels (e.g. the semantic mask), non-finite flow and flow leaving the image,
    and fitted with ``cv2.findFundamentalMat(..., cv2.FM_RANSAC)`` seeded with
    ``cv2.setRNGSeed(seed)`` (deterministic). Degenerate pairs return ``(None, ratio)``:
    too few points, or no parallax -- a homography fitted to the same points has at least
    ``max_homography_ratio`` times as many inliers, or the parallax it leaves (75th percentile
    of its transfer error over the F inliers) is below ``min_parallax_px`` (static or purely
    rotating camera); see :func:`fit_pair`, which also returns the homography.

    Args:
        flow: (H, W, 2) float forward flow from frame t to t2, pixels.
        exclude: (H, W) bool pixels known dynamic, or None.
        sample_step: grid spacing, pixels.
        ransac_threshold_px: inlier distance to the epipolar line, pixels.
        seed: RANSAC seed.
        max_homography_ratio: degeneracy threshold (homography inliers / F inliers).
        min_parallax_px: degeneracy threshold on the parallax, pixels.

    Returns:
        ``(F, inlier_ratio)``: F (3, 3) float64 with ``x_t2^T F x_t = 0`` on homogeneous
        pixels, unit Frobenius norm, or None; inlier_ratio the fraction of sampled
        correspondences that are F inliers (0.0 when no F was fitted).
    """
    fit = fit_pair(
        flow, exclude=exclude, sample_step=sample_step, ransac_threshold_px=ransac_threshold_px,
        seed=seed, max_homography_ratio=max_homography_ratio, min_parallax_px=min_parallax_px,
    )
    return fit.F, fit.inlier_ratio


def _pixel_grid(H: int, W: int) -> tuple[np.ndarray, np.ndarray]:
    vv, uu = np.mgrid[0:H, 0:W]
    return uu.astype(np.float64), vv.astype(np.float64)


def sampson_error_map(F: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """Per-pixel Sampson distance of the correspondence ``x1 = (u, v)`` -> ``x2 = x1 + flow[v, u]``.

    ``d = |x2^T F x1| / sqrt((F x1)_0^2 + (F x1)_1^2 + (F^T x2)_0^2 + (F^T x2)_1^2)``: the
    first-order approximation of the smallest joint displacement of both points (in the 4D
    space ``(u1, v1, u2, v2)``) that makes them satisfy the epipolar constraint. For a
    point displaced by ``delta`` pixels off its epipolar line, with epipolar lines of equal
    direction in both images (e.g. sideways translation), ``d = delta / sqrt(2)`` exactly.

    Args:
        F: (3, 3) fundamental matrix, ``x2^T F x1 = 0`` on homogeneous pixels (any scale).
        flow: (H, W, 2) forward flow in pixels.

    Returns:
        (H, W) float32 Sampson distance in pixels (``inf`` where the flow is not finite or
        the denominator vanishes at an epipole with nonzero error, 0 where both vanish).
    """
    flow = _check_flow(flow)
    F = np.asarray(F, dtype=np.float64)
    if F.shape != (3, 3):
        raise GeometryError(f"expected F of shape (3, 3), got {F.shape}", field="F")
    H, W = flow.shape[:2]
    u1, v1 = _pixel_grid(H, W)
    u2 = u1 + flow[..., 0].astype(np.float64)
    v2 = v1 + flow[..., 1].astype(np.float64)
    # l2 = F x1 (epipolar line in image 2), l1 = F^T x2 (line in image 1)
    a2 = F[0, 0] * u1 + F[0, 1] * v1 + F[0, 2]
    b2 = F[1, 0] * u1 + F[1, 1] * v1 + F[1, 2]
    c2 = F[2, 0] * u1 + F[2, 1] * v1 + F[2, 2]
    a1 = F[0, 0] * u2 + F[1, 0] * v2 + F[2, 0]
    b1 = F[0, 1] * u2 + F[1, 1] * v2 + F[2, 1]
    e = a2 * u2 + b2 * v2 + c2
    den = a2 * a2 + b2 * b2 + a1 * a1 + b1 * b1
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.abs(e) / np.sqrt(den)
    d = np.where(den > 0, d, np.where(e == 0, 0.0, np.inf))
    d = np.where(np.isfinite(u2) & np.isfinite(v2), d, np.inf)
    return d.astype(np.float32)


def homography_residual_map(Hm: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """Per-pixel transfer error ``|H x1 - x2|`` in pixels of the flow correspondence
    ``x1 -> x2 = x1 + flow`` under the homography ``x2 ~ H x1`` (``Hm`` (3, 3));
    returns (H, W) float32 (``inf`` where not finite)."""
    flow = _check_flow(flow)
    Hm = np.asarray(Hm, dtype=np.float64)
    H, W = flow.shape[:2]
    u1, v1 = _pixel_grid(H, W)
    w = Hm[2, 0] * u1 + Hm[2, 1] * v1 + Hm[2, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uh = (Hm[0, 0] * u1 + Hm[0, 1] * v1 + Hm[0, 2]) / w
        vh = (Hm[1, 0] * u1 + Hm[1, 1] * v1 + Hm[1, 2]) / w
        r = np.hypot(u1 + flow[..., 0] - uh, v1 + flow[..., 1] - vh)
    return np.where(np.isfinite(r), r, np.inf).astype(np.float32)


# --------------------------------------------------------------------------------------
# Per-frame motion masks
# --------------------------------------------------------------------------------------


def _clean(mask: np.ndarray, min_region_px: int, open_px: int) -> np.ndarray:
    """Morphological opening with a (2 open_px + 1)^2 square, then drop 8-connected
    components smaller than ``min_region_px`` pixels."""
    m = mask.astype(np.uint8)
    if open_px > 0:
        kernel = np.ones((2 * open_px + 1, 2 * open_px + 1), np.uint8)
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, kernel)
    if min_region_px > 1 and m.any():
        n, lab, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
        keep = stats[:, cv2.CC_STAT_AREA] >= min_region_px
        keep[0] = False
        m = keep[lab]
    return m.astype(bool)


def _hysteresis(err: np.ndarray, high: float, low: float | None) -> np.ndarray:
    """(H, W) bool: pixels with ``err > high``, grown into the 8-connected regions of
    ``err > low`` that contain them (hysteresis thresholding); plain threshold when ``low`` is
    None or not below ``high``."""
    strong = err > high
    if low is None or low >= high or not strong.any():
        return strong
    weak = (err > low).astype(np.uint8)
    n, lab = cv2.connectedComponents(weak, connectivity=8)
    keep = np.zeros(n, dtype=bool)
    keep[np.unique(lab[strong])] = True
    keep[0] = False
    return keep[lab]


def _partners(t: int, T: int, config: MaskingConfig, flow_provider: FlowProvider, exclude, seed: int):
    """Choose the partner frame of ``t`` (forward ``t + gap``, or backward at the end of the
    video): gaps ``frame_gap, 2 frame_gap, ...`` up to ``max_frame_gap`` (clipped to the video),
    stopping at the first whose median flow reaches ``target_flow_px``. Returns
    ``(t2, flow, PairFit)`` or None for a one-frame video."""
    if T < 2:
        return None
    gap = max(1, int(config.frame_gap))
    max_gap = max(gap, int(config.max_frame_gap))
    chosen = None
    while True:
        t2 = t + gap if t + gap < T else t - gap
        if not 0 <= t2 < T:
            break
        flow = np.asarray(flow_provider(t, t2), dtype=np.float32)
        fit = fit_pair(
            flow, exclude=exclude, sample_step=config.sample_step, ransac_threshold_px=config.ransac_threshold_px,
            seed=seed + t, max_homography_ratio=config.max_homography_ratio, min_parallax_px=config.min_parallax_px,
        )
        chosen = (t2, flow, fit)
        if fit.median_flow_px >= config.target_flow_px or 2 * gap > max_gap:
            break
        gap *= 2
    if chosen is None:  # every gap leaves the video: use the farthest frame
        t2 = T - 1 if t < T - 1 - t else 0
        flow = np.asarray(flow_provider(t, t2), dtype=np.float32)
        fit = fit_pair(
            flow, exclude=exclude, sample_step=config.sample_step, ransac_threshold_px=config.ransac_threshold_px,
            seed=seed + t, max_homography_ratio=config.max_homography_ratio, min_parallax_px=config.min_parallax_px,
        )
        chosen = (t2, flow, fit)
    return chosen


def epipolar_masks(
    flow_provider: FlowProvider,
    T: int,
    config: MaskingConfig | None = None,
    semantic: np.ndarray | None = None,
    seed: int = 0,
    *,
    report: list | None = None,
) -> np.ndarray:
    """Dynamic masks of a video from epipolar (motion) errors, united with semantic masks.

    For each frame ``t``: the partner frame ``t2 = t + gap`` (``t - gap`` where that leaves
    the video), the gap starting at ``config.frame_gap`` and doubling (up to
    ``config.max_frame_gap``) until the median flow reaches ``config.target_flow_px``, so
    slow cameras still get enough parallax. On the flow ``t -> t2``:

    1. fit F (and a homography) on a pixel grid, excluding ``semantic[t]``
       (:func:`fit_pair`);
    2. if F is defined: motion pixels are those with Sampson distance
       (:func:`sampson_error_map`) above ``config.sampson_threshold_px``;
       **fallback** when F is degenerate (static or purely rotating camera, too little
       parallax): the homography explains every static pixel, so motion pixels are those
       whose flow misses the homography by more than ``config.homography_threshold_px``
       (:func:`homography_residual_map`); if no homography could be fitted either, the
       frame has no motion pixels. Either fallback adds a message to ``report``;
    3. clean up: opening with a ``(2 open_px + 1)`` square and removal of connected regions
       smaller than ``config.min_region_px``;
    4. union with ``semantic[t]`` when ``config.use_semantic`` (and ``semantic`` is given).

    With ``config.use_epipolar`` False only the semantic masks are returned.

    Args:
        flow_provider: ``flow(t, t2) -> (H, W, 2)`` forward flow in pixels.
        T: number of frames.
        config: parameters (default :class:`MaskingConfig`).
        semantic: (T, H, W) bool semantic masks of movers, or None.
        seed: RANSAC seed (frame ``t`` uses ``seed + t``).
        report: if given, per-frame degradation messages (str) are appended to it.

    Returns:
        (T, H, W) bool dynamic masks in each frame's pixels.
    """
    config = MaskingConfig() if config is None else config
    T = int(T)
    if T < 1:
        raise GeometryError(f"expected at least one frame, got T={T}", field="T")
    if semantic is not None:
        semantic = np.asarray(semantic, dtype=bool)
        if semantic.ndim != 3 or semantic.shape[0] != T:
            raise GeometryError(f"expected semantic masks of shape (T={T}, H, W), got {semantic.shape}", field="semantic")
    out = None
    degraded: list[tuple[int, str]] = []
    for t in range(T):
        sem_t = None if semantic is None else semantic[t]
        if not config.use_epipolar:
            if semantic is None:
                raise GeometryError("use_epipolar is False and no semantic masks were given", field="semantic")
            motion = np.zeros_like(sem_t)
        else:
            chosen = _partners(t, T, config, flow_provider, sem_t, seed)
            if chosen is None:
                if semantic is None:
                    raise GeometryError("a one-frame video needs semantic masks", field="T")
                motion = np.zeros_like(sem_t)
                degraded.append((t, "single frame: no motion mask"))
            else:
                t2, flow, fit = chosen
                if fit.F is not None:
                    err = sampson_error_map(fit.F, flow)
                    motion = _hysteresis(err, config.sampson_threshold_px, config.sampson_low_threshold_px)
                elif fit.H is not None:
                    err = homography_residual_map(fit.H, flow)
                    motion = _hysteresis(err, config.homography_threshold_px, config.homography_low_threshold_px)
                    degraded.append((t, f"pair ({t}, {t2}): {fit.reason}; homography-residual fallback"))
                else:
                    motion = np.zeros(flow.shape[:2], dtype=bool)
                    degraded.append((t, f"pair ({t}, {t2}): {fit.reason}; no motion mask"))
                motion = _clean(motion, config.min_region_px, config.open_px)
        if out is None:
            out = np.zeros((T,) + motion.shape, dtype=bool)
        if sem_t is not None and config.use_semantic:
            motion = motion | sem_t
        out[t] = motion
    if report is not None and degraded:
        report.extend(_summarise(degraded, T))
    return out


def _summarise(degraded: list[tuple[int, str]], T: int) -> list[str]:
    """One message per distinct reason kind, listing the frames (keeps warnings short)."""
    by_kind: dict[str, list[int]] = {}
    for t, msg in degraded:
        kind = msg.split(": ", 1)[-1].split(" (")[0] + ("; " + msg.rsplit("; ", 1)[-1] if "; " in msg else "")
        by_kind.setdefault(kind, []).append(t)
    out = []
    for kind, frames in by_kind.items():
        example = next(m for t, m in degraded if t == frames[0])
        out.append(f"masking: {len(frames)}/{T} frames without epipolar geometry ({kind}), frames {frames}; e.g. {example}")
    return out


# --------------------------------------------------------------------------------------
# Track labels
# --------------------------------------------------------------------------------------


def _boundary_distance(mask: np.ndarray) -> np.ndarray:
    """(H, W) float32: for each pixel, the Euclidean distance in pixels to the nearest pixel
    of the other class (inside pixels: to the nearest outside pixel, and vice versa), so
    pixels touching the mask boundary have 1; ``inf`` when the mask is empty or full."""
    m = mask.astype(np.uint8)
    if not m.any() or m.all():
        return np.full(mask.shape, np.inf, dtype=np.float32)
    d_in = cv2.distanceTransform(m, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    d_out = cv2.distanceTransform(1 - m, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return np.where(mask, d_in, d_out).astype(np.float32)


def label_tracks(tracks: Tracks, dynamic_mask: np.ndarray, config: MaskingConfig | None = None) -> np.ndarray:
    """Label each track STATIC, DYNAMIC or DISCARDED from the dynamic masks.

    In every visible frame the track's position is rounded to the nearest pixel and checked
    against the mask and against the distance to the mask boundary (distance transforms of
    the mask and its complement, see :func:`_boundary_distance`). A track is

    - DISCARDED if, in any visible frame, it lies within ``config.boundary_px`` pixels of a
      mask boundary (distance <= boundary_px), or outside the image, or it is never visible;
    - DYNAMIC if it is inside the mask in at least ``config.dynamic_fraction`` of its
      visible frames;
    - STATIC if it is outside the mask in all its visible frames;
    - DISCARDED otherwise (ambiguous: inside in a few frames only).

    Args:
        tracks: N tracks over T frames (``uv`` pixel coordinates in each frame).
        dynamic_mask: (T, H, W) bool.
        config: parameters (default :class:`MaskingConfig`).

    Returns:
        (N,) int8 labels (``STATIC`` = 0, ``DYNAMIC`` = 1, ``DISCARDED`` = -1).
    """
    config = MaskingConfig() if config is None else config
    mask = np.asarray(dynamic_mask, dtype=bool)
    N, T = tracks.visible.shape
    if mask.ndim != 3 or mask.shape[0] != T:
        raise GeometryError(f"expected dynamic_mask of shape (T={T}, H, W), got {mask.shape}", field="dynamic_mask")
    Hh, Ww = mask.shape[1:]
    labels = np.full(N, DISCARDED, dtype=np.int8)
    if N == 0:
        return labels
    vis = tracks.visible.copy()
    uv = np.where(vis[..., None], tracks.uv, 0.0)
    ui = np.rint(uv[..., 0]).astype(np.int64)
    vi = np.rint(uv[..., 1]).astype(np.int64)
    outside = vis & ((ui < 0) | (ui >= Ww) | (vi < 0) | (vi >= Hh) | ~np.isfinite(uv).all(-1))
    vis &= ~outside
    ui, vi = np.clip(ui, 0, Ww - 1), np.clip(vi, 0, Hh - 1)
    inside = np.zeros((N, T), dtype=bool)
    near = np.zeros((N, T), dtype=bool)
    for t in range(T):
        k = np.flatnonzero(vis[:, t])
        if k.size == 0:
            continue
        inside[k, t] = mask[t, vi[k, t], ui[k, t]]
        near[k, t] = _boundary_distance(mask[t])[vi[k, t], ui[k, t]] <= config.boundary_px
    n_vis = vis.sum(axis=1)
    frac = inside.sum(axis=1) / np.maximum(n_vis, 1)
    ok = (n_vis > 0) & ~outside.any(axis=1) & ~near.any(axis=1)
    labels[ok & (frac == 0)] = STATIC
    labels[ok & (frac > 0) & (frac >= config.dynamic_fraction)] = DYNAMIC
    return labels


# --------------------------------------------------------------------------------------
# Stage entry point
# --------------------------------------------------------------------------------------


def run(state: ReconstructionState, config: MaskingConfig | None = None, seed: int = 0) -> None:
    """Stage 1: fill ``state.dynamic_mask`` ((T, H, W) bool: semantic union epipolar masks,
    see :func:`epipolar_masks`) and ``state.track_labels`` ((N,) int8, see
    :func:`label_tracks`). Frames without usable epipolar geometry are reported in
    ``state.warnings`` (and with ``warnings.warn``); seconds spent go to
    ``state.timings["masking"]``."""
    config = MaskingConfig() if config is None else config
    start = time.perf_counter()
    messages: list[str] = []
    semantic = state.semantic_mask
    if semantic is not None:
        semantic = np.asarray(semantic, dtype=bool)
        if semantic.shape != (state.num_frames,) + state.image_size:
            raise GeometryError(
                f"expected semantic_mask of shape {(state.num_frames,) + state.image_size}, got {semantic.shape}",
                field="semantic_mask",
            )
    if not config.use_epipolar and semantic is None:
        mask = np.zeros((state.num_frames,) + state.image_size, dtype=bool)
        messages.append("masking: use_epipolar is False and no semantic masks: the dynamic mask is empty")
    else:
        # with use_semantic False the semantic masks still keep known movers out of the fits
        mask = epipolar_masks(state.flow, state.num_frames, config, semantic, seed, report=messages)
    state.dynamic_mask = mask
    state.track_labels = label_tracks(state.tracks, mask, config)
    for msg in messages:
        state.warnings.append(msg)
        warnings.warn(msg, RuntimeWarning, stacklevel=2)
    state.timings["masking"] = state.timings.get("masking", 0.0) + (time.perf_counter() - start)
