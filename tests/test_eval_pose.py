"""ATE / RPE against evo (PoseTrajectory3D, APE and RPE metrics) and known answers."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dynamicverse.errors import EvaluationError
from dynamicverse.eval import ate, rpe

evo_metrics = pytest.importorskip("evo.core.metrics")
from evo.core.trajectory import PoseTrajectory3D  # noqa: E402


def random_trajectory(rng, n, step=0.3, rot_step=0.15):
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(np.cumsum(rng.normal(0, rot_step, (n, 3)), axis=0)).as_matrix()
    T[:, :3, 3] = np.cumsum(rng.normal(0, step, (n, 3)), axis=0)
    return T


def noisy_copy(rng, T, scale=2.5):
    """A similarity-transformed, perturbed copy of a trajectory (what an estimator returns)."""
    S = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
    out = T.copy()
    out[:, :3, :3] = S @ T[:, :3, :3] @ Rotation.from_rotvec(rng.normal(0, 0.05, (len(T), 3))).as_matrix()
    out[:, :3, 3] = scale * (T[:, :3, 3] + rng.normal(0, 0.1, (len(T), 3))) @ S.T + rng.normal(size=3)
    return out


def evo_pair(est, ref, align):
    ts = np.arange(len(ref), dtype=float)
    traj_ref = PoseTrajectory3D(poses_se3=list(ref), timestamps=ts)
    traj_est = PoseTrajectory3D(poses_se3=list(copy.deepcopy(est)), timestamps=ts)
    if align != "none":
        traj_est.align(traj_ref, correct_scale=(align == "sim3"))
    return traj_est, traj_ref


def evo_stats(metric):
    return metric.get_all_statistics()


STATS = ("rmse", "mean", "median", "std", "min", "max")


@pytest.mark.parametrize("align", ["sim3", "se3", "none"])
def test_ate_matches_evo_ape(align):
    rng = np.random.default_rng(0)
    ref = random_trajectory(rng, 60)
    est = noisy_copy(rng, ref)
    traj_est, traj_ref = evo_pair(est, ref, align)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((traj_ref, traj_est))
    res = ate(est, ref, align=align)
    np.testing.assert_allclose(res.errors, ape.error, atol=1e-6, rtol=0)
    stats = evo_stats(ape)
    for key in STATS:
        assert getattr(res, key) == pytest.approx(stats[key], abs=1e-6)
    np.testing.assert_allclose(res.est_aligned, np.stack(traj_est.poses_se3), atol=1e-6)


@pytest.mark.parametrize("align", ["sim3", "se3", "none"])
@pytest.mark.parametrize("delta", [1, 2, 5])
@pytest.mark.parametrize("all_pairs", [True, False])
def test_rpe_matches_evo_rpe(align, delta, all_pairs):
    rng = np.random.default_rng(delta)
    ref = random_trajectory(rng, 41)
    est = noisy_copy(rng, ref)
    traj_est, traj_ref = evo_pair(est, ref, align)
    res = rpe(est, ref, delta=delta, align=align, all_pairs=all_pairs)
    for relation, ours in (
        (evo_metrics.PoseRelation.translation_part, res.trans),
        (evo_metrics.PoseRelation.rotation_angle_deg, res.rot),
    ):
        metric = evo_metrics.RPE(relation, delta=delta, delta_unit=evo_metrics.Unit.frames, all_pairs=all_pairs)
        metric.process_data((traj_ref, traj_est))
        np.testing.assert_allclose(ours.errors, metric.error, atol=1e-6, rtol=0)
        stats = evo_stats(metric)
        for key in STATS:
            assert getattr(ours, key) == pytest.approx(stats[key], abs=1e-6)
    assert len(res.pairs) == len(metric.delta_ids)
    assert res.pairs[:, 1].tolist() == list(metric.delta_ids)


def test_sim3_copy_has_zero_error():
    rng = np.random.default_rng(1)
    ref = random_trajectory(rng, 30)
    S = Rotation.random(random_state=3).as_matrix()
    est = ref.copy()
    est[:, :3, :3] = S @ ref[:, :3, :3]
    est[:, :3, 3] = 0.2 * ref[:, :3, 3] @ S.T + np.array([5.0, -1.0, 2.0])
    res = ate(est, ref, align="sim3")
    assert res.rmse < 1e-9
    assert res.scale == pytest.approx(5.0)
    r = rpe(est, ref, delta=3, align="sim3")
    assert r.trans.rmse < 1e-9 and r.rot.rmse < 1e-6
    # without scale correction the error is large; rigid alignment cannot fix the scale
    assert ate(est, ref, align="se3").rmse > 0.1


def test_rigid_copy_rpe_is_zero_without_alignment():
    rng = np.random.default_rng(2)
    ref = random_trajectory(rng, 20)
    G = np.eye(4)
    G[:3, :3] = Rotation.random(random_state=5).as_matrix()
    G[:3, 3] = [1.0, 2.0, 3.0]
    est = G @ ref  # the same motion in another world frame
    r = rpe(est, ref, align="none")
    assert r.trans.rmse < 1e-9 and r.rot.rmse < 1e-6
    assert ate(est, ref, align="none").rmse > 0.5
    assert ate(est, ref, align="se3").rmse < 1e-9


def test_known_rpe_rotation_error():
    ref = np.tile(np.eye(4), (3, 1, 1))
    est = ref.copy()
    est[2, :3, :3] = Rotation.from_euler("z", 10, degrees=True).as_matrix()
    r = rpe(est, ref, delta=1, align="none")
    np.testing.assert_allclose(r.rot.errors, [0.0, 10.0], atol=1e-9)
    np.testing.assert_allclose(r.trans.errors, [0.0, 0.0], atol=1e-12)


def test_torch_input_and_errors():
    rng = np.random.default_rng(3)
    ref = random_trajectory(rng, 10)
    est = noisy_copy(rng, ref)
    a = ate(torch.from_numpy(est), torch.from_numpy(ref))
    assert a.rmse == pytest.approx(ate(est, ref).rmse, abs=1e-12)
    with pytest.raises(EvaluationError, match="associate"):
        ate(est[:9], ref)
    with pytest.raises(EvaluationError, match="4, 4"):
        ate(est[:, :3], ref)
    with pytest.raises(EvaluationError, match="delta"):
        rpe(est, ref, delta=0)
    with pytest.raises(EvaluationError, match="no frame pair"):
        rpe(est, ref, delta=10)
    with pytest.raises(EvaluationError, match="align"):
        ate(est, ref, align="sim2")
    bad = est.copy()
    bad[0, 0, 3] = np.nan
    with pytest.raises(EvaluationError, match="finite"):
        ate(bad, ref)
