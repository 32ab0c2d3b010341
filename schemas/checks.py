"""Validation helpers shared by the schema dataclasses.

Each raises :class:`~dynamicverse.errors.SchemaError` naming the field and saying what was
expected and what came; the caller adds scene and frame.
"""

from __future__ import annotations

import numpy as np

from dynamicverse.errors import SchemaError

#: Tolerance on ``R^T R = I`` for rotation blocks of ``cam2world`` and boxes.
ROTATION_TOLERANCE = 1e-4


def as_array(value, field: str, shape: tuple, dtype, *, finite: bool = True) -> np.ndarray:
    """Return ``value`` as an array of ``dtype`` and exactly ``shape`` (``-1`` = any size).

    Integer and boolean targets refuse lossy conversions from floats.
    """
    arr = np.asarray(value)
    if len(arr.shape) != len(shape) or any(s != -1 and s != a for s, a in zip(shape, arr.shape)):
        want = "(" + ", ".join("N" if s == -1 else str(s) for s in shape) + ")"
        raise SchemaError(f"expected shape {want}, got {tuple(arr.shape)}", field=field)
    target = np.dtype(dtype)
    if target.kind in "uib" and arr.dtype.kind == "f":
        raise SchemaError(f"expected dtype {target}, got floating point {arr.dtype}", field=field)
    if target.kind == "b" and arr.dtype.kind != "b":
        raise SchemaError(f"expected dtype bool, got {arr.dtype}", field=field)
    if finite and arr.dtype.kind == "f" and not np.isfinite(arr).all():
        bad = int((~np.isfinite(arr)).sum())
        raise SchemaError(f"expected finite values, got {bad} NaN/inf", field=field)
    if target.kind in "ui" and arr.size:
        info = np.iinfo(target)
        lo, hi = arr.min(), arr.max()
        if lo < info.min or hi > info.max:
            raise SchemaError(f"expected values in [{info.min}, {info.max}] for {target}, got [{lo}, {hi}]", field=field)
    return arr.astype(target, copy=False)


def check_rotation(R: np.ndarray, field: str) -> None:
    """``R`` (..., 3, 3) must be orthonormal with determinant +1."""
    err = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max() if R.size else 0.0
    if err > ROTATION_TOLERANCE:
        raise SchemaError(f"expected an orthonormal rotation (|R^T R - I| <= {ROTATION_TOLERANCE}), got error {err:.3g}", field=field)
    det = np.linalg.det(R)
    if np.any(det <= 0):
        raise SchemaError(f"expected a proper rotation (det = +1), got det {np.min(det):.3g}", field=field)


def check_intrinsics(K: np.ndarray, field: str = "K") -> None:
    """``K`` (3, 3): positive focal lengths, zero below the diagonal, last row ``[0, 0, 1]``."""
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise SchemaError(f"expected positive focal lengths, got fx={K[0, 0]}, fy={K[1, 1]}", field=field)
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise SchemaError(f"expected an upper-triangular K with K[2] = [0, 0, 1], got {K.tolist()}", field=field)


def check_rigid(T: np.ndarray, field: str = "cam2world") -> None:
    """``T`` (4, 4): last row ``[0, 0, 0, 1]`` and an orthonormal rotation block."""
    if not np.array_equal(T[3], [0.0, 0.0, 0.0, 1.0]):
        raise SchemaError(f"expected last row [0, 0, 0, 1], got {T[3].tolist()}", field=field)
    check_rotation(T[:3, :3], field)


def check_unit_quaternions(q: np.ndarray, field: str) -> None:
    """``q`` (..., 4) wxyz quaternions of unit norm (within 1e-6)."""
    norms = np.linalg.norm(q, axis=-1)
    if norms.size and np.abs(norms - 1).max() > 1e-6:
        raise SchemaError(f"expected unit quaternions (wxyz), got norms in [{norms.min():.6g}, {norms.max():.6g}]", field=field)
