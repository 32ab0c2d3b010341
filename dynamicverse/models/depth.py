"""Offline depth "models": a source's own depth, no depth at all, and realistic corruption.

* :class:`GivenDepth` wraps depth the source already has (ground truth, a sensor, or a
  prior computed elsewhere) as a :class:`~dynamicverse.models.base.DepthModel`.
* :class:`ConstantDepth` is the documented way to run the pipeline with NO depth prior.
  What can then be recovered, and what cannot:

  - Cameras: rotations, and translations up to ONE unknown global scale factor, provided the
    camera translates (parallax). With a purely rotating or static camera translation and
    depth are unobservable (only rotations and, with rotation, the focal length).
  - Metric scale: cannot be recovered from images alone. The constant prior only fixes the
    gauge (the reconstruction is expressed in units where the typical depth is ``value``);
    scale-dependent quantities (metric depth, speeds, object sizes) are off by that unknown
    factor.
  - Depth: only where static points are triangulated by bundle adjustment (tracked static
    pixels with enough parallax), again up to the global scale. Elsewhere (untracked,
    textureless or dynamic pixels) the "depth" is the constant itself and meaningless;
    dynamic objects' depth is unobservable from a monocular video without a prior.
  - Intrinsics: :class:`ConstantDepth` gives no intrinsics (``K=None``); the focal length must
    come from metadata or be estimated by the bundle adjustment (observable with rotation).

* :func:`corrupt_depth_prior` degrades ground truth the way real monocular priors are wrong,
  for the accuracy suite.
"""

from __future__ import annotations

import numpy as np

from dynamicverse.errors import SchemaError
from dynamicverse.models.base import DepthPrediction, check_frames

__all__ = ["ConstantDepth", "GivenDepth", "corrupt_depth_prior"]


class GivenDepth:
    """A :class:`DepthModel` returning depth the source already has.

    Args:
        depth: (T, H, W) metric z-depth in metres, 0 = invalid (e.g. ground truth or a sensor).
        K: (3, 3) intrinsics that go with it, or None.
        source: provenance string put into :attr:`DepthPrediction.source`.
        confidence: optional (T, H, W) confidence passed through.

    ``predict(frames)`` checks that ``frames`` has the depth's T, H and W and returns the
    wrapped arrays (as float32 / float64 copies).
    """

    def __init__(self, depth, K=None, source: str = "ground_truth", *, confidence=None):
        depth = np.asarray(depth, dtype=np.float32)
        if depth.ndim != 3:
            raise SchemaError(f"expected depth (T, H, W), got shape {depth.shape}", field="depth")
        bad = ~np.isfinite(depth) | (depth < 0)
        if bad.any():
            raise SchemaError(
                f"depth must be finite and >= 0 (0 = invalid), got {int(bad.sum())} bad values", field="depth"
            )
        self.depth = depth
        self.K = None if K is None else np.asarray(K, dtype=np.float64)
        if self.K is not None and self.K.shape != (3, 3):
            raise SchemaError(f"expected K (3, 3), got shape {self.K.shape}", field="K")
        self.confidence = None if confidence is None else np.asarray(confidence, dtype=np.float32)
        self.source = str(source)

    def predict(self, frames: np.ndarray) -> DepthPrediction:
        frames = check_frames(frames)
        if frames.shape[:3] != self.depth.shape:
            raise SchemaError(
                f"frames {frames.shape[:3]} do not match the wrapped depth {self.depth.shape} (T, H, W)", field="frames"
            )
        return DepthPrediction(
            depth=self.depth.copy(),
            K=None if self.K is None else self.K.copy(),
            confidence=None if self.confidence is None else self.confidence.copy(),
            source=self.source,
        )

    def __repr__(self) -> str:
        return f"GivenDepth(shape={self.depth.shape}, source={self.source!r})"


