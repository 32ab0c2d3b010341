"""The structured depth prior of the benchmark (monocular-network-like errors) and its scores."""

import os
import shlex
import subprocess
import sys

import numpy as np
import pytest

from dynamicverse.reconstruction import scale_field
from dynamicverse.reconstruction.suite import structured_depth_prior, structured_metrics


def _depth(T=4, H=48, W=64):
    """A sloped floor-like depth with a hole of invalid pixels (0)."""
    v = np.arange(H, dtype=np.float64)[:, None]
    u = np.arange(W, dtype=np.float64)[None, :]
    depth = np.broadcast_to(2.0 + 0.05 * v + 0.01 * u, (T, H, W)).copy()
    depth[:, 5:9, 10:14] = 0
    return depth


K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])


def test_structured_prior_scale_field_and_focal():
    depth = _depth()
    prior, K_guess = structured_depth_prior(depth, K, seed=3, strength=0.15)
    assert prior.shape == depth.shape and prior.dtype == np.float32
    assert np.all(prior[depth == 0] == 0) and np.all(prior[depth > 0] > 0)
    assert K_guess[0, 0] == pytest.approx(115.0) and K_guess[1, 1] == pytest.approx(115.0)
    assert np.array_equal(K_guess[:2, 2], K[:2, 2])
    again, _ = structured_depth_prior(depth, K, seed=3, strength=0.15)
    assert np.array_equal(prior, again)  # deterministic per seed
    # the log ratio to 1.25 x truth is the smooth field (the blur barely changes a linear ramp)
    valid = depth > 0
    log_ratio = np.where(valid, np.log(np.where(valid, prior, 1) / (1.25 * np.where(valid, depth, 1))), 0)
    spread = [log_ratio[t][valid[t]].std() for t in range(len(depth))]
    assert 0.05 < np.mean(spread) < 0.2, spread
    assert np.abs(log_ratio[0] - log_ratio[1])[valid[0]].mean() > 0.05  # a new field every frame
    # smooth: neighbours differ by a small part of the spread (white noise would differ by ~1.4x it)
    step = np.abs(np.diff(log_ratio[:, 20:30], axis=2)).mean()
    assert step < 0.2 * np.mean(spread), (step, spread)


def test_structured_prior_without_field_is_the_scaled_blurred_truth():
    depth = np.full((2, 32, 32), 3.0)
    prior, _ = structured_depth_prior(depth, K, seed=0, strength=0.0, focal_error=0.0)
    assert np.allclose(prior, 3.75)


def test_structured_metrics_ignore_one_global_scale_and_score_the_rest():
    depth = _depth()
    T = len(depth)
    cam2world = np.tile(np.eye(4), (T, 1, 1))
    cam2world[:, 0, 3] = np.arange(T) * 0.5  # a straight path of 1.5 m
    scaled = cam2world.copy()
    scaled[:, :3, 3] *= 3.0
    m = structured_metrics(2.0 * depth, depth, K=K * 1.1, K_true=K, cam2world=scaled, cam2world_true=cam2world)
    assert m["abs_rel"] == pytest.approx(0.0, abs=1e-6)
    assert m["focal_error"] == pytest.approx(0.1)
    assert m["ate_path"] == pytest.approx(0.0, abs=1e-9)
    noisy = cam2world.copy()
    noisy[1, 1, 3] += 0.03
    worse = depth.copy()
    worse[0] *= 1.2  # a per-frame scale error is not absorbed by the video's one scale
    m = structured_metrics(worse, depth, cam2world=noisy, cam2world_true=cam2world)
    assert m["abs_rel"] > 0.02 and np.isnan(m["focal_error"])
    assert 0.005 < m["ate_path"] < 0.03 / 1.5


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
COMMAND = ("python benchmarks/reconstruction_accuracy.py --prior structured --frames 30 50 --seeds 0 1 "
           "--strengths 0.05 0.15 0.25 --height {size} --real ../shared/data")
#: (size arguments, with the KITTI sample, largest result / prior at any strength, at strengths >= 0.15)
COMMANDS = [("96 --width 160", True, 0.9, 0.75), ("128 --width 224", False, 0.7, 0.55)]


def _rows(text: str) -> list[list[str]]:
    return [[c.strip() for c in line.strip("|").split("|")] for line in text.splitlines()
            if line.startswith("| ") and not line.startswith("| frames")]


