"""Focal errors: definitions checked on hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dynamicverse.errors import EvaluationError
from dynamicverse.eval import FocalErrors, focal_errors


def K(fx, fy, cx=320.0, cy=240.0):
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def test_single_frame():
    r = focal_errors(K(550, 500), K(500, 500))
    assert isinstance(r, FocalErrors)
    assert r.afe == pytest.approx(25.0)  # (50 + 0) / 2
    assert r.rfe == pytest.approx(0.05)  # (0.1 + 0) / 2
    assert r.num_frames == 1


def test_frames_are_averaged_and_gt_broadcasts():
    pred = np.stack([K(510, 490), K(600, 600)])
    r = focal_errors(pred, K(500, 500))
    # frame 0: |10|, |10| -> 10 px, 0.02; frame 1: 100, 100 -> 100 px, 0.2
    assert r.afe == pytest.approx(55.0)
    assert r.rfe == pytest.approx(0.11)
    assert r.num_frames == 2


def test_focal_pairs_and_torch():
    r = focal_errors(torch.tensor([[400.0, 420.0]]), np.array([500.0, 600.0]))
    assert r.afe == pytest.approx((100 + 180) / 2)
    assert r.rfe == pytest.approx((0.2 + 0.3) / 2)


def test_errors():
    with pytest.raises(EvaluationError, match="frames"):
        focal_errors(np.stack([K(1, 1)] * 2), np.stack([K(1, 1)] * 3))
    with pytest.raises(EvaluationError, match="positive"):
        focal_errors(K(1, 1), K(0, 1))
    with pytest.raises(EvaluationError, match="shape"):
        focal_errors(np.zeros((4, 4)), K(1, 1))
