"""Trajectory metrics: absolute trajectory error (ATE) and relative pose error (RPE).

Both follow ``evo`` (``evo_ape`` with ``--pose_relation trans_part`` and ``evo_rpe`` with
``--delta_unit f``) so that numbers are comparable with published tables:

* Alignment: the estimated camera centres are aligned to the reference centres with Umeyama's
  method, ``c_ref ~ s R c_est + t`` (``"sim3"``: with scale; ``"se3"``: ``s = 1``;
  ``"none"``: identity). The estimated poses become ``P'_i = [R R_i | s R c_i + t]``.
* ATE: per frame ``e_i = || c_ref_i - c'_est_i ||`` (metres), statistics over frames.
* RPE over frame pairs ``(i, j = i + delta)``: the relative motions ``Q_ij = Q_i^-1 Q_j``
  (reference) and ``P_ij = P'_i^-1 P'_j`` (aligned estimate) give the error
  ``E_ij = Q_ij^-1 P_ij``; the translation error is ``||trans(E_ij)||`` (metres) and the
  rotation error the angle of ``rot(E_ij)`` in degrees. ``all_pairs=True`` uses every
  ``i`` (evo ``--all_pairs``, the video-pose benchmarks' setting); ``False`` uses
  ``i = 0, delta, 2 delta, ...`` (evo's default).

Statistics as evo: ``rmse = sqrt(mean e^2)``, ``mean``, ``median``, ``std`` (population),
``min``, ``max``. Poses are ``cam2world`` (N, 4, 4), OpenCV axes, metres.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dynamicverse.errors import EvaluationError
from dynamicverse.eval._common import to_numpy

ALIGNS = ("sim3", "se3", "none")


@dataclass(frozen=True, eq=False)
class ErrorStats:
    """Summary statistics of a 1-D error array (evo's ``get_all_statistics``).

    Attributes:
        rmse, mean, median, std, min, max: floats in the unit of ``errors``.
        errors: (M,) float64 per-frame or per-pair errors.
    """

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    errors: np.ndarray = field(repr=False)

    @classmethod
    def from_errors(cls, errors: np.ndarray) -> "ErrorStats":
        e = np.asarray(errors, dtype=np.float64).reshape(-1)
        if e.size == 0:
            raise EvaluationError("no errors to summarise")
        return cls(
            rmse=math.sqrt(float(np.mean(e * e))),
            mean=float(np.mean(e)),
            median=float(np.median(e)),
            std=float(np.std(e)),
            min=float(np.min(e)),
            max=float(np.max(e)),
            errors=e,
        )

    def as_dict(self) -> dict[str, float]:
        """The statistics (without the error array) as a dict."""
        return {k: getattr(self, k) for k in ("rmse", "mean", "median", "std", "min", "max")}


@dataclass(frozen=True, eq=False)
class ATEResult(ErrorStats):
    """Absolute trajectory error (translation), metres.

    Attributes (besides :class:`ErrorStats`, whose ``errors`` are (N,) per-frame errors):
        align: the alignment used (``"sim3"``, ``"se3"`` or ``"none"``).
        scale, rotation, translation: the alignment ``s`` (float), ``R`` (3, 3) and ``t`` (3,)
            mapping the estimate into the reference frame (identity for ``"none"``).
        degenerate: the alignment was not unique (e.g. collinear or static camera centres).
        est_aligned: (N, 4, 4) float64 aligned estimated cam2world.
    """

    align: str = "sim3"
    scale: float = 1.0
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3), repr=False)
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3), repr=False)
    degenerate: bool = False
    est_aligned: np.ndarray = field(default=None, repr=False)  # type: ignore[assignment]


@dataclass(frozen=True, eq=False)
class RPEResult:
    """Relative pose error over frame pairs.

    Attributes:
        trans: :class:`ErrorStats` of translation errors, metres (``errors`` per pair).
        rot: :class:`ErrorStats` of rotation errors, degrees.
        pairs: (M, 2) int64 frame index pairs ``(i, i + delta)``.
        delta: the frame offset.
        align: the alignment used.
    """

    trans: ErrorStats
    rot: ErrorStats
    pairs: np.ndarray = field(repr=False)
    delta: int = 1
    align: str = "sim3"


def as_poses(x: Any, name: str) -> np.ndarray:
    """Convert a (N, 4, 4) numpy array / torch tensor of cam2world poses to float64 numpy.

    Raises:
        EvaluationError: wrong shape or non-finite values.
    """
    T = to_numpy(x)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise EvaluationError(f"expected (N, 4, 4) cam2world poses, got shape {T.shape}", field=name)
    if not np.isfinite(T).all():
        raise EvaluationError("poses must be finite (found NaN or inf)", field=name)
    return T


def _check_pair(est: Any, ref: Any) -> tuple[np.ndarray, np.ndarray]:
    P = as_poses(est, "est")
    Q = as_poses(ref, "ref")
    if len(P) != len(Q):
        raise EvaluationError(
            f"est has {len(P)} poses but ref has {len(Q)}; associate them first (e.g. by timestamp)", field="est"
        )
    if len(P) == 0:
        raise EvaluationError("empty trajectories", field="est")
    return P, Q


def align_trajectory(est: Any, ref: Any, align: str = "sim3") -> tuple[np.ndarray, float, np.ndarray, np.ndarray, bool]:
    """Align estimated poses to reference poses by their camera centres.

    Args:
        est: (N, 4, 4) estimated cam2world.
        ref: (N, 4, 4) reference cam2world, metres.
        align: ``"sim3"``, ``"se3"`` or ``"none"``.

    Returns:
        ``(est_aligned (N, 4, 4), s, R (3, 3), t (3,), degenerate)``.
    """
    if align not in ALIGNS:
        raise EvaluationError(f"unknown align {align!r}; expected one of {ALIGNS}", field="align")
    P, Q = _check_pair(est, ref)
    if align == "none":
        return P.copy(), 1.0, np.eye(3), np.zeros(3), False
    import torch

    from dynamicverse.geometry.alignment import DegenerateAlignmentWarning, umeyama_alignment

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DegenerateAlignmentWarning)
        a = umeyama_alignment(
            torch.from_numpy(P[:, :3, 3].copy()), torch.from_numpy(Q[:, :3, 3].copy()), with_scale=(align == "sim3")
        )
    aligned = a.apply_to_cam2world(torch.from_numpy(P)).numpy().astype(np.float64)
    return aligned, float(a.s), a.R.cpu().numpy().astype(np.float64), a.t.cpu().numpy().astype(np.float64), bool(a.degenerate)


def ate(est: Any, ref: Any, align: str = "sim3") -> ATEResult:
    """Absolute trajectory error: translation RMSE (and more) after aligning ``est`` to ``ref``.

    Args:
        est: (N, 4, 4) estimated cam2world (numpy or torch), any scale for ``"sim3"``.
        ref: (N, 4, 4) reference cam2world, metres; pose ``i`` of both is the same frame.
        align: ``"sim3"`` (Umeyama with scale), ``"se3"`` (rigid) or ``"none"``.

    Returns:
        :class:`ATEResult` with per-frame errors in metres.

    Raises:
        EvaluationError: shape/length mismatch, non-finite poses, unknown ``align``.
    """
    aligned, s, R, t, degenerate = align_trajectory(est, ref, align)
    Q = as_poses(ref, "ref")
    errors = np.linalg.norm(Q[:, :3, 3] - aligned[:, :3, 3], axis=-1)
    stats = ErrorStats.from_errors(errors)
    return ATEResult(
        **{k: getattr(stats, k) for k in ("rmse", "mean", "median", "std", "min", "max")},
        errors=stats.errors,
        align=align,
        scale=s,
        rotation=R,
        translation=t,
        degenerate=degenerate,
        est_aligned=aligned,
    )


def _relative(T: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """``T_i^-1 T_j`` for index arrays, using the rigid inverse."""
    Ri = T[i, :3, :3]
    ti = T[i, :3, 3]
    inv = np.zeros((len(i), 4, 4))
    inv[:, :3, :3] = np.swapaxes(Ri, -1, -2)
    inv[:, :3, 3] = -np.einsum("nji,nj->ni", Ri, ti)
    inv[:, 3, 3] = 1.0
    return inv @ T[j]


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angles of (..., 3, 3) rotation matrices in degrees (0..180).

    Uses ``atan2(|vee(R - R^T)| / 2, (trace(R) - 1) / 2)``, accurate for small and large angles.
    """
    R = np.asarray(R, dtype=np.float64)
    skew = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    sin = 0.5 * np.linalg.norm(skew, axis=-1)
    cos = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    return np.degrees(np.arctan2(sin, cos))


def rpe_pairs(n: int, delta: int, all_pairs: bool = True) -> np.ndarray:
    """Frame pairs of the RPE: (M, 2) int64 ``(i, i + delta)``.

    ``all_pairs=True``: every ``i`` with ``i + delta < n``; else ``i = 0, delta, 2 delta, ...``.
    """
    if all_pairs:
        i = np.arange(max(n - delta, 0))
    else:
        ids = np.arange(0, n, delta)
        i = ids[:-1]
    return np.stack([i, i + delta], axis=-1).astype(np.int64).reshape(-1, 2)


def rpe(est: Any, ref: Any, delta: int = 1, align: str = "sim3", *, all_pairs: bool = True) -> RPEResult:
    """Relative pose error between frame pairs ``(i, i + delta)``.

    Args:
        est: (N, 4, 4) estimated cam2world (numpy or torch).
        ref: (N, 4, 4) reference cam2world, metres.
        delta: frame offset of the pairs (>= 1).
        align: alignment applied to ``est`` first (``"sim3"``, ``"se3"``, ``"none"``); rigid
            alignments cancel in relative motions, the Sim(3) scale does not.
        all_pairs: every ``i`` (True) or ``i = 0, delta, 2 delta, ...`` (False, evo's default).

    Returns:
        :class:`RPEResult`: translation errors in metres, rotation errors in degrees.

    Raises:
        EvaluationError: ``delta < 1``, too few poses for one pair, shape/length mismatch.
    """
    if int(delta) != delta or delta < 1:
        raise EvaluationError(f"delta must be a positive integer, got {delta}", field="delta")
    delta = int(delta)
    aligned, *_ = align_trajectory(est, ref, align)
    Q = as_poses(ref, "ref")
    pairs = rpe_pairs(len(Q), delta, all_pairs)
    if len(pairs) == 0:
        raise EvaluationError(f"{len(Q)} poses give no frame pair with delta={delta}", field="delta")
    i, j = pairs[:, 0], pairs[:, 1]
    Q_rel = _relative(Q, i, j)
    P_rel = _relative(aligned, i, j)
    E = _relative(np.concatenate([Q_rel, P_rel]), np.arange(len(i)), np.arange(len(i)) + len(i))
    trans = np.linalg.norm(E[:, :3, 3], axis=-1)
    rot = rotation_angle_deg(E[:, :3, :3])
    return RPEResult(
        trans=ErrorStats.from_errors(trans),
        rot=ErrorStats.from_errors(rot),
        pairs=pairs,
        delta=delta,
        align=align,
    )