@pytest.mark.parametrize("size, kitti, worst, strong", COMMANDS, ids=["96x160", "128x224"])
def test_documented_benchmark_commands_run_as_written(size, kitti, worst, strong):
    """The commands of docs/reconstruction.md ("Structured depth priors"), run exactly as written."""
    command = COMMAND.format(size=size)
    if not kitti:
        command = command.replace(" --real ../shared/data", "")
    with open(os.path.join(ROOT, "docs", "reconstruction.md")) as f:
        assert command in f.read()
    argv = shlex.split(command)
    done = subprocess.run([sys.executable, *argv[1:]], cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-2000:]
    rows = _rows(done.stdout)
    synthetic = [r for r in rows if r[1] != "-"]
    kitti_rows = [r for r in rows if r[1] == "-"]
    assert len(synthetic) == 12 and len(kitti_rows) == (3 if kitti else 0)
    assert all(r[7].startswith("refused: ") and float(r[6]) > 0 for r in kitti_rows)  # 3 frames far apart: no shared track
    for r in synthetic:
        ate, focal, strength = float(r[4].rstrip(" %")), float(r[5].rstrip(" %")), float(r[2])
        prior, result = float(r[6]), float(r[7])
        assert ate < 2.0, r  # % of the path; measured 0.13-0.37
        assert focal <= 5.0, r  # % from a +15 % guess; measured at most 4.4 (96 x 160) and 3.2 (128 x 224)
        assert 0 < result < worst * prior, r  # measured at most 0.80 (96 x 160) and 0.61 (128 x 224)
        if strength >= 0.15:
            assert result < strong * prior, r  # measured at most 0.69 and 0.48


def _field_samples(fields, H, W, n, noise, seed):
    """Samples of known (T, gh, gw) fields at n random pixels per frame, with Gaussian noise;
    the sample's "track" alternates so the two folds interleave."""
    rng = np.random.default_rng(seed)
    out = []
    for t in range(len(fields)):
        uv = rng.uniform([0, 0], [W - 1, H - 1], (n, 2))
        nodes, w = scale_field.bilinear_weights(uv, H, W, fields.shape[1:])
        s = (fields[t].ravel()[nodes] * w).sum(1) + rng.normal(0, noise, n)
        out.append((uv, s, np.ones(n), np.arange(n)))
    return out


def test_scale_field_fit_recovers_a_smooth_field_and_its_dense_map():
    H, W, T, grid = 48, 80, 6, (4, 5)
    truth = np.random.default_rng(0).normal(0, 0.15, (T, *grid))
    samples = _field_samples(truth, H, W, 200, 0.03, seed=1)
    fields = scale_field.fit_fields(samples, H, W, grid, smoothness=0.1, temporal=0.0, loss_scale=0.1)
    assert np.abs(fields - truth).max() < 0.05
    dense = scale_field.dense_fields(truth, H, W)
    assert dense.shape == (T, H, W)
    assert np.allclose(dense[:, 0, 0], truth[:, 0, 0]) and np.allclose(dense[:, -1, -1], truth[:, -1, -1])
    nodes, w = scale_field.bilinear_weights(np.array([[17.3, 29.6]]), H, W, grid)
    assert (truth[2].ravel()[nodes] * w).sum() == pytest.approx(dense[2, 30, 17], abs=0.02)  # same bilinear rule


def test_scale_field_selection_keeps_the_prior_when_the_samples_are_noise():
    H, W, T, grid = 48, 80, 6, (4, 5)
    noise_only = _field_samples(np.zeros((T, *grid)), H, W, 100, 0.05, seed=2)
    folds = [sample[3] % 2 for sample in noise_only]
    fields, chosen = scale_field.select_fields(noise_only, folds, H, W, grid, smoothness=(0.1, 1.0, 10.0), temporal=0.05,
                                               loss_scale=0.1)
    assert chosen is None and not fields.any()
    field = np.random.default_rng(3).normal(0, 0.2, (T, *grid))
    samples = _field_samples(field, H, W, 100, 0.05, seed=4)
    fields, chosen = scale_field.select_fields(samples, [s[3] % 2 for s in samples], H, W, grid,
                                               smoothness=(0.03, 0.1, 0.3, 1.0, 3.0), temporal=0.05, loss_scale=0.1)
    assert chosen is not None and np.abs(fields - field).mean() < 0.5 * np.abs(field).mean()


def _tracked_samples(fields, H, W, points, frames_per_point, offset_of, noise, seed):
    """Samples of known (T, gh, gw) fields seen by ``points`` points that each live for
    ``frames_per_point`` consecutive frames (staggered starts), move across the image and carry
    their own constant log-scale error ``offset_of(first pixels (points, 2))`` (points,) in every frame."""
    rng = np.random.default_rng(seed)
    T = len(fields)
    start = rng.integers(0, T - frames_per_point + 1, points)
    uv0 = rng.uniform([0, 0], [W - 1, H - 1], (points, 2))
    velocity = rng.normal(0, 2.0, (points, 2))
    offsets = offset_of(uv0)
    per_frame = [([], [], []) for _ in range(T)]
    for p in range(points):
        for k in range(frames_per_point):
            uv = np.clip(uv0[p] + k * velocity[p], 0, [W - 1, H - 1])
            t = start[p] + k
            per_frame[t][0].append(uv), per_frame[t][1].append(p), per_frame[t][2].append(offsets[p])
    out = []
    for t, (uv, point, offset) in enumerate(per_frame):
        uv, point = np.array(uv).reshape(-1, 2), np.array(point, np.int64)
        nodes, w = scale_field.bilinear_weights(uv, H, W, fields.shape[1:])
        s = (fields[t].ravel()[nodes] * w).sum(1) + np.array(offset) + rng.normal(0, noise, len(point))
        out.append((uv, s, np.ones(len(point)), point))
    return out


