"""Similarity alignment of point sets (Umeyama) and scale/shift alignment of depth maps.

Both are used by evaluation: trajectories are aligned with :func:`umeyama_alignment`
before ATE, depth predictions with :func:`align_depth` before AbsRel / delta metrics.

All estimation is done in float64 on the CPU/GPU the inputs live on; the results are
returned as float64 tensors (pose alignment) or Python floats (depth alignment).

Degenerate inputs never crash: they give a documented fallback, mark it
(``Alignment.degenerate``) and warn with :class:`DegenerateAlignmentWarning`, which
callers can filter with :func:`warnings.filterwarnings`.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import torch

from dynamicverse.errors import GeometryError
from dynamicverse.geometry.checks import check_shape

__all__ = [
    "Alignment",
    "DEPTH_ALIGNMENT_MODES",
    "DegenerateAlignmentWarning",
    "DepthAlignment",
    "align_depth",
    "umeyama_alignment",
]


class DegenerateAlignmentWarning(UserWarning):
    """An alignment problem had no unique solution; a documented fallback was returned."""


# ---------------------------------------------------------------------------------------
# Umeyama / Sim(3) alignment of point sets
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Alignment:
    """A similarity transform ``x -> s * R @ x + t`` (from the ``src`` frame to the ``dst`` frame).

    Attributes:
        R: (3, 3) float64 proper rotation (``det(R) = +1``).
        t: (3,) float64 translation, in the units of ``dst`` (metres for trajectories).
        s: scale factor (``1.0`` when estimated ``with_scale=False``).
        degenerate: True when the data did not determine the transform uniquely
            (fewer than 3 points, coincident points, collinear points); see
            :func:`umeyama_alignment` for what is returned then.
    """

    R: torch.Tensor
    t: torch.Tensor
    s: float
    degenerate: bool = False

    def matrix(self) -> torch.Tensor:
        """The (4, 4) float64 Sim(3) matrix ``[[s R, t], [0, 1]]`` acting on column vectors."""
        T = torch.eye(4, dtype=torch.float64, device=self.R.device)
        T[:3, :3] = self.s * self.R
        T[:3, 3] = self.t
        return T

    def apply(self, points: torch.Tensor) -> torch.Tensor:
        """Map points from the ``src`` frame to the ``dst`` frame: ``s R p + t``.

        Args:
            points: (..., 3) points in the ``src`` frame (any float dtype).

        Returns:
            (..., 3) points in the ``dst`` frame, in the dtype of ``points``.
        """
        check_shape(points, ["...", 3], "points")
        R = self.R.to(device=points.device, dtype=torch.float64)
        t = self.t.to(device=points.device, dtype=torch.float64)
        out = self.s * (points.to(torch.float64) @ R.T) + t
        return out.to(points.dtype)

    def apply_to_cam2world(self, T: torch.Tensor) -> torch.Tensor:
        """Re-express camera poses given in the ``src`` world in the ``dst`` world.

        The camera centre ``c`` maps to ``s R c + t`` and the camera orientation to
        ``R @ R_cam``; the camera frame keeps unit scale, so the result is again a rigid
        ``cam2world`` (rotation block orthonormal), not a Sim(3) matrix.

        Args:
            T: (..., 4, 4) ``cam2world`` poses in the ``src`` world.

        Returns:
            (..., 4, 4) ``cam2world`` poses in the ``dst`` world, in the dtype of ``T``.
        """
        check_shape(T, ["...", 4, 4], "T")
        R = self.R.to(device=T.device, dtype=torch.float64)
        t = self.t.to(device=T.device, dtype=torch.float64)
        T64 = T.to(torch.float64)
        out = T64.clone()
        out[..., :3, :3] = R @ T64[..., :3, :3]
        out[..., :3, 3] = self.s * (T64[..., :3, 3] @ R.T) + t
        return out.to(T.dtype)


def _default_tol(*tensors: torch.Tensor) -> float:
    """Relative tolerance for "numerically zero" spread: loose for float32/16 data."""
    if any(x.dtype in (torch.float16, torch.bfloat16, torch.float32) for x in tensors):
        return 1e-6
    return 1e-10


def umeyama_alignment(
    src: torch.Tensor,
    dst: torch.Tensor,
    with_scale: bool = True,
    *,
    tol: float | None = None,
) -> Alignment:
    """Least-squares similarity transform between corresponding points (Umeyama 1991).

    Finds ``R`` (proper rotation), ``t`` and ``s`` minimising
    ``sum_i || dst_i - (s R src_i + t) ||^2``; with ``with_scale=False``, ``s = 1``
    (an SE(3) alignment). Reflections are excluded by the determinant correction
    ``S = diag(1, 1, det(U) det(V))`` on the SVD ``U D V^T`` of the cross-covariance.

    Degenerate cases (``degenerate=True`` and a :class:`DegenerateAlignmentWarning`):

    * ``N < 3``, or all ``src`` points (numerically) coincident -- e.g. a static camera --
      or all ``dst`` points coincident: rotation and scale are undetermined; the result is
      ``R = I``, ``s = 1``, ``t = mean(dst) - mean(src)`` (a pure translation matching the
      centroids).
    * collinear points (cross-covariance of rank 1): the rotation about the line is
      arbitrary; the SVD solution is still returned, a proper rotation (``det = +1``)
      that maps the line correctly, with the optimal ``s`` and ``t``.

    "Numerically" means: RMS spread below ``tol`` times ``max(1, RMS norm)`` of the
    points, and for collinearity a second singular value below ``tol`` times the first.

    Args:
        src: (N, 3) points in the source frame (e.g. estimated camera centres).
        dst: (N, 3) corresponding points in the target frame (e.g. ground truth), metres.
        with_scale: estimate the scale ``s`` (Sim(3)); if False, ``s = 1`` (SE(3)).
        tol: relative tolerance for the degeneracy tests; default ``1e-6`` when either
            input is float32 or lower precision, else ``1e-10``.

    Returns:
        :class:`Alignment` with float64 ``R`` (3, 3) and ``t`` (3,) on the inputs' device.

    Raises:
        GeometryError: wrong shapes, ``N = 0``, or non-finite values.

    >>> src = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    >>> a = umeyama_alignment(src, 2 * src + torch.tensor([1.0, 2, 3]))
    >>> round(a.s, 6), [round(v, 6) for v in a.t.tolist()], a.degenerate
    (2.0, [1.0, 2.0, 3.0], False)
    """
    check_shape(src, ["N", 3], "src")
    check_shape(dst, ["N", 3], "dst")
    if src.shape[0] != dst.shape[0]:
        raise GeometryError(
            f"src and dst must have the same number of points, got {src.shape[0]} and {dst.shape[0]}",
            field="dst",
        )
    n = src.shape[0]
    if n == 0:
        raise GeometryError("need at least one point pair, got 0", field="src")
    if tol is None:
        tol = _default_tol(src, dst)
    x = src.to(torch.float64)
    y = dst.to(torch.float64)
    for name, v in (("src", x), ("dst", y)):
        if not bool(torch.isfinite(v).all()):
            raise GeometryError("points must be finite (found NaN or inf)", field=name)

    mu_x = x.mean(dim=0)
    mu_y = y.mean(dim=0)
    xc = x - mu_x
    yc = y - mu_y
    var_x = (xc * xc).sum(dim=1).mean()  # sigma_x^2 in Umeyama's notation
    var_y = (yc * yc).sum(dim=1).mean()
    ref_x = max(1.0, float((x * x).sum(dim=1).mean().sqrt()))
    ref_y = max(1.0, float((y * y).sum(dim=1).mean().sqrt()))
    coincident = float(var_x.sqrt()) <= tol * ref_x or float(var_y.sqrt()) <= tol * ref_y
    if n < 3 or coincident:
        reason = f"only {n} point pair(s)" if n < 3 else "all src (or dst) points coincide"
        warnings.warn(
            f"umeyama_alignment: {reason}; rotation and scale are undetermined, returning "
            "R = I, s = 1, t = mean(dst) - mean(src) (degenerate=True)",
            DegenerateAlignmentWarning,
            stacklevel=2,
        )
        eye = torch.eye(3, dtype=torch.float64, device=x.device)
        return Alignment(R=eye, t=mu_y - mu_x, s=1.0, degenerate=True)

    sigma = yc.T @ xc / n  # (3, 3) cross-covariance, dst x src
    U, d, Vh = torch.linalg.svd(sigma)
    S = torch.ones(3, dtype=torch.float64, device=x.device)
    if float(torch.linalg.det(U) * torch.linalg.det(Vh)) < 0:
        S[2] = -1.0
    R = U @ torch.diag(S) @ Vh
    s = float((d * S).sum() / var_x) if with_scale else 1.0
    t = mu_y - s * (R @ mu_x)
    degenerate = float(d[1]) <= tol * float(d[0])
    if degenerate:
        warnings.warn(
            "umeyama_alignment: points are collinear; the rotation about their line is "
            "arbitrary (a proper rotation is returned, degenerate=True)",
            DegenerateAlignmentWarning,
            stacklevel=2,
        )
    return Alignment(R=R, t=t, s=s, degenerate=degenerate)


# ---------------------------------------------------------------------------------------
# Depth alignment
# ---------------------------------------------------------------------------------------

DEPTH_ALIGNMENT_MODES = (
    "none",
    "median",
    "lsq_scale",
    "lsq_scale_shift",
    "lsq_scale_shift_disparity",
    "l1_scale_shift",
)


@dataclass(frozen=True)
class DepthAlignment:
    """Result of :func:`align_depth`.

    Attributes:
        aligned: the aligned prediction, same shape and dtype as ``pred`` (z-depth, metres).
        scale: the fitted scale. In ``"lsq_scale_shift_disparity"`` mode it acts on
            disparity (``1 / depth``), otherwise on depth.
        shift: the fitted shift, in metres, or in 1/metres for the disparity mode
            (``0.0`` for modes without a shift).
    """

    aligned: torch.Tensor
    scale: float
    shift: float


def _median(v: torch.Tensor) -> torch.Tensor:
    """Median of a 1-D tensor, averaging the two middle values for even sizes (like NumPy)."""
    n = v.numel()
    lo = torch.kthvalue(v, (n + 1) // 2).values
    if n % 2 == 1:
        return lo
    # The (n/2 + 1)-th smallest: lo itself if it is repeated, else the next larger value.
    if int((v <= lo).sum()) > n // 2:
        return lo
    hi = v[v > lo].min()
    return 0.5 * (lo + hi)


def _lsq_scale_shift(
    p: torch.Tensor, g: torch.Tensor, weights: torch.Tensor | None = None
) -> tuple[float, float] | None:
    """Weighted least squares ``g ~ s p + b``; None when ``p`` has no spread."""
    w = torch.ones_like(p) if weights is None else weights
    sw = w.sum()
    mp = (w * p).sum() / sw
    mg = (w * g).sum() / sw
    pc = p - mp
    var = (w * pc * pc).sum()
    ref = (w * p * p).sum()
    if not bool(var > 1e-24 * ref):  # also catches var == 0 (constant prediction)
        return None
    s = (w * pc * (g - mg)).sum() / var
    b = mg - s * mp
    return float(s), float(b)


def _lsq_scale(p: torch.Tensor, g: torch.Tensor, field: str) -> float:
    denom = (p * p).sum()
    if not bool(denom > 0):
        raise GeometryError("prediction is zero on every masked pixel; no scale can be fitted", field=field)
    return float((p * g).sum() / denom)


def _scale_shift_or_fallback(p: torch.Tensor, g: torch.Tensor, field: str) -> tuple[float, float]:
    fit = _lsq_scale_shift(p, g)
    if fit is not None:
        return fit
    warnings.warn(
        "align_depth: the prediction is constant on the masked pixels, so scale and shift are "
        "not separable; falling back to a scale-only fit (shift = 0)",
        DegenerateAlignmentWarning,
        stacklevel=3,
    )
    return _lsq_scale(p, g, field), 0.0


def _l1_scale_shift(p: torch.Tensor, g: torch.Tensor, irls_iters: int = 10) -> tuple[float, float] | None:
    """Minimise ``sum |g - (s p + b)|`` exactly (to floating-point resolution).

    For a fixed scale the optimal shift is ``b*(s) = median(g - s p)``, and the profile
    ``f(s) = sum |g - s p - b*(s)|`` is convex and piecewise linear in ``s``, with slope
    ``-sum p_i sign(r_i)`` at the optimal shift. So: a few iteratively reweighted
    least-squares steps (weights ``1 / max(|r|, delta)``) give a starting scale, a bracket
    where the slope changes sign is grown around it, and bisection on the slope's sign
    pins the minimiser down; finally ``b = median(g - s p)``.
    """
    fit = _lsq_scale_shift(p, g)
    if fit is None:
        return None
    s, b = fit
    mag = float(g.abs().mean()) or 1.0
    delta = 1e-9 * mag
    for _ in range(irls_iters):
        w = 1.0 / (g - (s * p + b)).abs().clamp_min(delta)
        new = _lsq_scale_shift(p, g, w)
        if new is None:
            break
        s, b = new

    def slope(scale: float) -> float:
        r = g - scale * p
        # The mid-point median balances the signs exactly (for even counts the lower median
        # would leave one zero residual and bias the slope).
        r = r - _median(r)
        return float(-(p * torch.sign(r)).sum())

    d0 = slope(s)
    if d0 == 0.0:
        return s, float(_median(g - s * p))
    # Grow a bracket [lo, hi] with slope(lo) < 0 < slope(hi).
    step = 1e-4 * max(abs(s), 1e-12)
    direction = -1.0 if d0 > 0 else 1.0
    other = s
    for _ in range(200):
        other = s + direction * step
        d1 = slope(other)
        if d1 == 0.0:
            return other, float(_median(g - other * p))
        if (d1 > 0) != (d0 > 0):
            break
        s, d0 = other, d1
        step *= 2.0
    lo, hi = (s, other) if d0 < 0 else (other, s)
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi) or hi - lo <= 1e-11 * max(abs(mid), 1e-300):
            break
        d = slope(mid)
        if d == 0.0:
            lo = hi = mid
            break
        if d < 0:
            lo = mid
        else:
            hi = mid
    s = 0.5 * (lo + hi)
    return s, float(_median(g - s * p))


def align_depth(
    pred: torch.Tensor,
    gt: torch.Tensor,
    mask: torch.Tensor,
    mode: str,
    *,
    min_disparity: float | None = None,
) -> DepthAlignment:
    """Align a depth prediction to ground truth by a scale (and shift), fitted on ``mask``.

    Modes (``p`` = ``pred``, ``g`` = ``gt`` restricted to ``mask``; all fits in float64):

    * ``"none"``: ``aligned = pred``; scale 1, shift 0.
    * ``"median"``: ``scale = median(g) / median(p)``, shift 0 (NumPy-style median).
    * ``"lsq_scale"``: ``scale = argmin sum (g - s p)^2 = <p, g> / <p, p>``, shift 0.
    * ``"lsq_scale_shift"``: ``argmin_{s, b} sum (g - (s p + b))^2`` in depth space.
    * ``"lsq_scale_shift_disparity"``: the same least squares on disparities
      ``1/p``, ``1/g`` (the usual protocol for affine-invariant disparity models); the
      aligned disparity ``s / pred + b`` is clamped to at least ``min_disparity`` and
      converted back, ``aligned = 1 / max(s / pred + b, min_disparity)``, so depth stays
      finite and positive (at most ``1 / min_disparity``). Default ``min_disparity`` is
      ``1 / (10 * max(g))``: aligned depth is capped at ten times the farthest valid GT
      depth. Pixels with ``pred <= 0`` (or non-finite) get ``aligned = 0`` (invalid).
      ``scale`` and ``shift`` are the disparity-space ``s`` (unitless) and ``b`` (1/m).
    * ``"l1_scale_shift"``: ``argmin_{s, b} sum |g - (s p + b)|`` (robust to outliers),
      solved exactly: the optimal shift for a scale is ``median(g - s p)``, and the
      remaining convex 1-D problem in ``s`` is solved by bisection on its slope (started
      from a few iteratively reweighted least-squares steps). It costs ~30 medians of the
      masked pixels (a few tenths of a second for a 640x480 frame on one CPU core).

    For the scale-and-shift modes, a prediction that is constant on the mask leaves
    scale and shift inseparable: a scale-only fit is used (shift 0) and a
    :class:`DegenerateAlignmentWarning` is emitted.

    Args:
        pred: predicted z-depth (any shape, e.g. (..., H, W)), metres up to the unknown
            scale/shift. The alignment is applied to every element, masked or not.
        gt: ground-truth z-depth, same shape as ``pred``, metres.
        mask: bool tensor, same shape; only True elements take part in the fit. Masked
            values of ``pred`` and ``gt`` must be finite (and positive for the disparity
            mode, and ``median(p) > 0`` for the median mode).
        mode: one of :data:`DEPTH_ALIGNMENT_MODES`.
        min_disparity: lower clamp of the aligned disparity (1/m), disparity mode only.

    Returns:
        :class:`DepthAlignment` (``aligned`` has ``pred``'s shape and dtype).

    Raises:
        GeometryError: unknown mode, shape/dtype mismatch, an empty mask (``field="mask"``),
            or invalid masked values.

    >>> gt = torch.tensor([1.0, 2.0, 4.0])
    >>> r = align_depth(gt / 2, gt, torch.ones(3, dtype=torch.bool), "median")
    >>> r.scale, r.aligned.tolist()
    (2.0, [1.0, 2.0, 4.0])
    """
    if mode not in DEPTH_ALIGNMENT_MODES:
        raise GeometryError(f"unknown mode {mode!r}; expected one of {DEPTH_ALIGNMENT_MODES}", field="mode")
    check_shape(pred, ["..."], "pred")
    check_shape(gt, list(pred.shape), "gt")
    check_shape(mask, list(pred.shape), "mask")
    if mask.dtype != torch.bool:
        raise GeometryError(f"mask must be a bool tensor, got {mask.dtype}", field="mask")
    if not bool(mask.any()):
        raise GeometryError("mask selects no pixels; nothing to align", field="mask")
    p = pred[mask].to(torch.float64)
    g = gt[mask].to(torch.float64)
    for name, v in (("pred", p), ("gt", g)):
        if not bool(torch.isfinite(v).all()):
            raise GeometryError("masked values must be finite (found NaN or inf)", field=name)

    if mode == "none":
        return DepthAlignment(aligned=pred.clone(), scale=1.0, shift=0.0)

    if mode == "lsq_scale_shift_disparity":
        for name, v in (("pred", p), ("gt", g)):
            if not bool((v > 0).all()):
                raise GeometryError("disparity alignment needs positive masked depths", field=name)
        s, b = _scale_shift_or_fallback(1.0 / p, 1.0 / g, "pred")
        floor = min_disparity if min_disparity is not None else 1.0 / (10.0 * float(g.max()))
        if not floor > 0:
            raise GeometryError(f"min_disparity must be positive, got {floor}", field="min_disparity")
        p_all = pred.to(torch.float64)
        valid = torch.isfinite(p_all) & (p_all > 0)
        safe = torch.where(valid, p_all, torch.ones_like(p_all))
        disp = (s / safe + b).clamp_min(floor)
        aligned = torch.where(valid, 1.0 / disp, torch.zeros_like(p_all))
        return DepthAlignment(aligned=aligned.to(pred.dtype), scale=s, shift=b)

    if mode == "median":
        mp = float(_median(p))
        if not mp > 0:
            raise GeometryError(f"median of the masked prediction must be positive, got {mp}", field="pred")
        s, b = float(_median(g)) / mp, 0.0
    elif mode == "lsq_scale":
        s, b = _lsq_scale(p, g, "pred"), 0.0
    elif mode == "lsq_scale_shift":
        s, b = _scale_shift_or_fallback(p, g, "pred")
    else:  # l1_scale_shift
        fit = _l1_scale_shift(p, g)
        if fit is None:
            warnings.warn(
                "align_depth: the prediction is constant on the masked pixels, so scale and shift "
                "are not separable; falling back to an L1 scale-only fit (shift = 0)",
                DegenerateAlignmentWarning,
                stacklevel=2,
            )
            s, b = _l1_scale(p, g), 0.0
        else:
            s, b = fit
    aligned = (s * pred.to(torch.float64) + b).to(pred.dtype)
    return DepthAlignment(aligned=aligned, scale=s, shift=b)


def _l1_scale(p: torch.Tensor, g: torch.Tensor) -> float:
    """``argmin_s sum |g - s p|``: the |p|-weighted median of ``g / p`` over ``p != 0``."""
    nz = p != 0
    if not bool(nz.any()):
        raise GeometryError("prediction is zero on every masked pixel; no scale can be fitted", field="pred")
    ratio = (g[nz] / p[nz])
    w = p[nz].abs()
    order = torch.argsort(ratio)
    ratio, w = ratio[order], w[order]
    cum = torch.cumsum(w, 0)
    k = int(torch.searchsorted(cum, 0.5 * cum[-1]))
    return float(ratio[min(k, ratio.numel() - 1)])
