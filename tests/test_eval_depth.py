"""Depth metrics: hand-computed values, alignment modes, validity, aggregation, errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dynamicverse.errors import EvaluationError
from dynamicverse.eval import DepthMetrics, depth_metrics
from dynamicverse.eval.depth import mean_depth_metrics


def rand_gt(rng, shape=(3, 12, 16), lo=1.0, hi=20.0):
    return rng.uniform(lo, hi, shape)


def test_hand_computed_values_without_alignment():
    gt = np.array([[1.0, 2.0, 4.0]])
    pred = np.array([[1.1, 2.0, 3.0]])
    m = depth_metrics(pred, gt, alignment="none")
    assert isinstance(m, DepthMetrics)
    assert m.num_valid == 3
    assert m.abs_rel == pytest.approx((0.1 / 1 + 0 + 1 / 4) / 3)
    assert m.sq_rel == pytest.approx((0.01 / 1 + 0 + 1 / 4) / 3)
    assert m.rmse == pytest.approx(math.sqrt((0.01 + 0 + 1) / 3))
    assert m.log_rmse == pytest.approx(math.sqrt((math.log(1.1) ** 2 + 0 + math.log(0.75) ** 2) / 3))
    # ratios 1.1, 1.0, 4/3: two below 1.25, all three below 1.5625
    assert m.delta1 == pytest.approx(2 / 3)
    assert m.delta2 == 1.0 and m.delta3 == 1.0


def test_perfect_prediction_and_result_is_plain_floats():
    rng = np.random.default_rng(0)
    gt = rand_gt(rng)
    m = depth_metrics(gt.copy(), gt, alignment="none")
    assert m.abs_rel == 0 and m.rmse == 0 and m.delta1 == 1.0
    assert all(type(v) in (float, int) for v in m.as_dict().values())
    with pytest.raises(Exception):
        m.abs_rel = 1.0  # frozen


@pytest.mark.parametrize(
    "mode,make_pred",
    [
        ("median", lambda g: 3.0 * g),
        ("lsq_scale", lambda g: 0.25 * g),
        ("lsq_scale_shift", lambda g: 0.5 * g - 0.3),
        ("l1_scale_shift", lambda g: 2.0 * g + 1.0),
        ("lsq_scale_shift_disparity", lambda g: 1.0 / (0.2 / g + 0.05)),
    ],
)
def test_alignment_recovers_known_scale_and_shift(mode, make_pred):
    rng = np.random.default_rng(1)
    gt = rand_gt(rng)
    m = depth_metrics(make_pred(gt), gt, alignment=mode)
    assert m.abs_rel < 1e-9
    assert m.rmse < 1e-7
    assert m.delta1 == 1.0


def test_disparity_space_prediction():
    rng = np.random.default_rng(2)
    gt = rand_gt(rng)
    disparity = 4.0 / gt + 0.1  # an affine-invariant disparity output
    m = depth_metrics(disparity, gt, alignment="lsq_scale_shift_disparity", pred_space="disparity")
    assert m.abs_rel < 1e-9


def test_validity_mask_excludes_invalid_and_far_pixels():
    rng = np.random.default_rng(3)
    gt = rand_gt(rng, (2, 8, 8), 1.0, 90.0)
    gt[0, 0, :] = 0.0
    gt[1, 1, :] = np.nan
    pred = gt.copy()
    far = gt >= 70.0
    pred[far] = 1000.0  # garbage where gt is beyond max_depth
    pred[0, 0, :] = 123.0  # garbage where gt is invalid
    m = depth_metrics(pred, gt, alignment="none", max_depth=70.0)
    expected = np.isfinite(gt) & (gt > 0) & (gt < 70)
    assert m.num_valid == int(expected.sum())
    assert m.abs_rel == 0.0
    m2 = depth_metrics(pred, gt, alignment="none", min_depth=10.0, max_depth=70.0)
    assert m2.num_valid == int((expected & (gt > 10)).sum())


def test_per_frame_vs_per_sequence_alignment():
    rng = np.random.default_rng(4)
    gt = rand_gt(rng)
    pred = gt * np.array([1.0, 2.0, 4.0])[:, None, None]  # each frame its own scale
    assert depth_metrics(pred, gt, alignment="lsq_scale", per="frame").abs_rel < 1e-12
    assert depth_metrics(pred, gt, alignment="lsq_scale", per="sequence").abs_rel > 0.1


def test_sequence_pools_valid_pixels():
    rng = np.random.default_rng(5)
    gt = rand_gt(rng, (2, 10, 10))
    pred = gt.copy()
    pred[0] *= 1.1  # abs_rel 0.1 on frame 0
    pred[1] *= 1.3  # abs_rel 0.3 on frame 1
    gt[1, :5] = 0  # frame 1 keeps half of its pixels
    n0, n1 = 100, 50
    pooled = depth_metrics(pred, gt, alignment="none", aggregate="pixels")
    assert pooled.num_valid == n0 + n1
    assert pooled.abs_rel == pytest.approx((0.1 * n0 + 0.3 * n1) / (n0 + n1))
    assert pooled.delta1 == pytest.approx(n0 / (n0 + n1))  # 1.3 >= 1.25 fails delta1
    per_frame = depth_metrics(pred, gt, alignment="none", aggregate="frames")
    assert per_frame.abs_rel == pytest.approx(0.2)
    assert per_frame.delta1 == pytest.approx(0.5)


def test_clip_applies_to_aligned_prediction():
    gt = np.full((1, 2, 2), 50.0)
    pred = np.array([[[50.0, 100.0], [50.0, 0.5]]])
    m = depth_metrics(pred, gt, alignment="none", clip=(1.0, 60.0))
    # clipped prediction: 50, 60, 50, 1
    assert m.abs_rel == pytest.approx((0 + 10 / 50 + 0 + 49 / 50) / 4)
    m_hi = depth_metrics(pred, gt, alignment="none", clip=60.0)
    assert m_hi.rmse == pytest.approx(math.sqrt((0 + 100 + 0 + 49.5**2) / 4))


def test_2d_and_torch_inputs_agree():
    rng = np.random.default_rng(6)
    gt = rand_gt(rng, (9, 11))
    pred = 1.7 * gt + rng.normal(0, 0.5, gt.shape)
    a = depth_metrics(pred, gt, alignment="lsq_scale_shift")
    b = depth_metrics(torch.from_numpy(pred).float(), torch.from_numpy(gt).float(), alignment="lsq_scale_shift")
    c = depth_metrics(pred[None], gt[None], alignment="lsq_scale_shift", per="frame")
    assert a.num_valid == b.num_valid == c.num_valid == gt.size
    assert b.abs_rel == pytest.approx(a.abs_rel, rel=1e-5)
    assert c.abs_rel == pytest.approx(a.abs_rel, rel=1e-12)


def test_nonfinite_prediction_counts_as_error_not_crash():
    gt = np.full((1, 1, 4), 2.0)
    pred = np.array([[[2.0, 2.0, 2.0, np.nan]]])
    m = depth_metrics(pred, gt, alignment="none")
    assert m.num_valid == 4
    assert m.delta1 == pytest.approx(0.75)


def test_errors():
    gt = np.ones((2, 3, 3))
    with pytest.raises(EvaluationError, match="shapes differ"):
        depth_metrics(np.ones((2, 3, 4)), gt)
    with pytest.raises(EvaluationError, match="no valid"):
        depth_metrics(gt, np.zeros_like(gt))
    with pytest.raises(EvaluationError, match="unknown alignment"):
        depth_metrics(gt, gt, alignment="magic")
    with pytest.raises(EvaluationError):
        depth_metrics(gt, gt, per="clip")
    with pytest.raises(EvaluationError, match="unusable"):
        depth_metrics(-gt, gt, alignment="lsq_scale_shift_disparity")


def test_mean_depth_metrics():
    a = DepthMetrics(0.1, 0.2, 1.0, 0.1, 0.9, 0.95, 1.0, 10)
    b = DepthMetrics(0.3, 0.4, 3.0, 0.3, 0.5, 0.75, 1.0, 30)
    m = mean_depth_metrics([a, b])
    assert m.abs_rel == pytest.approx(0.2) and m.rmse == pytest.approx(2.0) and m.num_valid == 40