def _systematic(uv):
    """A smooth error of each point by where it is first seen (a wrong focal length distorts the
    reconstruction smoothly): +-0.1 log scale from the left to the right of the 80-px image."""
    return 0.1 * (uv[:, 0] / 40.0 - 1.0)


def test_point_offsets_keep_the_points_own_errors_out_of_the_fields():
    """Each point carries a smooth systematic error of its own (as a wrong focal length gives
    every point): fitted with point offsets the fields recover the prior's per-frame error; without,
    the points' errors leak into them."""
    H, W, T, grid = 48, 80, 12, (4, 5)
    rng = np.random.default_rng(5)
    truth = rng.normal(0, 0.1, (T, *grid))
    truth -= truth.mean()  # a constant is the video's scale: not recoverable with offsets
    samples = _tracked_samples(truth, H, W, 300, 6, _systematic, 0.01, seed=6)
    kwargs = dict(smoothness=0.1, temporal=0.0, loss_scale=0.1)
    with_offsets = scale_field.fit_fields(samples, H, W, grid, point_offsets=True, **kwargs)
    without = scale_field.fit_fields(samples, H, W, grid, **kwargs)
    err_with = np.abs(with_offsets - with_offsets.mean() - truth).mean()
    err_without = np.abs(without - without.mean() - truth).mean()
    assert err_with < 0.3 * np.abs(truth).mean(), (err_with, np.abs(truth).mean())
    assert err_with < 0.5 * err_without, (err_with, err_without)


def test_point_offsets_recover_a_slow_drift_through_staggered_tracks():
    """A per-frame scale that drifts over the video (tracks 6 frames long, starting anywhere):
    the offsets take each point's level, the drift between frames stays in the fields."""
    H, W, T, grid = 48, 80, 20, (3, 3)
    drift = 0.2 * np.sin(np.linspace(0, np.pi, T))
    truth = np.broadcast_to(drift[:, None, None], (T, *grid)).copy()
    samples = _tracked_samples(truth, H, W, 400, 6, lambda uv: np.zeros(len(uv)), 0.01, seed=7)
    fields = scale_field.fit_fields(samples, H, W, grid, smoothness=1.0, temporal=0.05, loss_scale=0.1, point_offsets=True)
    recovered = fields.mean(axis=(1, 2))
    assert np.abs((recovered - recovered.mean()) - (drift - drift.mean())).max() < 0.03


def test_selection_with_point_offsets_keeps_the_prior_when_only_the_points_are_wrong():
    """Samples that are nothing but each point's own (smooth, systematic) error and noise: the
    selection with point offsets keeps the prior (zero field); without them the points' errors
    pass for a field of the prior."""
    H, W, T, grid = 48, 80, 12, (4, 5)
    samples = _tracked_samples(np.zeros((T, *grid)), H, W, 300, 6, _systematic, 0.02, seed=9)
    folds = [sample[3] % 2 for sample in samples]
    kwargs = dict(smoothness=(0.1, 1.0, 10.0), temporal=0.05, loss_scale=0.1)
    fields, chosen = scale_field.select_fields(samples, folds, H, W, grid, point_offsets=True, **kwargs)
    assert chosen is None and not fields.any()
    _, chosen = scale_field.select_fields(samples, folds, H, W, grid, **kwargs)
    assert chosen is not None


def test_selection_keeps_the_prior_in_a_frame_whose_held_out_points_say_it_is_right():
    """A prior wrong in every frame but one: the held-out errors of the cross-validation decide
    per frame, and that frame keeps the prior (zero field) while the others are corrected."""
    H, W, T, grid = 48, 80, 6, (4, 5)
    field = np.random.default_rng(10).normal(0, 0.2, (T, *grid))
    field[2] = 0
    samples = _field_samples(field, H, W, 100, 0.05, seed=11)
    fields, chosen = scale_field.select_fields(samples, [s[3] % 2 for s in samples], H, W, grid,
                                               smoothness=(0.03, 0.1, 0.3, 1.0, 3.0), temporal=0.05, loss_scale=0.1)
    assert chosen is not None
    assert not fields[2].any()
    assert all(np.abs(fields[t] - field[t]).mean() < 0.5 * np.abs(field[t]).mean() for t in (0, 1, 3, 4, 5))
