"""Lie groups SO(3), SE(3) and Sim(3): exponential and logarithm maps, composition, inverse.

Conventions (see docs/geometry.md):

* Rotation vectors ``omega`` (..., 3) are axis * angle in radians, right-handed.
* Matrices are (..., 4, 4) acting on column vectors, ``x' = s R x + t`` (``s = 1`` for SE(3)).
* Tangent vectors put the translation part first: SE(3) ``xi = [rho, omega]`` (..., 6),
  Sim(3) ``xi = [rho, omega, log_scale]`` (..., 7). ``rho`` is *not* the translation of
  the resulting matrix; that is ``t = V rho`` (SE(3)) or ``t = W rho`` (Sim(3)).
* Everything is batched over leading dims, works in float32 and float64 and is
  differentiable. Small angles use Taylor expansions in ``theta^2`` (no square root of
  zero, so gradients at the identity are finite and exact); :func:`so3_log` is accurate up
  to and including ``theta = pi`` (it reads the axis from the symmetric part of ``R``).
"""

from __future__ import annotations

import torch

from dynamicverse.errors import GeometryError
from dynamicverse.geometry.checks import check_shape

__all__ = [
    "compose",
    "invert",
    "se3_exp",
    "se3_log",
    "sim3_exp",
    "sim3_log",
    "so3_exp",
    "so3_hat",
    "so3_log",
    "so3_vee",
]


def _taylor_threshold(dtype: torch.dtype) -> float:
    """``theta^2`` below which the exp-side coefficients use their Taylor series.

    The series are kept to ``theta^6``; at this threshold their truncation error is below
    the dtype's resolution, and the closed forms above it lose at most ~1e-12 (float64) to
    cancellation, in terms that are themselves multiplied by ``theta^2``.
    """
    return 1e-3 if dtype == torch.float64 else 1e-1


def so3_hat(omega: torch.Tensor) -> torch.Tensor:
    """Skew-symmetric matrix of a 3-vector: ``hat(w) @ x == cross(w, x)``.

    Args:
        omega: (..., 3).

    Returns:
        (..., 3, 3) skew-symmetric matrices.

    >>> so3_hat(torch.tensor([1.0, 2.0, 3.0])).tolist()
    [[0.0, -3.0, 2.0], [3.0, 0.0, -1.0], [-2.0, 1.0, 0.0]]
    """
    check_shape(omega, ["...", 3], "omega")
    x, y, z = omega.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(*omega.shape[:-1], 3, 3)


