"""Umeyama Sim(3)/SE(3) alignment and depth scale/shift alignment."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dynamicverse.errors import GeometryError
from dynamicverse.geometry.alignment import (
    DEPTH_ALIGNMENT_MODES,
    Alignment,
    DegenerateAlignmentWarning,
    DepthAlignment,
    align_depth,
    umeyama_alignment,
)


def _random_sim3(seed: int):
    rng = np.random.default_rng(seed)
    R = torch.from_numpy(Rotation.random(random_state=seed).as_matrix())
    t = torch.from_numpy(rng.normal(size=3) * 3)
    s = float(rng.uniform(0.2, 5.0))
    return R, t, s


# --------------------------------------------------------------------------- Umeyama


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_umeyama_recovers_known_sim3(seed, dtype):
    R, t, s = _random_sim3(seed)
    src = torch.randn(50, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))
    dst = s * src @ R.T + t
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        a = umeyama_alignment(src.to(dtype), dst.to(dtype))
    tol = 1e-10 if dtype == torch.float64 else 1e-4
    assert isinstance(a, Alignment)
    assert a.R.dtype == torch.float64 and a.R.shape == (3, 3) and a.t.shape == (3,)
    assert not a.degenerate
    torch.testing.assert_close(a.R, R, atol=tol, rtol=0)
    torch.testing.assert_close(a.t, t, atol=tol * 10, rtol=0)
    assert a.s == pytest.approx(s, rel=tol)
    torch.testing.assert_close(a.apply(src), dst, atol=tol * 10, rtol=0)


def test_umeyama_without_scale_recovers_se3_and_keeps_unit_scale():
    R, t, _ = _random_sim3(5)
    src = torch.randn(20, 3, dtype=torch.float64)
    dst = src @ R.T + t
    a = umeyama_alignment(src, dst, with_scale=False)
    assert a.s == 1.0
    torch.testing.assert_close(a.R, R)
    torch.testing.assert_close(a.t, t)
    # With scaled targets and no scale, the rotation is still the right one.
    a2 = umeyama_alignment(src, 3 * dst, with_scale=False)
    assert a2.s == 1.0
    torch.testing.assert_close(a2.R, R)


def test_umeyama_matches_evo():
    evo_geometry = pytest.importorskip("evo.core.geometry")
    R, t, s = _random_sim3(7)
    src = torch.randn(30, 3, dtype=torch.float64)
    dst = s * src @ R.T + t + 0.05 * torch.randn(30, 3, dtype=torch.float64)
    a = umeyama_alignment(src, dst)
    r_e, t_e, s_e = evo_geometry.umeyama_alignment(src.numpy().T, dst.numpy().T, True)
    np.testing.assert_allclose(a.R.numpy(), r_e, atol=1e-10)
    np.testing.assert_allclose(a.t.numpy(), t_e, atol=1e-10)
    assert a.s == pytest.approx(s_e, rel=1e-10)


def test_umeyama_reflection_gives_proper_rotation():
    # dst is a mirror image of src: the best *proper* rotation must be returned, not the reflection.
    src = torch.randn(40, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    mirror = torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64))
    dst = src @ mirror.T
    a = umeyama_alignment(src, dst)
    assert torch.linalg.det(a.R).item() == pytest.approx(1.0, abs=1e-12)
    torch.testing.assert_close(a.R @ a.R.T, torch.eye(3, dtype=torch.float64))
    # A proper rotation cannot fit the mirror exactly; the fit is worse than the mirror itself.
    resid = (a.apply(src) - dst).norm(dim=1).mean()
    assert resid > 1e-3
    # The alignment is still optimal among proper rotations: perturbing it does not help.
    base = ((a.apply(src) - dst) ** 2).sum()
    for k in range(3):
        omega = torch.zeros(3, dtype=torch.float64)
        omega[k] = 1e-3
        dR = torch.from_numpy(Rotation.from_rotvec(omega.numpy()).as_matrix())
        moved = a.s * src @ (dR @ a.R).T + a.t
        assert ((moved - dst) ** 2).sum() >= base - 1e-9


def test_umeyama_planar_points_are_not_degenerate():
    R, t, s = _random_sim3(11)
    src = torch.randn(25, 3, dtype=torch.float64)
    src[:, 2] = 0.0
    dst = s * src @ R.T + t
    a = umeyama_alignment(src, dst)
    assert not a.degenerate
    torch.testing.assert_close(a.R, R)
    assert a.s == pytest.approx(s)


def test_umeyama_static_camera_returns_translation_with_warning():
    src = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64).expand(10, 3).clone()
    dst = torch.randn(10, 3, dtype=torch.float64)
    with pytest.warns(DegenerateAlignmentWarning, match="coincide"):
        a = umeyama_alignment(src, dst)
    assert a.degenerate
    assert a.s == 1.0
    torch.testing.assert_close(a.R, torch.eye(3, dtype=torch.float64))
    torch.testing.assert_close(a.t, dst.mean(0) - src.mean(0))


def test_umeyama_fewer_than_three_points_is_degenerate():
    src = torch.tensor([[0.0, 0, 0], [1, 0, 0]])
    dst = torch.tensor([[5.0, 0, 0], [5, 3, 0]])
    with pytest.warns(DegenerateAlignmentWarning):
        a = umeyama_alignment(src, dst)
    assert a.degenerate and a.s == 1.0
    torch.testing.assert_close(a.R, torch.eye(3, dtype=torch.float64))
    torch.testing.assert_close(a.t, (dst.mean(0) - src.mean(0)).double())


def test_umeyama_collinear_points_give_proper_rotation_and_fit_the_line():
    R, t, s = _random_sim3(4)
    lam = torch.linspace(-2, 3, 15, dtype=torch.float64)
    direction = torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64)
    src = lam[:, None] * direction + torch.tensor([1.0, 0.0, 2.0], dtype=torch.float64)
    dst = s * src @ R.T + t
    with pytest.warns(DegenerateAlignmentWarning, match="collinear"):
        a = umeyama_alignment(src, dst)
    assert a.degenerate
    assert torch.linalg.det(a.R).item() == pytest.approx(1.0, abs=1e-12)
    torch.testing.assert_close(a.R @ a.R.T, torch.eye(3, dtype=torch.float64))
    assert a.s == pytest.approx(s)
    torch.testing.assert_close(a.apply(src), dst)


def test_umeyama_input_errors():
    with pytest.raises(GeometryError) as e:
        umeyama_alignment(torch.zeros(4, 3), torch.zeros(5, 3))
    assert e.value.field == "dst"
    with pytest.raises(GeometryError):
        umeyama_alignment(torch.zeros(4, 2), torch.zeros(4, 2))
    with pytest.raises(GeometryError):
        umeyama_alignment(torch.zeros(0, 3), torch.zeros(0, 3))
    bad = torch.randn(5, 3)
    bad[2, 1] = float("nan")
    with pytest.raises(GeometryError) as e:
        umeyama_alignment(bad, torch.randn(5, 3))
    assert e.value.field == "src"


def test_apply_to_cam2world_moves_camera_centres_and_keeps_poses_rigid():
    R, t, s = _random_sim3(9)
    n = 6
    rots = torch.from_numpy(Rotation.random(n, random_state=1).as_matrix())
    centres = torch.randn(n, 3, dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    T[:, :3, :3] = rots
    T[:, :3, 3] = centres
    a = Alignment(R=R, t=t, s=s, degenerate=False)
    out = a.apply_to_cam2world(T)
    torch.testing.assert_close(out[:, :3, 3], a.apply(centres))
    torch.testing.assert_close(out[:, :3, :3], R @ rots)
    torch.testing.assert_close(out[:, 3], T[:, 3])
    # A point at depth d in front of each camera lands at the same spot, up to the scale along the ray
    # being s times the original depth: the aligned world point equals the Sim(3) applied to the old one.
    p_cam = torch.tensor([0.1, -0.2, 2.0], dtype=torch.float64)
    old_world = (rots @ p_cam) + centres
    new_world = (out[:, :3, :3] @ (s * p_cam)) + out[:, :3, 3]
    torch.testing.assert_close(new_world, a.apply(old_world))
    # Dtype is preserved and the matrix form agrees with apply.
    assert a.apply_to_cam2world(T.float()).dtype == torch.float32
    M = a.matrix()
    torch.testing.assert_close((M[:3, :3] @ centres.T).T + M[:3, 3], a.apply(centres))


def test_alignment_is_frozen():
    a = Alignment(R=torch.eye(3, dtype=torch.float64), t=torch.zeros(3, dtype=torch.float64), s=1.0, degenerate=False)
    with pytest.raises(Exception):
        a.s = 2.0  # type: ignore[misc]


# --------------------------------------------------------------------------- depth


def _depth_pair(shape=(2, 12, 16), seed=0):
    g = torch.Generator().manual_seed(seed)
    gt = 1.0 + 9.0 * torch.rand(shape, dtype=torch.float64, generator=g)
    mask = torch.rand(shape, generator=g) > 0.2
    return gt, mask


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_depth_exact_recovery_for_each_mode(dtype):
    gt, mask = _depth_pair()
    tol = 1e-9 if dtype == torch.float64 else 1e-4
    # Pure scale: every mode except "none" can represent it.
    scale = 0.37
    pred = (gt / scale).to(dtype)
    for mode in ["median", "lsq_scale", "lsq_scale_shift", "l1_scale_shift"]:
        r = align_depth(pred, gt.to(dtype), mask, mode)
        assert isinstance(r, DepthAlignment)
        assert r.aligned.shape == pred.shape and r.aligned.dtype == dtype
        assert r.scale == pytest.approx(scale, rel=tol), mode
        assert r.shift == pytest.approx(0.0, abs=tol * 10), mode
        torch.testing.assert_close(r.aligned.double(), gt, rtol=tol, atol=tol * 10)
    # Scale and shift in depth space.
    s, b = 2.5, -1.25
    pred = ((gt - b) / s).to(dtype)
    for mode in ["lsq_scale_shift", "l1_scale_shift"]:
        r = align_depth(pred, gt.to(dtype), mask, mode)
        assert r.scale == pytest.approx(s, rel=tol), mode
        assert r.shift == pytest.approx(b, rel=tol, abs=tol), mode
        torch.testing.assert_close(r.aligned.double(), gt, rtol=tol, atol=tol * 10)
    # Scale and shift in disparity space.
    s, b = 0.8, 0.05
    pred = (s / (1.0 / gt - b)).to(dtype)
    r = align_depth(pred, gt.to(dtype), mask, "lsq_scale_shift_disparity")
    assert r.scale == pytest.approx(s, rel=tol)
    assert r.shift == pytest.approx(b, rel=tol * 10, abs=tol)
    torch.testing.assert_close(r.aligned.double(), gt, rtol=tol * 10, atol=tol * 10)


def test_depth_mode_none_is_identity():
    gt, mask = _depth_pair()
    pred = gt * 3
    r = align_depth(pred, gt, mask, "none")
    assert (r.scale, r.shift) == (1.0, 0.0)
    assert torch.equal(r.aligned, pred)
    assert r.aligned is not pred


def test_depth_fit_uses_only_masked_pixels():
    gt, mask = _depth_pair()
    pred = gt / 2
    pred_corrupt = torch.where(mask, pred, torch.full_like(pred, 1e6))
    for mode in DEPTH_ALIGNMENT_MODES[1:]:
        a = align_depth(pred, gt, mask, mode)
        b = align_depth(pred_corrupt, gt, mask, mode)
        assert a.scale == pytest.approx(b.scale) and a.shift == pytest.approx(b.shift, abs=1e-9), mode
    # Unmasked NaNs in pred/gt are ignored by the fit.
    gt_nan = torch.where(mask, gt, torch.full_like(gt, float("nan")))
    r = align_depth(pred, gt_nan, mask, "lsq_scale")
    assert r.scale == pytest.approx(2.0)


def test_lsq_matches_numpy_lstsq():
    gt, mask = _depth_pair(seed=3)
    g = torch.Generator().manual_seed(4)
    pred = 0.5 * gt + 0.3 + 0.2 * torch.randn(gt.shape, dtype=torch.float64, generator=g)
    r = align_depth(pred, gt, mask, "lsq_scale_shift")
    A = np.stack([pred[mask].numpy(), np.ones(int(mask.sum()))], axis=1)
    (s, b), *_ = np.linalg.lstsq(A, gt[mask].numpy(), rcond=None)
    assert r.scale == pytest.approx(s, rel=1e-10) and r.shift == pytest.approx(b, rel=1e-10)
    r1 = align_depth(pred, gt, mask, "lsq_scale")
    s1 = float(np.dot(pred[mask].numpy(), gt[mask].numpy()) / np.dot(pred[mask].numpy(), pred[mask].numpy()))
    assert r1.scale == pytest.approx(s1, rel=1e-12)
    rm = align_depth(pred, gt, mask, "median")
    assert rm.scale == pytest.approx(np.median(gt[mask].numpy()) / np.median(pred[mask].numpy()), rel=1e-12)


def test_l1_resists_outliers_better_than_least_squares():
    gt, mask = _depth_pair(shape=(40, 50), seed=5)
    s, b = 1.7, 0.4
    pred = (gt - b) / s
    g = torch.Generator().manual_seed(6)
    outliers = torch.rand(gt.shape, generator=g) < 0.2
    gt_noisy = torch.where(outliers, gt + 20 + 30 * torch.rand(gt.shape, dtype=torch.float64, generator=g), gt)
    l1 = align_depth(pred, gt_noisy, mask, "l1_scale_shift")
    l2 = align_depth(pred, gt_noisy, mask, "lsq_scale_shift")
    err_l1 = abs(l1.scale - s) + abs(l1.shift - b)
    err_l2 = abs(l2.scale - s) + abs(l2.shift - b)
    assert err_l1 < 1e-6
    assert err_l2 > 100 * err_l1
    # And the L1 objective really is minimal: no small perturbation lowers it.
    pm, gm = pred[mask], gt_noisy[mask]

    def cost(sc, sh):
        return float((gm - (sc * pm + sh)).abs().sum())

    base = cost(l1.scale, l1.shift)
    for ds, db in [(1e-4, 0), (-1e-4, 0), (0, 1e-4), (0, -1e-4), (1e-4, -1e-4)]:
        assert cost(l1.scale + ds, l1.shift + db) >= base - 1e-9


def test_l1_minimises_objective_on_noisy_data():
    # No exact fit exists: compare against a brute-force grid around the answer.
    g = torch.Generator().manual_seed(8)
    pm = 1 + 5 * torch.rand(300, dtype=torch.float64, generator=g)
    gm = 2 * pm + 1 + torch.distributions.Laplace(0.0, 0.3).sample((300,)).double()
    mask = torch.ones(300, dtype=torch.bool)
    r = align_depth(pm, gm, mask, "l1_scale_shift")

    def cost(sc, sh):
        return (gm - (sc * pm + sh)).abs().sum()

    S, B = torch.meshgrid(
        torch.linspace(r.scale - 0.05, r.scale + 0.05, 101, dtype=torch.float64),
        torch.linspace(r.shift - 0.2, r.shift + 0.2, 101, dtype=torch.float64),
        indexing="ij",
    )
    grid = (gm - (S[..., None] * pm + B[..., None])).abs().sum(-1)
    assert float(cost(r.scale, r.shift)) <= float(grid.min()) + 1e-6


def test_disparity_mode_clamps_to_finite_depth():
    gt = torch.tensor([1.0, 2.0, 4.0, 8.0], dtype=torch.float64)
    mask = torch.tensor([True, True, True, True])
    s, b = 1.0, 0.1
    pred = s / (1.0 / gt - b)
    # Extra unmasked pixels: one far prediction whose aligned disparity goes negative, one invalid.
    pred_all = torch.cat([pred, torch.tensor([-5.0, 0.0], dtype=torch.float64)])
    gt_all = torch.cat([gt, torch.tensor([1.0, 1.0], dtype=torch.float64)])
    mask_all = torch.cat([mask, torch.tensor([False, False])])
    r = align_depth(pred_all, gt_all, mask_all, "lsq_scale_shift_disparity")
    assert torch.isfinite(r.aligned).all()
    assert r.aligned[-1] == 0  # pred = 0: invalid stays invalid
    assert r.aligned[-2] == 0  # negative prediction is invalid too
    # A far prediction (tiny disparity) with a negative shift gets clamped at the default cap 10 * max(gt).
    r2 = align_depth(torch.cat([pred, torch.tensor([1e9], dtype=torch.float64)]),
                     torch.cat([gt, torch.tensor([1.0], dtype=torch.float64)]),
                     torch.cat([mask, torch.tensor([False])]), "lsq_scale_shift_disparity")
    # aligned disparity = s/1e9 + 0.1 > 0: not clamped; then with an explicit floor above it, clamped.
    assert float(r2.aligned[-1]) == pytest.approx(1 / (1 / 1e9 + 0.1), rel=1e-9)
    r3 = align_depth(torch.cat([pred, torch.tensor([1e9], dtype=torch.float64)]),
                     torch.cat([gt, torch.tensor([1.0], dtype=torch.float64)]),
                     torch.cat([mask, torch.tensor([False])]), "lsq_scale_shift_disparity",
                     min_disparity=0.5)
    assert float(r3.aligned[-1]) == pytest.approx(2.0)
    # Negative disparity shift: large predictions would go to negative disparity; they are capped.
    b_neg = -0.05
    pred_neg = s / (1.0 / gt - b_neg)
    far = torch.tensor([1e6], dtype=torch.float64)
    r4 = align_depth(torch.cat([pred_neg, far]), torch.cat([gt, torch.ones(1, dtype=torch.float64)]),
                     torch.cat([mask, torch.tensor([False])]), "lsq_scale_shift_disparity")
    assert r4.shift == pytest.approx(b_neg)
    assert float(r4.aligned[-1]) == pytest.approx(10 * float(gt.max()))


def test_depth_constant_prediction_falls_back_with_warning():
    gt = torch.tensor([1.0, 2.0, 3.0])
    pred = torch.full((3,), 2.0)
    mask = torch.ones(3, dtype=torch.bool)
    for mode in ["lsq_scale_shift", "l1_scale_shift"]:
        with pytest.warns(DegenerateAlignmentWarning):
            r = align_depth(pred, gt, mask, mode)
        assert r.shift == 0.0
        assert r.scale == pytest.approx(1.0)  # lsq: <p,g>/<p,p> = 12/12; l1: median ratio = 1


def test_depth_input_errors():
    gt, mask = _depth_pair()
    with pytest.raises(GeometryError) as e:
        align_depth(gt, gt, torch.zeros_like(mask), "median")
    assert e.value.field == "mask"
    with pytest.raises(GeometryError) as e:
        align_depth(gt, gt, mask.float(), "median")
    assert e.value.field == "mask"
    with pytest.raises(GeometryError) as e:
        align_depth(gt, gt[..., :-1], mask, "median")
    assert e.value.field == "gt"
    with pytest.raises(GeometryError) as e:
        align_depth(gt, gt, mask, "bogus")
    assert e.value.field == "mode"
    with pytest.raises(GeometryError) as e:
        align_depth(-gt, gt, mask, "lsq_scale_shift_disparity")
    assert e.value.field == "pred"
    nan_pred = torch.where(mask, torch.full_like(gt, float("nan")), gt)
    with pytest.raises(GeometryError) as e:
        align_depth(nan_pred, gt, mask, "lsq_scale")
    assert e.value.field == "pred"
    assert issubclass(GeometryError, ValueError)
