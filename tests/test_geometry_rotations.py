"""Quaternions (wxyz) <-> rotation matrices, checked against scipy (which uses xyzw)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dynamicverse.errors import GeometryError
from dynamicverse.geometry.lie import so3_exp
from dynamicverse.geometry.rotations import (
    matrix_to_quaternion_wxyz,
    quaternion_multiply_wxyz,
    quaternion_wxyz_to_matrix,
    standardize_quaternion_wxyz,
)

DTYPES = [torch.float32, torch.float64]
TOL = {torch.float32: 2e-6, torch.float64: 1e-13}


def _xyzw_to_wxyz(q: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.concatenate([q[..., 3:], q[..., :3]], axis=-1))


def _test_rotations() -> Rotation:
    """Random rotations plus the hard cases: identity, 180 degrees about axes, near-180."""
    rnd = Rotation.random(64, random_state=0).as_rotvec()
    special = [
        [0, 0, 0],
        [math.pi, 0, 0],
        [0, math.pi, 0],
        [0, 0, math.pi],
        [math.pi / math.sqrt(2), math.pi / math.sqrt(2), 0],
        [0, 0, math.pi - 1e-7],
        [1e-9, 0, 0],
        [0, math.pi / 2, 0],
    ]
    return Rotation.from_rotvec(np.concatenate([rnd, special]))


@pytest.mark.parametrize("dtype", DTYPES)
def test_quaternion_to_matrix_matches_scipy(dtype):
    rot = _test_rotations()
    q = _xyzw_to_wxyz(rot.as_quat())
    R = quaternion_wxyz_to_matrix(q.to(dtype))
    assert R.dtype == dtype and R.shape == (len(rot), 3, 3)
    np.testing.assert_allclose(R.double().numpy(), rot.as_matrix(), atol=TOL[dtype] * 2)
    # q and -q give the same matrix; scaling does not matter either.
    torch.testing.assert_close(quaternion_wxyz_to_matrix(-3.0 * q.to(dtype)), R, atol=TOL[dtype] * 2, rtol=0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_matrix_to_quaternion_matches_scipy(dtype):
    rot = _test_rotations()
    R = torch.from_numpy(rot.as_matrix()).to(dtype)
    q = matrix_to_quaternion_wxyz(R)
    assert q.dtype == dtype and q.shape == (len(rot), 4)
    assert (q[:, 0] >= 0).all()
    torch.testing.assert_close(q.norm(dim=-1), torch.ones(len(rot), dtype=dtype), atol=TOL[dtype] * 2, rtol=0)
    ref = _xyzw_to_wxyz(rot.as_quat())
    # Compare up to sign (scipy does not canonicalise w >= 0 for every case).
    dist = torch.minimum((q.double() - ref).abs().amax(-1), (q.double() + ref).abs().amax(-1))
    assert float(dist.max()) < TOL[dtype] * 5
    # Round trip back to the matrix.
    torch.testing.assert_close(quaternion_wxyz_to_matrix(q), R, atol=TOL[dtype] * 5, rtol=0)


def test_quaternion_round_trip_canonical():
    g = torch.Generator().manual_seed(1)
    q = torch.randn(200, 4, dtype=torch.float64, generator=g)
    q = q / q.norm(dim=-1, keepdim=True)
    q_can = standardize_quaternion_wxyz(q)
    assert (q_can[:, 0] >= 0).all()
    torch.testing.assert_close(matrix_to_quaternion_wxyz(quaternion_wxyz_to_matrix(q)), q_can, atol=1e-13, rtol=0)


def test_branch_selection_is_robust_near_180_degrees():
    # For rotations close to 180 deg, 1 + tr(R) ~ 0: the w-branch would divide by ~0.
    axes = torch.randn(50, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    axes = axes / axes.norm(dim=-1, keepdim=True)
    for eps in [0.0, 1e-10, 1e-6]:
        R = so3_exp(axes * (math.pi - eps))
        q = matrix_to_quaternion_wxyz(R)
        assert torch.isfinite(q).all()
        torch.testing.assert_close(quaternion_wxyz_to_matrix(q), R, atol=1e-13, rtol=0)
        # w = cos(theta / 2) = sin(eps / 2)
        torch.testing.assert_close(q[:, 0], torch.full((50,), math.sin(eps / 2), dtype=torch.float64), atol=1e-13, rtol=0)


def test_canonical_sign_at_w_zero_is_unique():
    q = torch.tensor([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -0.6, 0.8], [-0.0, 0.0, 0.0, -1.0]])
    s = standardize_quaternion_wxyz(q)
    torch.testing.assert_close(s, torch.tensor([[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.6, -0.8], [0.0, 0.0, 0.0, 1.0]]))
    # matrix_to_quaternion gives the same canonical quaternion for q and -q inputs.
    for row in q:
        a = matrix_to_quaternion_wxyz(quaternion_wxyz_to_matrix(row))
        b = matrix_to_quaternion_wxyz(quaternion_wxyz_to_matrix(-row))
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("dtype", DTYPES)
def test_quaternion_multiply_matches_scipy_and_matrix_product(dtype):
    ra = _test_rotations()
    rb = Rotation.random(len(ra), random_state=3)
    a = _xyzw_to_wxyz(ra.as_quat()).to(dtype)
    b = _xyzw_to_wxyz(rb.as_quat()).to(dtype)
    ab = quaternion_multiply_wxyz(a, b)
    assert ab.dtype == dtype and ab.shape == (len(ra), 4)
    # scipy's ra * rb is "rb, then ra", as the Hamilton product a b.
    ref = _xyzw_to_wxyz((ra * rb).as_quat())
    dist = torch.minimum((ab.double() - ref).abs().amax(-1), (ab.double() + ref).abs().amax(-1))
    assert float(dist.max()) < TOL[dtype] * 5
    torch.testing.assert_close(
        quaternion_wxyz_to_matrix(ab),
        quaternion_wxyz_to_matrix(a) @ quaternion_wxyz_to_matrix(b),
        atol=TOL[dtype] * 5,
        rtol=0,
    )
    torch.testing.assert_close(ab.norm(dim=-1), torch.ones(len(ra), dtype=dtype), atol=TOL[dtype] * 5, rtol=0)


def test_quaternion_multiply_identity_conjugate_and_broadcasting():
    g = torch.Generator().manual_seed(4)
    q = torch.randn(2, 5, 4, dtype=torch.float64, generator=g)
    q = q / q.norm(dim=-1, keepdim=True)
    one = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    assert torch.equal(quaternion_multiply_wxyz(one, q), q)
    assert torch.equal(quaternion_multiply_wxyz(q, one), q)
    conj = q * torch.tensor([1.0, -1.0, -1.0, -1.0], dtype=torch.float64)
    torch.testing.assert_close(quaternion_multiply_wxyz(q, conj), one.expand(2, 5, 4), atol=1e-15, rtol=0)
    # (5, 4) x (2, 1, 4) broadcasts to (2, 5, 4); the product is associative.
    p = quaternion_multiply_wxyz(q[0], q[:, :1])
    assert p.shape == (2, 5, 4)
    torch.testing.assert_close(p[1, 3], quaternion_multiply_wxyz(q[0, 3], q[1, 0]), atol=0, rtol=0)
    a, b, c = q[0], q[1], q[0].flip(0)
    torch.testing.assert_close(
        quaternion_multiply_wxyz(quaternion_multiply_wxyz(a, b), c),
        quaternion_multiply_wxyz(a, quaternion_multiply_wxyz(b, c)),
        atol=1e-15,
        rtol=0,
    )
    # 90 deg about z, twice: 180 deg about z.
    h = math.sqrt(0.5)
    qz = torch.tensor([h, 0.0, 0.0, h], dtype=torch.float64)
    torch.testing.assert_close(
        quaternion_multiply_wxyz(qz, qz), torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64), atol=1e-15, rtol=0
    )
    with pytest.raises(GeometryError) as e:
        quaternion_multiply_wxyz(torch.zeros(3), one)
    assert e.value.field == "a"
    with pytest.raises(GeometryError) as e:
        quaternion_multiply_wxyz(one, torch.zeros(2, 3))
    assert e.value.field == "b"


def test_batch_shapes_and_errors():
    q = torch.zeros(2, 5, 4)
    q[..., 0] = 1
    assert quaternion_wxyz_to_matrix(q).shape == (2, 5, 3, 3)
    assert matrix_to_quaternion_wxyz(torch.eye(3).expand(2, 5, 3, 3)).shape == (2, 5, 4)
    with pytest.raises(GeometryError) as e:
        quaternion_wxyz_to_matrix(torch.zeros(4))
    assert e.value.field == "q"
    with pytest.raises(GeometryError):
        quaternion_wxyz_to_matrix(torch.zeros(3))
    with pytest.raises(GeometryError):
        matrix_to_quaternion_wxyz(torch.eye(4))


def test_gradients_are_finite():
    R = so3_exp(torch.tensor([[0.0, 0.0, 0.0], [math.pi, 0.0, 0.0], [0.3, -0.2, 1.0]], dtype=torch.float64))
    R.requires_grad_(True)
    matrix_to_quaternion_wxyz(R).sum().backward()
    assert torch.isfinite(R.grad).all()
    q = torch.randn(3, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(quaternion_wxyz_to_matrix, (q,))
