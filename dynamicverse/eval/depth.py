"""Video depth metrics: AbsRel, SqRel, RMSE, log-RMSE and the delta accuracies.

Definitions (``p`` aligned prediction, ``g`` ground truth, both z-depth in metres, over the
set ``V`` of valid pixels, ``|V|`` = ``num_valid``)::

    abs_rel  = mean_V |p - g| / g
    sq_rel   = mean_V (p - g)^2 / g
    rmse     = sqrt(mean_V (p - g)^2)                     [metres]
    log_rmse = sqrt(mean_V (ln p - ln g)^2)
    delta_k  = mean_V [max(p / g, g / p) < 1.25^k]        k = 1, 2, 3   [fraction in 0..1]

A pixel is valid when its ground truth is finite and ``min_depth < g`` (and ``g < max_depth``
when given). The prediction is aligned (see :func:`dynamicverse.geometry.alignment.align_depth`)
on the valid pixels where it is usable, once per frame or once for the whole sequence, then
optionally clipped, then floored at :data:`MIN_PREDICTION` so that logs and ratios stay finite.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from dynamicverse.errors import EvaluationError
from dynamicverse.eval._common import as_video, to_numpy

#: Aligned predictions are floored at this depth (metres) before the metrics.
MIN_PREDICTION = 1e-6


def __getattr__(name: str) -> Any:
    """``ALIGNMENTS``: the accepted ``alignment`` modes, i.e.
    :data:`dynamicverse.geometry.alignment.DEPTH_ALIGNMENT_MODES` (looked up on first use,
    since that module loads torch)."""
    if name == "ALIGNMENTS":
        from dynamicverse.geometry.alignment import DEPTH_ALIGNMENT_MODES

        return DEPTH_ALIGNMENT_MODES
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@dataclass(frozen=True)
class DepthMetrics:
    """Depth errors of one frame or one sequence (plain floats).

    Attributes:
        abs_rel: mean absolute relative error (unitless; lower is better).
        sq_rel: mean squared relative error (metres; lower is better).
        rmse: root mean squared error (metres).
        log_rmse: RMSE of natural-log depths (unitless).
        delta1: fraction of pixels with ``max(p/g, g/p) < 1.25`` (0..1; higher is better).
        delta2: same with ``1.25**2``.
        delta3: same with ``1.25**3``.
        num_valid: number of valid pixels the metrics average over.
    """

    abs_rel: float
    sq_rel: float
    rmse: float
    log_rmse: float
    delta1: float
    delta2: float
    delta3: float
    num_valid: int

    def as_dict(self) -> dict[str, Any]:
        """The fields as a ``{name: value}`` dict (JSON-ready)."""
        return asdict(self)


def valid_depth_mask(gt: np.ndarray, *, min_depth: float = 0.0, max_depth: float | None = None) -> np.ndarray:
    """Valid ground-truth pixels: finite and ``min_depth < gt`` (and ``gt < max_depth``).

    Args:
        gt: (..., H, W) ground-truth z-depth in metres (0 or non-finite = invalid).

    Returns:
        bool array of ``gt``'s shape.
    """
    gt = np.asarray(gt, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        mask = np.isfinite(gt) & (gt > min_depth)
        if max_depth is not None:
            mask &= gt < max_depth
    return mask


def _metric_sums(p: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Sums over pixels of the per-pixel terms: [|d|/g, d^2/g, d^2, dlog^2, d1, d2, d3]."""
    diff = p - g
    dlog = np.log(p) - np.log(g)
    ratio = np.maximum(p / g, g / p)
    return np.array(
        [
            np.sum(np.abs(diff) / g),
            np.sum(diff * diff / g),
            np.sum(diff * diff),
            np.sum(dlog * dlog),
            np.sum(ratio < 1.25),
            np.sum(ratio < 1.25**2),
            np.sum(ratio < 1.25**3),
        ],
        dtype=np.float64,
    )


