"""SO(3), SE(3), Sim(3) exp/log maps against scipy and torch.linalg.matrix_exp references."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dynamicverse.errors import GeometryError
from dynamicverse.geometry.lie import (
    compose,
    invert,
    se3_exp,
    se3_log,
    sim3_exp,
    sim3_log,
    so3_exp,
    so3_hat,
    so3_log,
    so3_vee,
)

DTYPES = [torch.float32, torch.float64]
TOL = {torch.float32: 2e-5, torch.float64: 1e-12}


def _unit_axes(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(n, 3, dtype=torch.float64, generator=g)
    return a / a.norm(dim=-1, keepdim=True)


def _rotvecs(seed: int = 0) -> torch.Tensor:
    """Random, tiny, small, near-pi and pi rotation vectors (float64)."""
    axes = _unit_axes(8, seed)
    g = torch.Generator().manual_seed(seed + 100)
    random = torch.randn(16, 3, dtype=torch.float64, generator=g)
    random = random * (torch.rand(16, 1, dtype=torch.float64, generator=g) * 3.0 / random.norm(dim=-1, keepdim=True))
    angles = torch.tensor([0.0, 1e-8, 1e-5, 3e-2, 0.5, 2.5, math.pi - 1e-6, math.pi - 1e-3], dtype=torch.float64)
    return torch.cat([random, axes * angles[:, None]])


def _scipy_matrix(omega: torch.Tensor) -> torch.Tensor:
    return torch.from_numpy(Rotation.from_rotvec(omega.double().numpy()).as_matrix())


def _same_rotation_vector(a: torch.Tensor, b: torch.Tensor, atol: float) -> None:
    """Equal rotation vectors, allowing omega ~ -omega for angle pi (the same rotation)."""
    for x, y in zip(a.reshape(-1, 3), b.reshape(-1, 3)):
        if abs(float(y.norm()) - math.pi) < 1e-9:
            assert min(float((x - y).abs().max()), float((x + y).abs().max())) < atol
        else:
            assert float((x - y).abs().max()) < atol, (x, y)


# --------------------------------------------------------------------------- SO(3)


def test_hat_vee():
    w = torch.randn(5, 3, dtype=torch.float64)
    x = torch.randn(5, 3, dtype=torch.float64)
    K = so3_hat(w)
    torch.testing.assert_close((K @ x.unsqueeze(-1)).squeeze(-1), torch.linalg.cross(w, x))
    torch.testing.assert_close(so3_vee(K), w)
    torch.testing.assert_close(K, -K.transpose(-1, -2))


@pytest.mark.parametrize("dtype", DTYPES)
def test_so3_exp_matches_scipy(dtype):
    omega = _rotvecs()
    R = so3_exp(omega.to(dtype))
    assert R.dtype == dtype and R.shape == (24, 3, 3)
    torch.testing.assert_close(R.double(), _scipy_matrix(omega), atol=TOL[dtype], rtol=0)
    eye = torch.eye(3, dtype=dtype).expand_as(R)
    torch.testing.assert_close(R @ R.transpose(-1, -2), eye, atol=TOL[dtype] * 5, rtol=0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_so3_log_matches_scipy(dtype):
    omega = _rotvecs(1)
    R = _scipy_matrix(omega)
    got = so3_log(R.to(dtype))
    assert got.dtype == dtype and got.shape == omega.shape
    ref = torch.from_numpy(Rotation.from_matrix(R.numpy()).as_rotvec())
    # float32 near pi: the matrix itself only holds the angle to ~1e-7, the axis to ~1e-4 / sin.
    _same_rotation_vector(got.double(), ref, atol=TOL[dtype] * (20 if dtype == torch.float32 else 10))


@pytest.mark.parametrize("dtype", DTYPES)
def test_so3_round_trips(dtype):
    omega = _rotvecs(2)
    # log(exp(v)) == v for angles in [0, pi)
    back = so3_log(so3_exp(omega.to(dtype)))
    atol = {torch.float32: 1e-4, torch.float64: 1e-9}[dtype]
    _same_rotation_vector(back.double(), omega, atol=atol)
    # exp(log(R)) == R, including exact pi rotations
    axes = _unit_axes(6, 3)
    R = torch.cat([_scipy_matrix(omega), _scipy_matrix(axes * math.pi)]).to(dtype)
    torch.testing.assert_close(so3_exp(so3_log(R)), R, atol=TOL[dtype] * 5, rtol=0)


def test_so3_log_tiny_angles_are_exact():
    axes = _unit_axes(4, 5)
    for angle in [0.0, 1e-12, 1e-8, 1e-6]:
        omega = axes * angle
        torch.testing.assert_close(so3_log(so3_exp(omega)), omega, atol=1e-20, rtol=1e-12)
        torch.testing.assert_close(so3_log(so3_exp(omega.float())), omega.float(), atol=1e-30, rtol=1e-5)


def test_so3_log_at_pi_exactly():
    for axis in _unit_axes(10, 6):
        R = 2 * torch.outer(axis, axis) - torch.eye(3, dtype=torch.float64)  # rotation by pi
        w = so3_log(R)
        assert float(w.norm()) == pytest.approx(math.pi, abs=1e-12)
        assert min(float((w - math.pi * axis).abs().max()), float((w + math.pi * axis).abs().max())) < 1e-12
    # Coordinate-axis pi rotations, where the antisymmetric part is exactly zero.
    for k in range(3):
        e = torch.zeros(3, dtype=torch.float64)
        e[k] = 1
        R = 2 * torch.outer(e, e) - torch.eye(3, dtype=torch.float64)
        torch.testing.assert_close(so3_log(R).abs(), math.pi * e)


def test_so3_log_near_pi_keeps_the_sign():
    # Just below pi the rotation vector is unique; the sign must not flip.
    for axis in _unit_axes(10, 7):
        for eps in [1e-6, 1e-9]:
            omega = (math.pi - eps) * axis
            torch.testing.assert_close(so3_log(so3_exp(omega)), omega, atol=1e-9, rtol=0)


def test_so3_batched_shapes_and_no_nan():
    omega = torch.zeros(2, 3, 4, 3, dtype=torch.float64)
    R = so3_exp(omega)
    assert R.shape == (2, 3, 4, 3, 3)
    assert torch.isfinite(so3_log(R)).all()
    with pytest.raises(GeometryError):
        so3_exp(torch.zeros(3, 4))
    with pytest.raises(GeometryError):
        so3_log(torch.zeros(4, 4))


@pytest.mark.parametrize("scale", [0.0, 1e-8, 1e-3, 0.7, 2.0])
def test_so3_exp_gradcheck(scale):
    omega = (_unit_axes(3, 8) * scale).requires_grad_(True)
    assert torch.autograd.gradcheck(so3_exp, (omega,))


@pytest.mark.parametrize("scale", [0.0, 1e-8, 1e-3, 0.7, 2.0, 2.9])
def test_so3_log_gradcheck(scale):
    R = so3_exp(_unit_axes(3, 9) * scale).requires_grad_(True)
    assert torch.autograd.gradcheck(so3_log, (R,))


def test_so3_gradients_finite_at_identity_and_pi():
    omega = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    so3_exp(omega).sum().backward()
    assert torch.isfinite(omega.grad).all()
    R = torch.eye(3, dtype=torch.float64, requires_grad=True)
    so3_log(R).sum().backward()
    assert torch.isfinite(R.grad).all()
    Rpi = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64)).requires_grad_(True)
    so3_log(Rpi).sum().backward()
    assert torch.isfinite(Rpi.grad).all()


# --------------------------------------------------------------------------- SE(3) / Sim(3)


def _generator(xi: torch.Tensor) -> torch.Tensor:
    """4x4 Lie-algebra matrix of an SE(3) (6) or Sim(3) (7) tangent vector."""
    G = torch.zeros(*xi.shape[:-1], 4, 4, dtype=xi.dtype)
    G[..., :3, :3] = so3_hat(xi[..., 3:6])
    if xi.shape[-1] == 7:
        G[..., :3, :3] += xi[..., 6, None, None] * torch.eye(3, dtype=xi.dtype)
    G[..., :3, 3] = xi[..., :3]
    return G


def _tangents(dim: int, seed: int = 0) -> torch.Tensor:
    omega = _rotvecs(seed)
    g = torch.Generator().manual_seed(seed + 7)
    rho = torch.randn(omega.shape[0], 3, dtype=torch.float64, generator=g) * 2
    parts = [rho, omega]
    if dim == 7:
        sigma = torch.randn(omega.shape[0], 1, dtype=torch.float64, generator=g)
        sigma[:4] = torch.tensor([[0.0], [1e-9], [1e-4], [-1e-6]], dtype=torch.float64)
        parts.append(sigma)
    return torch.cat(parts, dim=-1)


@pytest.mark.parametrize("dtype", DTYPES)
def test_se3_exp_matches_matrix_exp(dtype):
    xi = _tangents(6)
    T = se3_exp(xi.to(dtype))
    assert T.shape == (24, 4, 4) and T.dtype == dtype
    ref = torch.linalg.matrix_exp(_generator(xi))
    torch.testing.assert_close(T.double(), ref, atol=TOL[dtype] * 10, rtol=0)
    torch.testing.assert_close(T[:, :3, :3].double(), _scipy_matrix(xi[:, 3:]), atol=TOL[dtype], rtol=0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_se3_round_trips(dtype):
    xi = _tangents(6, 1)
    atol = {torch.float32: 2e-4, torch.float64: 1e-9}[dtype]
    back = se3_log(se3_exp(xi.to(dtype))).double()
    torch.testing.assert_close(back, xi, atol=atol, rtol=0)
    T = torch.linalg.matrix_exp(_generator(xi)).to(dtype)
    torch.testing.assert_close(se3_exp(se3_log(T)), T, atol=TOL[dtype] * 20, rtol=0)


def test_se3_at_pi_round_trip():
    axes = _unit_axes(5, 4)
    xi = torch.cat([torch.randn(5, 3, dtype=torch.float64), axes * math.pi], dim=-1)
    T = se3_exp(xi)
    torch.testing.assert_close(se3_exp(se3_log(T)), T, atol=1e-12, rtol=0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_sim3_exp_matches_matrix_exp(dtype):
    xi = _tangents(7, 2)
    T = sim3_exp(xi.to(dtype))
    assert T.shape == (24, 4, 4) and T.dtype == dtype
    ref = torch.linalg.matrix_exp(_generator(xi))
    torch.testing.assert_close(T.double(), ref, atol=TOL[dtype] * 50, rtol=TOL[dtype] * 10)
    # top-left block is s * R
    s = torch.exp(xi[:, 6])
    torch.testing.assert_close(T[:, :3, :3].double() / s[:, None, None], _scipy_matrix(xi[:, 3:6]),
                               atol=TOL[dtype] * 5, rtol=0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_sim3_round_trips(dtype):
    xi = _tangents(7, 3)
    atol = {torch.float32: 5e-4, torch.float64: 1e-9}[dtype]
    back = sim3_log(sim3_exp(xi.to(dtype))).double()
    torch.testing.assert_close(back, xi, atol=atol, rtol=0)
    T = torch.linalg.matrix_exp(_generator(xi)).to(dtype)
    torch.testing.assert_close(sim3_exp(sim3_log(T)), T, atol=TOL[dtype] * 100, rtol=TOL[dtype] * 10)


def test_sim3_log_rejects_non_similarity():
    T = torch.eye(4, dtype=torch.float64)
    T[0, 0] = -1
    with pytest.raises(GeometryError):
        sim3_log(T)


@pytest.mark.parametrize("fn,dim", [(se3_exp, 6), (sim3_exp, 7)])
def test_group_exp_gradcheck(fn, dim):
    xi = _tangents(dim, 4)[[0, 1, 2, 8, 12, 19, 20]].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(fn, (xi,))


@pytest.mark.parametrize("fn_exp,fn_log,dim", [(se3_exp, se3_log, 6), (sim3_exp, sim3_log, 7)])
def test_group_log_gradcheck(fn_exp, fn_log, dim):
    xi = _tangents(dim, 5)[[0, 1, 2, 8, 12, 19, 20]]  # up to angle 2.5 (away from pi)
    T = fn_exp(xi).requires_grad_(True)
    assert torch.autograd.gradcheck(fn_log, (T,))


# --------------------------------------------------------------------------- compose / invert


@pytest.mark.parametrize("fn,dim", [(se3_exp, 6), (sim3_exp, 7)])
def test_compose_and_invert(fn, dim):
    xi = _tangents(dim, 6)
    T = fn(xi)
    eye = torch.eye(4, dtype=torch.float64).expand_as(T)
    torch.testing.assert_close(compose(invert(T), T), eye, atol=1e-12, rtol=0)
    torch.testing.assert_close(compose(T, invert(T)), eye, atol=1e-12, rtol=0)
    torch.testing.assert_close(invert(T), torch.linalg.inv(T), atol=1e-12, rtol=0)
    # Exponentials along one direction commute: exp(a xi) exp(b xi) = exp((a + b) xi).
    torch.testing.assert_close(compose(fn(0.3 * xi), fn(0.5 * xi)), fn(0.8 * xi), atol=1e-12, rtol=0)
    # Broadcasting: one transform against a batch.
    assert compose(T[0], T).shape == T.shape


def test_invert_float32():
    T = se3_exp(_tangents(6, 7).float())
    torch.testing.assert_close(compose(invert(T), T), torch.eye(4).expand_as(T), atol=1e-5, rtol=0)


def test_scipy_reference_is_xyz_rotation():
    # Guard the reference itself: a +90 deg turn about z maps x to y (right-handed).
    R = _scipy_matrix(torch.tensor([0.0, 0.0, math.pi / 2], dtype=torch.float64))
    np.testing.assert_allclose(R.numpy() @ [1, 0, 0], [0, 1, 0], atol=1e-15)
