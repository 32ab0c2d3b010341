"""Unit quaternions in ``wxyz`` order (scalar first) and rotation matrices.

A quaternion ``q = (w, x, y, z)`` with ``|q| = 1`` rotates column vectors by
``R(q)`` (Hamilton convention, right-handed; the same rotation as
``scipy.spatial.transform.Rotation.from_quat([x, y, z, w])`` -- note SciPy's ``xyzw``
order). ``q`` and ``-q`` are the same rotation; :func:`matrix_to_quaternion_wxyz` returns
the one with ``w >= 0``.
"""

from __future__ import annotations

import torch

from dynamicverse.errors import GeometryError
from dynamicverse.geometry.checks import check_shape

__all__ = [
    "matrix_to_quaternion_wxyz",
    "quaternion_multiply_wxyz",
    "quaternion_wxyz_to_matrix",
    "standardize_quaternion_wxyz",
]


def quaternion_wxyz_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices of quaternions ``(w, x, y, z)``.

    With ``s = 2 / |q|^2`` (so non-unit quaternions are treated as their normalisation)::

        R = [[1 - s(y^2+z^2),   s(xy - wz),       s(xz + wy)    ],
             [s(xy + wz),       1 - s(x^2+z^2),   s(yz - wx)    ],
             [s(xz - wy),       s(yz + wx),       1 - s(x^2+y^2)]]

    Args:
        q: (..., 4) quaternions, scalar first; any non-zero norm.

    Returns:
        (..., 3, 3) rotation matrices (column-vector convention), same dtype.

    Raises:
        GeometryError: if a quaternion is zero (``field="q"``).

    >>> quaternion_wxyz_to_matrix(torch.tensor([0.0, 0.0, 0.0, 1.0])).tolist()  # 180 deg about z
    [[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]]
    """
    check_shape(q, ["...", 4], "q")
    if not q.is_floating_point():
        raise GeometryError(f"expected a floating-point tensor, got {q.dtype}", field="q")
    norm_sq = (q * q).sum(-1)
    if not bool((norm_sq > 0).all()):
        raise GeometryError("quaternion has zero norm", field="q")
    w, x, y, z = q.unbind(-1)
    s = 2.0 / norm_sq
    rows = [
        1 - s * (y * y + z * z), s * (x * y - w * z), s * (x * z + w * y),
        s * (x * y + w * z), 1 - s * (x * x + z * z), s * (y * z - w * x),
        s * (x * z - w * y), s * (y * z + w * x), 1 - s * (x * x + y * y),
    ]  # fmt: skip
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


def quaternion_multiply_wxyz(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``a b`` of quaternions ``(w, x, y, z)``: the rotation ``b`` then ``a``.

    ``R(a b) = R(a) @ R(b)`` (:func:`quaternion_wxyz_to_matrix`); for unit inputs the product
    is a unit quaternion (up to rounding), not sign-standardised. Formula::

        (a b).w = aw bw - ax bx - ay by - az bz
        (a b).x = aw bx + ax bw + ay bz - az by
        (a b).y = aw by - ax bz + ay bw + az bx
        (a b).z = aw bz + ax by - ay bx + az bw

    Args:
        a: (..., 4) quaternions, scalar first.
        b: (..., 4) quaternions, scalar first; the batch dimensions of ``a`` and ``b`` broadcast.

    Returns:
        (..., 4) products, scalar first, in the promoted dtype of ``a`` and ``b``.

    >>> q = torch.tensor([0.0, 0.0, 0.0, 1.0])  # 180 deg about z
    >>> quaternion_multiply_wxyz(q, q).tolist()  # 360 deg: -identity, the same rotation as identity
    [-1.0, 0.0, 0.0, 0.0]
    """
    check_shape(a, ["...", 4], "a")
    check_shape(b, ["...", 4], "b")
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )


def standardize_quaternion_wxyz(q: torch.Tensor) -> torch.Tensor:
    """Canonical sign: flip ``q`` to ``-q`` where ``w < 0``.

    Where ``w == 0`` exactly (180-degree rotations), the first non-zero of ``x, y, z`` is
    made positive, so the result is unique.

    Args:
        q: (..., 4) quaternions ``(w, x, y, z)``.

    Returns:
        (..., 4), same rotation, ``w >= 0``.
    """
    check_shape(q, ["...", 4], "q")
    with torch.no_grad():
        key = q[..., 3]
        for i in (2, 1, 0):
            key = torch.where(q[..., i] != 0, q[..., i], key)
        sign = torch.where(key < 0, -1.0, 1.0).to(q.dtype)
    return q * sign.unsqueeze(-1)


def matrix_to_quaternion_wxyz(R: torch.Tensor) -> torch.Tensor:
    """Unit quaternions ``(w, x, y, z)`` of rotation matrices, with ``w >= 0``.

    Shepperd's method: the symmetric matrix ``N = 4 q q^T`` has entries linear in ``R``
    (diagonal ``1 + tr R``, ``1 + R00 - R11 - R22``, ``1 - R00 + R11 - R22``,
    ``1 - R00 - R11 + R22``; off-diagonal sums/differences of opposite entries of ``R``).
    The row with the largest diagonal entry (``>= 1`` for a rotation, so never a small
    denominator) gives ``q = N[k] / (2 sqrt(N[k, k]))``. The result is renormalised
    (tolerating slightly non-orthonormal input) and its sign made canonical with
    :func:`standardize_quaternion_wxyz`.

    Args:
        R: (..., 3, 3) rotation matrices.

    Returns:
        (..., 4) unit quaternions, scalar first, same dtype.

    >>> matrix_to_quaternion_wxyz(torch.eye(3)).tolist()
    [1.0, 0.0, 0.0, 0.0]
    """
    check_shape(R, ["...", 3, 3], "R")
    if not R.is_floating_point():
        raise GeometryError(f"expected a floating-point tensor, got {R.dtype}", field="R")
    r00, r01, r02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    r10, r11, r12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    r20, r21, r22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    N = torch.stack(
        [
            1 + r00 + r11 + r22, r21 - r12, r02 - r20, r10 - r01,
            r21 - r12, 1 + r00 - r11 - r22, r01 + r10, r02 + r20,
            r02 - r20, r01 + r10, 1 - r00 + r11 - r22, r12 + r21,
            r10 - r01, r02 + r20, r12 + r21, 1 - r00 - r11 + r22,
        ],  # fmt: skip
        dim=-1,
    ).reshape(*R.shape[:-2], 4, 4)
    diag = torch.diagonal(N, dim1=-2, dim2=-1)
    k = diag.argmax(dim=-1)
    row = torch.take_along_dim(N, k[..., None, None].expand(*N.shape[:-2], 1, 4), dim=-2).squeeze(-2)
    pivot = torch.take_along_dim(diag, k[..., None], dim=-1).clamp_min(torch.finfo(R.dtype).tiny)
    q = row / (2 * torch.sqrt(pivot))
    q = q / q.norm(dim=-1, keepdim=True)
    return standardize_quaternion_wxyz(q)