def so3_vee(K: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`so3_hat`, reading the antisymmetric part: ``vee((K - K^T) / 2)``.

    Args:
        K: (..., 3, 3).

    Returns:
        (..., 3).
    """
    check_shape(K, ["...", 3, 3], "K")
    return 0.5 * torch.stack(
        [K[..., 2, 1] - K[..., 1, 2], K[..., 0, 2] - K[..., 2, 0], K[..., 1, 0] - K[..., 0, 1]], dim=-1
    )


def _exp_coefficients(theta_sq: torch.Tensor, need_c: bool = False):
    """``A = sin(t)/t``, ``B = (1 - cos t)/t^2`` and optionally ``C = (t - sin t)/t^3``.

    Evaluated from ``theta_sq = t^2``; Taylor series below the threshold (with safe inputs
    to the closed form so that no NaN reaches the gradients of the unused branch).
    """
    small = theta_sq < _taylor_threshold(theta_sq.dtype)
    x = torch.where(small, torch.zeros_like(theta_sq), theta_sq)
    t = torch.sqrt(torch.where(small, torch.ones_like(theta_sq), theta_sq))
    sin_t = torch.sin(t)
    half_sin = torch.sin(0.5 * t)
    xs = torch.where(small, theta_sq, torch.zeros_like(theta_sq))
    A_taylor = 1 - xs / 6 * (1 - xs / 20 * (1 - xs / 42))
    B_taylor = 0.5 - xs / 24 * (1 - xs / 30 * (1 - xs / 56))
    A = torch.where(small, A_taylor, sin_t / t)
    B = torch.where(small, B_taylor, 2 * half_sin * half_sin / torch.where(small, torch.ones_like(x), x))
    if not need_c:
        return A, B
    C_taylor = 1.0 / 6 - xs / 120 * (1 - xs / 42 * (1 - xs / 72))
    C = torch.where(small, C_taylor, (t - sin_t) / (t * t * t))
    return A, B, C


def so3_exp(omega: torch.Tensor) -> torch.Tensor:
    """Rotation matrix of a rotation vector (Rodrigues' formula).

    ``R = I + A K + B K^2`` with ``K = hat(omega)``, ``A = sin(t)/t``,
    ``B = (1 - cos t)/t^2``, ``t = |omega|`` (radians).

    Args:
        omega: (..., 3) axis-angle vectors, radians.

    Returns:
        (..., 3, 3) rotation matrices, same dtype.

    >>> R = so3_exp(torch.tensor([0.0, 0.0, torch.pi / 2], dtype=torch.float64))
    >>> (R @ torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)).round(decimals=12).tolist()
    [0.0, 1.0, 0.0]
    """
    check_shape(omega, ["...", 3], "omega")
    theta_sq = (omega * omega).sum(-1)
    A, B = _exp_coefficients(theta_sq)
    K = so3_hat(omega)
    # K^2 = w w^T - |w|^2 I
    K2 = omega.unsqueeze(-1) * omega.unsqueeze(-2) - theta_sq[..., None, None] * torch.eye(
        3, dtype=omega.dtype, device=omega.device
    )
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device)
    return eye + A[..., None, None] * K + B[..., None, None] * K2


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """Rotation vector of a rotation matrix, angle in ``[0, pi]``.

    The angle is ``atan2(|v|, (tr R - 1)/2)`` with ``v = vee((R - R^T)/2) = sin(t) n``
    (accurate over the whole range, unlike ``acos``). Then:

    * small angles: ``omega = v * t / sin(t)`` with the series of ``asin(s)/s`` in ``s^2``;
    * general angles: ``omega = v * t / |v|``;
    * angles beyond ~134 degrees (``cos t < -0.7``), where ``v`` vanishes: the axis is read
      from the symmetric part, ``(R + R^T)/2 - cos(t) I = (1 - cos t) n n^T`` -- its
      column with the largest diagonal entry is ``n`` up to sign -- and the sign is taken
      from ``v``. At exactly ``pi`` both signs are valid logarithms; the one returned has a
      positive component along the column chosen.

    Gradients are exact except at ``t = pi``, where the log is not differentiable.

    Args:
        R: (..., 3, 3) rotation matrices (orthonormal, det +1; small deviations are tolerated).

    Returns:
        (..., 3) rotation vectors, radians, same dtype.
    """
    check_shape(R, ["...", 3, 3], "R")
    dtype = R.dtype
    v = so3_vee(R)
    trace = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    c = (0.5 * (trace - 1)).clamp(-1.0, 1.0)
    s_sq = (v * v).sum(-1)
    with torch.no_grad():
        small_thresh = 1e-4 if dtype == torch.float64 else 1e-2
        small = (s_sq < small_thresh) & (c > 0)
        near_pi = (c < -0.7) & ~small
        regular = ~small & ~near_pi

    # Small angles: asin(s)/s = 1 + s^2/6 + 3 s^4/40 + 5 s^6/112 + 35 s^8/1152.
    xs = torch.where(small, s_sq, torch.zeros_like(s_sq))
    f_small = 1 + xs * (1.0 / 6 + xs * (3.0 / 40 + xs * (5.0 / 112 + xs * (35.0 / 1152))))

    # General angles: t / |v| with a safe |v|.
    s_safe = torch.sqrt(torch.where(regular, s_sq, torch.ones_like(s_sq)))
    c_safe = torch.where(regular, c, torch.zeros_like(c))
    f_regular = torch.atan2(s_safe, c_safe) / s_safe
    f = torch.where(small, f_small, f_regular)
    omega_main = v * f.unsqueeze(-1)

    # Near pi: axis from the symmetric part.
    eye = torch.eye(3, dtype=dtype, device=R.device)
    pi_default = torch.diag(torch.tensor([2.0, 0.0, 0.0], dtype=dtype, device=R.device))
    Bsym = 0.5 * (R + R.transpose(-1, -2)) - c[..., None, None] * eye
    Bsym = torch.where(near_pi[..., None, None], Bsym, pi_default)
    diag = torch.diagonal(Bsym, dim1=-2, dim2=-1)
    k = diag.argmax(dim=-1, keepdim=True)  # (..., 1)
    col = torch.take_along_dim(Bsym, k.unsqueeze(-2).expand(*Bsym.shape[:-2], 3, 1), dim=-1).squeeze(-1)
    n = col / col.norm(dim=-1, keepdim=True)
    with torch.no_grad():
        sign = torch.where((n * v).sum(-1) < 0, -1.0, 1.0).to(dtype)
    theta_pi = _atan2_pi(s_sq, c, near_pi)
    omega_pi = n * (sign * theta_pi).unsqueeze(-1)
    return torch.where(near_pi.unsqueeze(-1), omega_pi, omega_main)


def _atan2_pi(s_sq: torch.Tensor, c: torch.Tensor, near_pi: torch.Tensor) -> torch.Tensor:
    """Angle in the near-pi branch, ``atan2(|v|, cos t)``, with a gradient-safe sqrt.

    At ``|v| = 0`` (exactly pi) the gradient of ``sqrt`` is infinite; the log is not
    differentiable there anyway, so ``|v|^2`` is clamped to the smallest normal number,
    which keeps the backward pass finite (zero) instead of NaN.
    """
    s_sq_safe = torch.where(near_pi, s_sq, torch.ones_like(s_sq))
    c_safe = torch.where(near_pi, c, -torch.ones_like(c))
    tiny = torch.finfo(s_sq.dtype).tiny
    s = torch.sqrt(s_sq_safe.clamp_min(tiny))
    return torch.atan2(s, c_safe)


def _check_float(x: torch.Tensor, name: str) -> None:
    if not x.is_floating_point():
        raise GeometryError(f"expected a floating-point tensor, got {x.dtype}", field=name)


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """SE(3) exponential: ``xi = [rho, omega]`` (..., 6) to a rigid 4x4 transform.

    ``R = so3_exp(omega)``, ``t = V rho`` with ``V = I + B K + C K^2``,
    ``B = (1 - cos t)/t^2``, ``C = (t - sin t)/t^3``, ``K = hat(omega)``.

    Args:
        xi: (..., 6) twist; ``rho`` in metres (translation part), ``omega`` in radians.

    Returns:
        (..., 4, 4) rigid transforms (column-vector convention), same dtype.
    """
    check_shape(xi, ["...", 6], "xi")
    _check_float(xi, "xi")
    rho, omega = xi[..., :3], xi[..., 3:]
    theta_sq = (omega * omega).sum(-1)
    A, B, C = _exp_coefficients(theta_sq, need_c=True)
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device)
    K = so3_hat(omega)
    K2 = omega.unsqueeze(-1) * omega.unsqueeze(-2) - theta_sq[..., None, None] * eye
    R = eye + A[..., None, None] * K + B[..., None, None] * K2
    V = eye + B[..., None, None] * K + C[..., None, None] * K2
    return _assemble(R, (V @ rho.unsqueeze(-1)).squeeze(-1))


def _assemble(M: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Stack a (..., 3, 3) block and a (..., 3) translation into (..., 4, 4)."""
    top = torch.cat([M, t.unsqueeze(-1)], dim=-1)
    bottom = torch.zeros(*M.shape[:-2], 1, 4, dtype=M.dtype, device=M.device)
    bottom[..., 0, 3] = 1
    return torch.cat([top, bottom], dim=-2)


def se3_log(T: torch.Tensor) -> torch.Tensor:
    """SE(3) logarithm: rigid (..., 4, 4) transform to ``xi = [rho, omega]`` (..., 6).

    ``omega = so3_log(R)`` and ``rho = V^{-1} t`` with
    ``V^{-1} = I - K/2 + D K^2``, ``D = (1 - (t/2) cot(t/2)) / t^2`` (Taylor series
    ``1/12 + t^2/720 + ...`` for small angles; finite at ``t = pi``, where ``D = 1/pi^2``).

    Args:
        T: (..., 4, 4) rigid transforms.

    Returns:
        (..., 6) twists, same dtype.
    """
    check_shape(T, ["...", 4, 4], "T")
    _check_float(T, "T")
    R, t = T[..., :3, :3], T[..., :3, 3]
    omega = so3_log(R)
    theta_sq = (omega * omega).sum(-1)
    small = theta_sq < _taylor_threshold(T.dtype)
    xs = torch.where(small, theta_sq, torch.zeros_like(theta_sq))
    D_taylor = 1.0 / 12 + xs * (1.0 / 720 + xs * (1.0 / 30240 + xs * (1.0 / 1209600)))
    x_safe = torch.where(small, torch.ones_like(theta_sq), theta_sq)
    half = 0.5 * torch.sqrt(x_safe)
    D_closed = (1 - half * torch.cos(half) / torch.sin(half)) / x_safe
    D = torch.where(small, D_taylor, D_closed)
    eye = torch.eye(3, dtype=T.dtype, device=T.device)
    K = so3_hat(omega)
    K2 = omega.unsqueeze(-1) * omega.unsqueeze(-2) - theta_sq[..., None, None] * eye
    V_inv = eye - 0.5 * K + D[..., None, None] * K2
    rho = (V_inv @ t.unsqueeze(-1)).squeeze(-1)
    return torch.cat([rho, omega], dim=-1)


def _sim3_W(omega: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """``W = int_0^1 exp(u (sigma I + hat(omega))) du`` (..., 3, 3), the Sim(3) left Jacobian.

    Computed as the top-right block of ``expm([[sigma I + K, I], [0, 0]])``: the matrix
    exponential has no singular points, so this is accurate and smoothly differentiable for
    every angle and scale (including ``theta -> 0`` and ``sigma -> 0`` together), where the
    closed form has removable singularities in two variables.
    """
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device)
    A = sigma[..., None, None] * eye + so3_hat(omega)
    top = torch.cat([A, eye.expand_as(A)], dim=-1)
    bottom = torch.zeros_like(top)
    G = torch.cat([top, bottom], dim=-2)
    return torch.linalg.matrix_exp(G)[..., :3, 3:]


def sim3_exp(xi: torch.Tensor) -> torch.Tensor:
    """Sim(3) exponential: ``xi = [rho, omega, log_scale]`` (..., 7) to a 4x4 similarity.

    The result is ``[[s R, W rho], [0, 1]]`` with ``s = exp(log_scale)``,
    ``R = so3_exp(omega)`` and ``W = int_0^1 exp(u (log_scale I + hat(omega))) du``. It equals
    the matrix exponential of ``[[log_scale I + hat(omega), rho], [0, 0]]``.

    Args:
        xi: (..., 7); ``rho`` in metres, ``omega`` in radians, ``log_scale`` unitless.

    Returns:
        (..., 4, 4) similarity transforms ``x' = s R x + t``, same dtype.
    """
    check_shape(xi, ["...", 7], "xi")
    _check_float(xi, "xi")
    rho, omega, sigma = xi[..., :3], xi[..., 3:6], xi[..., 6]
    R = so3_exp(omega)
    W = _sim3_W(omega, sigma)
    return _assemble(torch.exp(sigma)[..., None, None] * R, (W @ rho.unsqueeze(-1)).squeeze(-1))


def sim3_log(T: torch.Tensor) -> torch.Tensor:
    """Sim(3) logarithm: (..., 4, 4) similarity ``[[s R, t], [0, 1]]`` to ``[rho, omega, log s]``.

    ``log s = log(det(s R)) / 3``, ``omega = so3_log(s R / s)``, ``rho = W^{-1} t`` (``W`` as
    in :func:`sim3_exp`; invertible for angles below ``2 pi``).

    Args:
        T: (..., 4, 4) similarity transforms with ``s > 0``.

    Returns:
        (..., 7) tangent vectors, same dtype.

    Raises:
        GeometryError: if the 3x3 block has a non-positive determinant (not a similarity).
    """
    check_shape(T, ["...", 4, 4], "T")
    _check_float(T, "T")
    M, t = T[..., :3, :3], T[..., :3, 3]
    det = torch.linalg.det(M)
    if not bool((det > 0).all()):
        raise GeometryError("the 3x3 block must have a positive determinant (s R with s > 0)", field="T")
    sigma = torch.log(det) / 3
    R = M / torch.exp(sigma)[..., None, None]
    omega = so3_log(R)
    W = _sim3_W(omega, sigma)
    rho = torch.linalg.solve(W, t.unsqueeze(-1)).squeeze(-1)
    return torch.cat([rho, omega, sigma.unsqueeze(-1)], dim=-1)


def compose(T1: torch.Tensor, T2: torch.Tensor) -> torch.Tensor:
    """Compose SE(3)/Sim(3) transforms: ``T1 @ T2`` (apply ``T2`` first, then ``T1``).

    E.g. ``compose(cam2world, local2cam) = local2world``.

    Args:
        T1: (..., 4, 4); T2: (..., 4, 4); batch dims broadcast.

    Returns:
        (..., 4, 4).
    """
    check_shape(T1, ["...", 4, 4], "T1")
    check_shape(T2, ["...", 4, 4], "T2")
    return T1 @ T2


def invert(T: torch.Tensor) -> torch.Tensor:
    """Invert SE(3)/Sim(3) transforms in closed form.

    For ``T = [[s R, t], [0, 1]]``: ``T^{-1} = [[R^T / s, -R^T t / s], [0, 1]]``, computed as
    ``M^T / s^2`` with ``M = s R`` and ``s^2 = |M|_F^2 / 3`` (exactly ``R^T`` for rigid
    transforms up to rounding).

    Args:
        T: (..., 4, 4) rigid or similarity transforms.

    Returns:
        (..., 4, 4) inverses, same dtype.
    """
    check_shape(T, ["...", 4, 4], "T")
    _check_float(T, "T")
    M, t = T[..., :3, :3], T[..., :3, 3]
    s_sq = (M * M).sum(dim=(-1, -2)) / 3
    M_inv = M.transpose(-1, -2) / s_sq[..., None, None]
    return _assemble(M_inv, -(M_inv @ t.unsqueeze(-1)).squeeze(-1))