def _from_sums(sums: np.ndarray, n: int) -> DepthMetrics:
    m = sums / n
    return DepthMetrics(
        abs_rel=float(m[0]),
        sq_rel=float(m[1]),
        rmse=math.sqrt(m[2]),
        log_rmse=math.sqrt(m[3]),
        delta1=float(m[4]),
        delta2=float(m[5]),
        delta3=float(m[6]),
        num_valid=int(n),
    )


def _align(
    pred: np.ndarray,
    gt: np.ndarray,
    mask: np.ndarray,
    alignment: str,
    frame: int | None,
    min_disparity: float | None = None,
) -> np.ndarray:
    """Align ``pred`` to ``gt`` on ``mask`` (any matching shapes); returns float64 depth."""
    import torch

    from dynamicverse.errors import GeometryError
    from dynamicverse.geometry.alignment import align_depth

    if alignment == "none":
        return pred
    fit = mask & np.isfinite(pred)
    if alignment in ("lsq_scale_shift_disparity", "median"):
        fit &= pred > 0
    if not fit.any():
        raise EvaluationError("the prediction is unusable (non-finite or <= 0) on every valid pixel", frame=frame)
    try:
        res = align_depth(
            torch.from_numpy(np.where(np.isfinite(pred), pred, 0.0)),
            torch.from_numpy(np.where(fit, gt, 1.0)),
            torch.from_numpy(fit),
            alignment,
            **({"min_disparity": min_disparity} if alignment == "lsq_scale_shift_disparity" else {}),
        )
    except GeometryError as err:
        raise EvaluationError(f"depth alignment failed: {err.message}", frame=frame, field=err.field) from None
    aligned = res.aligned.numpy().astype(np.float64)
    return np.where(np.isfinite(pred), aligned, np.nan)