class ConstantDepth:
    """No depth prior: every pixel gets ``value`` metres, no intrinsics, zero confidence.

    Use it to run the pipeline without any depth model; see the module docstring for what can
    then be recovered (cameras up to an unknown global scale when the camera translates; depth
    only at triangulated static points; never metric scale).
    """

    def __init__(self, value: float = 1.0):
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"value must be a positive finite depth in metres, got {value!r}")
        self.value = float(value)

    def predict(self, frames: np.ndarray) -> DepthPrediction:
        frames = check_frames(frames)
        T, H, W = frames.shape[:3]
        return DepthPrediction(
            depth=np.full((T, H, W), self.value, np.float32),
            K=None,
            confidence=np.zeros((T, H, W), np.float32),
            source=f"constant:{self.value:g}",
        )

    def __repr__(self) -> str:
        return f"ConstantDepth(value={self.value:g})"


def _standardise(x: np.ndarray, axis=None) -> np.ndarray:
    x = x - x.mean(axis=axis, keepdims=True)
    sd = x.std(axis=axis, keepdims=True)
    return np.divide(x, sd, out=np.zeros_like(x), where=sd > 0)


def corrupt_depth_prior(
    depth,
    K,
    seed: int,
    scale_drift: float = 0.1,
    noise: float = 0.05,
    focal_error: float = 0.2,
    *,
    correlation_px: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth depth and intrinsics corrupted the way real monocular priors are wrong.

    ``out[t] = depth[t] * exp(scale_drift * a[t] + noise * n[t])`` where

    * ``a`` (T,) is a SMOOTH per-frame log-scale drift: white noise blurred over time with a
      Gaussian of sigma ``max(1, T / 8)`` frames, standardised to mean 0 and standard deviation
      exactly 1 over the frames (for T >= 2; a single frame gets ``a = 0``), so the per-frame
      scale has log-standard-deviation ``scale_drift`` and no overall bias;
    * ``n[t]`` (H, W) is spatially correlated multiplicative noise: white noise blurred with a
      Gaussian of sigma ``correlation_px`` (default ``max(H, W) / 32`` pixels), standardised per
      frame to mean 0 and standard deviation exactly 1, independent between frames;

    invalid pixels (0) stay 0. The intrinsics get both focal lengths multiplied by
    ``1 + focal_error`` or ``1 - focal_error`` (the sign drawn from ``seed``), principal
    point unchanged. Deterministic per ``seed``.

    Returns:
        ``(depth (T, H, W) float32, K (3, 3) float64)``.
    """
    from scipy.ndimage import gaussian_filter, gaussian_filter1d

    d = np.asarray(depth, dtype=np.float32)
    squeeze = d.ndim == 2
    if squeeze:
        d = d[None]
    if d.ndim != 3:
        raise SchemaError(f"expected depth (T, H, W) or (H, W), got shape {d.shape}", field="depth")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise SchemaError(f"expected K (3, 3), got shape {K.shape}", field="K")
    for name, v in (("scale_drift", scale_drift), ("noise", noise), ("focal_error", focal_error)):
        if not (np.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
    if focal_error >= 1:
        raise ValueError(f"focal_error must be < 1, got {focal_error!r}")
    T, H, W = d.shape
    rng = np.random.default_rng(int(seed))
    sign = 1.0 if rng.random() < 0.5 else -1.0
    a = rng.standard_normal(T)
    if T >= 2:
        a = _standardise(gaussian_filter1d(a, sigma=max(1.0, T / 8.0), mode="reflect"))
    else:
        a = np.zeros(1)
    sigma = float(correlation_px) if correlation_px is not None else max(H, W) / 32.0
    n = rng.standard_normal((T, H, W))
    n = gaussian_filter(n, sigma=(0.0, sigma, sigma), mode="reflect")
    n = _standardise(n, axis=(1, 2))
    factor = np.exp(scale_drift * a[:, None, None] + noise * n)
    out = np.where(d > 0, d * factor, 0.0).astype(np.float32)
    K2 = K.copy()
    K2[0, 0] *= 1.0 + sign * focal_error
    K2[1, 1] *= 1.0 + sign * focal_error
    return (out[0] if squeeze else out), K2
