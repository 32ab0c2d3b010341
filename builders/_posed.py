"""Helpers shared by the builders of posed sources (4D datasets and camera-annotated videos).

Pinhole intrinsics, checks of the cameras a source file holds, and the clean-up of poses
stored at reduced precision (the geometry core's conventions are called on numpy arrays
through :func:`dynamicverse.geometry.numpy_api.call_numpy`). Every problem raises
:class:`~dynamicverse.errors.BuilderError` naming the file, scene, frame and field (errors of
reading the files themselves: :func:`dynamicverse.builders._common.reading`). Conventions
(docs/conventions.md): OpenCV camera axes, ``cam2world`` 4x4 float64 on column vectors, metres,
intrinsics in pixels with pixel centres at integer coordinates.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from dynamicverse.errors import BuilderError
from dynamicverse.geometry.numpy_api import call_numpy

#: Tolerance on ``R^T R = I`` of rotations read from a source (the schema's own tolerance).
ROTATION_TOLERANCE = 1e-4
#: Tolerance for estimated poses (SfM / learned), orthonormal to float32 precision only; they are re-orthonormalised.
ESTIMATE_ROTATION_TOLERANCE = 1e-3


def pinhole_matrix(fx, fy, cx, cy) -> np.ndarray:
    """Float64 pinhole intrinsics ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``, pixels.

    Args:
        fx, fy, cx, cy: focal lengths and principal point in pixels: numbers, or arrays of one
            shape ``(...)`` (e.g. ``(T,)``, one value per frame), broadcast together.

    Returns:
        (3, 3) for numbers, (..., 3, 3) for arrays.
    """
    fx, fy, cx, cy = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (fx, fy, cx, cy)))
    K = np.zeros(fx.shape + (3, 3))
    K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2], K[..., 2, 2] = fx, fy, cx, cy, 1.0
    return K


def intrinsics_option(builder: str, options: Mapping, name: str = "intrinsics") -> np.ndarray | None:
    """``options[name]`` given as ``[fx, fy, cx, cy]`` (pixels) -> (3, 3) float64 K; ``None`` when absent."""
    value = options.get(name)
    if value is None:
        return None
    try:
        fx, fy, cx, cy = (float(v) for v in value)
    except (TypeError, ValueError):
        raise BuilderError(f"{builder}: expected {name} as [fx, fy, cx, cy] in pixels, got {value!r}", field=name) from None
    if not (fx > 0 and fy > 0 and np.isfinite([fx, fy, cx, cy]).all()):
        raise BuilderError(f"{builder}: expected positive finite focal lengths in {name}, got {value!r}", field=name)
    return pinhole_matrix(fx, fy, cx, cy)


def check_world2cam(world2cam: np.ndarray, *, file: str, scene: str, field: str, tol: float = ROTATION_TOLERANCE) -> np.ndarray:
    """Validate (T, 4, 4) rigid transforms read from a source and return them as float64.

    Raises:
        BuilderError: wrong shape, a non-finite value, a bottom row other than ``[0 0 0 1]``, or a
            rotation block that is not orthonormal with determinant +1 (within ``tol``); the error
            names the first bad frame.
    """
    T = np.asarray(world2cam, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise BuilderError(f"expected (T, 4, 4) matrices, got shape {T.shape}", file=file, scene=scene, field=field)
    for i, M in enumerate(T):
        if not np.isfinite(M).all():
            raise BuilderError("non-finite value in the pose", file=file, scene=scene, frame=i, field=field)
        if not np.allclose(M[3], [0.0, 0.0, 0.0, 1.0], atol=tol):
            raise BuilderError(f"expected a bottom row [0 0 0 1], got {M[3].tolist()}", file=file, scene=scene, frame=i, field=field)
        R = M[:3, :3]
        err = float(np.abs(R.T @ R - np.eye(3)).max())
        if err > tol or np.linalg.det(R) <= 0:
            raise BuilderError(
                f"expected a rotation (orthonormal, det +1) within {tol:g}, got |R^T R - I| = {err:.3g}, det {np.linalg.det(R):.3g}",
                file=file, scene=scene, frame=i, field=field,
            )
    return T


def homogeneous(world2cam: np.ndarray) -> np.ndarray:
    """(N, 4, 4) float64 transforms of (N, 3, 4) ``[R | t]`` or (N, 4, 4) matrices: their top three
    rows with the bottom row ``[0, 0, 0, 1]``."""
    world2cam = np.asarray(world2cam, dtype=np.float64)
    T = np.tile(np.eye(4), (len(world2cam), 1, 1))
    T[:, :3, :] = world2cam[:, :3, :]
    return T


def orthonormal_world2cam_to_cam2world(world2cam: np.ndarray) -> np.ndarray:
    """``cam2world`` of world-to-camera matrices whose rotations are stored at reduced precision
    (float16 exports, float32 estimates).

    The rotation blocks are replaced by their nearest rotations (:func:`nearest_rotations`), the
    bottom rows by ``[0, 0, 0, 1]`` (:func:`homogeneous`), and the transforms inverted
    (:func:`dynamicverse.geometry.conventions.world2cam_to_cam2world`).

    Args:
        world2cam: (N, 3, 4) or (N, 4, 4) world-to-camera ``[R | t]``, OpenCV axes, finite.

    Returns:
        (N, 4, 4) float64 camera-to-world poses, in the units of ``t``.
    """
    from dynamicverse.geometry.conventions import world2cam_to_cam2world

    E = homogeneous(world2cam)
    E[:, :3, :3] = nearest_rotations(E[:, :3, :3])
    return call_numpy(world2cam_to_cam2world, E)


def nearest_rotations(R: np.ndarray) -> np.ndarray:
    """The rotation closest (Frobenius norm) to each of (..., 3, 3) nearly orthonormal matrices.

    For matrices stored at reduced precision (e.g. float16): ``U V^T`` of the SVD ``R = U S V^T``,
    with the sign fixed so that the determinant is +1.
    """
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=np.float64))
    D = np.ones(U.shape[:-1])
    D[..., -1] = np.sign(np.linalg.det(U @ Vt))
    return (U * D[..., None, :]) @ Vt


def corner_origin_to_pixel_centres(K: np.ndarray) -> np.ndarray:
    """Intrinsics whose pixel coordinates start at the top-left image *corner* to ours.

    Renderers' sensor models (Blender, game engines) and many dataset tools measure continuous
    image coordinates from the top-left corner of the top-left pixel, so the image centre is
    ``(W/2, H/2)``; ours put that pixel's centre at ``(0, 0)`` (image centre ``((W-1)/2, (H-1)/2)``).
    A point at ``u_corner`` is at ``u = u_corner - 1/2`` here, hence ``cx' = cx - 1/2``,
    ``cy' = cy - 1/2``; focal lengths and skew are unchanged.

    Args:
        K: (..., 3, 3) intrinsics in pixels with ``K[..., 2, :] = [0, 0, 1]``.

    Returns:
        (..., 3, 3) float64 intrinsics in our pixel convention.
    """
    out = np.array(K, dtype=np.float64, copy=True)
    out[..., 0, 2] -= 0.5
    out[..., 1, 2] -= 0.5
    return out


def check_intrinsics(K: np.ndarray, *, file: str, scene: str, field: str = "intrinsics") -> np.ndarray:
    """Validate (T, 3, 3) pinhole intrinsics (finite, positive focal lengths, last row ``[0 0 1]``).

    Raises:
        BuilderError: naming the first bad frame.
    """
    K = np.asarray(K, dtype=np.float64)
    if K.ndim != 3 or K.shape[1:] != (3, 3):
        raise BuilderError(f"expected (T, 3, 3) intrinsics, got shape {K.shape}", file=file, scene=scene, field=field)
    for i, M in enumerate(K):
        if not np.isfinite(M).all() or M[0, 0] <= 0 or M[1, 1] <= 0 or not np.allclose(M[2], [0.0, 0.0, 1.0]) or M[1, 0] != 0:
            raise BuilderError(
                f"expected finite pinhole intrinsics with positive focal lengths and last row [0 0 1], got {M.tolist()}",
                file=file, scene=scene, frame=i, field=field,
            )
    return K