def depth_metrics(
    pred: Any,
    gt: Any,
    *,
    alignment: str = "lsq_scale_shift_disparity",
    max_depth: float | None = None,
    min_depth: float = 0.0,
    per: str = "sequence",
    clip: float | tuple[float | None, float | None] | None = None,
    aggregate: str = "pixels",
    pred_space: str = "depth",
    mask: Any = None,
) -> DepthMetrics:
    """Depth metrics of a prediction against ground truth after scale (and shift) alignment.

    Args:
        pred: (T, H, W) or (H, W) predicted depth (numpy array or torch tensor), metres up to
            the unknown scale/shift; with ``pred_space="disparity"`` it holds disparity
            (1/depth up to scale/shift) and is turned into depth as ``1 / pred`` where
            ``pred > 0`` (else unusable).
        gt: ground-truth z-depth of the same shape, metres; 0 or non-finite = invalid.
        alignment: one of :data:`~dynamicverse.geometry.alignment.DEPTH_ALIGNMENT_MODES` (see
            :func:`~dynamicverse.geometry.alignment.align_depth`; also ``ALIGNMENTS`` here);
            ``"lsq_scale_shift_disparity"`` fits ``1/g ~ s / p + b`` by least squares.
        max_depth: if given, only pixels with ``gt < max_depth`` are valid (metres).
        min_depth: only pixels with ``gt > min_depth`` are valid (metres).
        per: ``"sequence"`` fits one scale/shift to all valid pixels of all frames;
            ``"frame"`` fits each frame separately.
        clip: clip the aligned prediction: a number ``hi`` (clip to ``[MIN_PREDICTION, hi]``)
            or a pair ``(lo, hi)`` with ``None`` for an open side (metres). In the disparity
            mode the aligned disparity is also floored at ``1 / hi`` (so it never turns
            negative; such pixels get depth ``hi``, as the DepthCrafter benchmark does).
        aggregate: ``"pixels"`` pools all valid pixels of the sequence (frames weighted by
            their valid-pixel count); ``"frames"`` averages per-frame metrics over frames that
            have valid pixels (the DepthCrafter benchmark's rule; RMSE is then a mean of
            per-frame RMSEs).
        pred_space: ``"depth"`` or ``"disparity"``, what ``pred`` holds.
        mask: optional extra (T, H, W)/(H, W) bool mask ANDed with the validity mask.

    Returns:
        :class:`DepthMetrics`. Prediction pixels that are unusable (non-finite, or ``<= 0``
        for the disparity and median modes) do not take part in the fit and count with the
        floor depth :data:`MIN_PREDICTION` in the metrics.

    Raises:
        EvaluationError: shape mismatch, unknown option, no valid pixel, or a failed fit.
    """
    from dynamicverse.geometry.alignment import DEPTH_ALIGNMENT_MODES

    if alignment not in DEPTH_ALIGNMENT_MODES:
        raise EvaluationError(
            f"unknown alignment {alignment!r}; expected one of {DEPTH_ALIGNMENT_MODES}", field="alignment"
        )
    if per not in ("frame", "sequence"):
        raise EvaluationError(f"per must be 'frame' or 'sequence', got {per!r}", field="per")
    if aggregate not in ("pixels", "frames"):
        raise EvaluationError(f"aggregate must be 'pixels' or 'frames', got {aggregate!r}", field="aggregate")
    if pred_space not in ("depth", "disparity"):
        raise EvaluationError(f"pred_space must be 'depth' or 'disparity', got {pred_space!r}", field="pred_space")
    p = as_video(pred, "pred")
    g = as_video(gt, "gt")
    if p.shape != g.shape:
        raise EvaluationError(f"pred and gt shapes differ: {p.shape} vs {g.shape}", field="pred")
    if pred_space == "disparity":
        with np.errstate(divide="ignore", invalid="ignore"):
            p = np.where(np.isfinite(p) & (p > 0), 1.0 / p, np.nan)
    valid = valid_depth_mask(g, min_depth=min_depth, max_depth=max_depth)
    if mask is not None:
        extra = to_numpy(mask, dtype=bool)
        valid &= extra.reshape(valid.shape)
    if not valid.any():
        raise EvaluationError("no valid ground-truth pixel (check min_depth/max_depth)", field="gt")

    lo, hi = MIN_PREDICTION, None
    if clip is not None:
        if isinstance(clip, (tuple, list)):
            lo = MIN_PREDICTION if clip[0] is None else max(float(clip[0]), MIN_PREDICTION)
            hi = None if clip[1] is None else float(clip[1])
        else:
            hi = float(clip)
    # In disparity mode, aligned disparities below 1/hi map to depth hi (the clip) directly.
    min_disp = None if hi is None or hi <= 0 else 1.0 / hi
    if per == "sequence":
        aligned = _align(p, g, valid, alignment, None, min_disp)
    else:
        aligned = np.full_like(p, np.nan)
        for t in range(len(p)):
            if valid[t].any():
                aligned[t] = _align(p[t], g[t], valid[t], alignment, t, min_disp)

    aligned = np.where(np.isfinite(aligned), aligned, lo)
    aligned = np.clip(aligned, lo, hi)

    if aggregate == "pixels":
        return _from_sums(_metric_sums(aligned[valid], g[valid]), int(valid.sum()))
    frames = [t for t in range(len(p)) if valid[t].any()]
    per_frame = [_from_sums(_metric_sums(aligned[t][valid[t]], g[t][valid[t]]), int(valid[t].sum())) for t in frames]
    return mean_depth_metrics(per_frame, num_valid=int(valid.sum()))


def mean_depth_metrics(results: list[DepthMetrics], *, num_valid: int | None = None) -> DepthMetrics:
    """Unweighted mean of several results (e.g. over the sequences of a benchmark).

    ``num_valid`` of the result is the total over ``results`` unless given.
    """
    if not results:
        raise EvaluationError("no results to average")
    keys = ("abs_rel", "sq_rel", "rmse", "log_rmse", "delta1", "delta2", "delta3")
    means = {k: float(np.mean([getattr(r, k) for r in results])) for k in keys}
    total = sum(r.num_valid for r in results) if num_valid is None else num_valid
    return DepthMetrics(**means, num_valid=int(total))
