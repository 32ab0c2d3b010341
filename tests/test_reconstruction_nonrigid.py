"""Stage 4 of dynamic bundle adjustment: non-rigid BA of the dynamic tracks and dense depth.

A small synthetic scene (16 frames, 96 x 160, orbiting camera, two rigid objects and the
deforming blob) with ground-truth cameras and K, ground-truth tracks (0.3 px noise) and a
depth prior corrupted like a monocular one (per-frame scale drift 10 %, correlated noise 5 %).
Static points are the ground truth (a perfect stage 3). Measured values are in
docs/reconstruction.md ("Stage 4"); thresholds leave a margin.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from dynamicverse.models.depth import corrupt_depth_prior
from dynamicverse.reconstruction import nonrigid_ba
from dynamicverse.reconstruction.config import NonRigidConfig
from dynamicverse.reconstruction.state import DYNAMIC, STATIC, ReconstructionState, Tracks
from dynamicverse.reconstruction.suite import structured_depth_prior
from dynamicverse.reconstruction.tracks_util import lift_observations
from dynamicverse.synthetic import make_scene
from recon_helpers import ground_truth_tracks, ground_truth_video, labels_from_objects

T, H, W, STEP = 16, 96, 160, 6


class _Setup:
    def __init__(self, seed: int = 0):
        self.scene = make_scene(seed, T, H, W, 3, camera_motion="orbit")
        self.rgb, self.depth, self.K, self.c2w, inst = ground_truth_video(self.scene)
        self.dyn_mask = inst > 0
        self.tracks, self.obj = ground_truth_tracks(self.scene, step=STEP, noise_px=0.3)
        self.labels = labels_from_objects(self.obj)
        world = self.scene.frames.world
        vv, uu = np.mgrid[STEP // 2: H: STEP, STEP // 2: W: STEP]
        # (N, T, 3) true world position of each track at each frame
        self.gt = np.stack([world.correspondences(0, t)["points"][vv, uu].reshape(-1, 3) for t in range(T)], 1)
        self.prior, _ = corrupt_depth_prior(self.depth, self.K, seed=seed + 7, scale_drift=0.1, noise=0.05)

    def state(self, tracks: Tracks | None = None, labels: np.ndarray | None = None) -> ReconstructionState:
        labels = self.labels if labels is None else labels
        st = ReconstructionState(
            frames=self.rgb, depth_prior=self.prior, K=self.K, tracks=tracks or self.tracks, flow=None,
            cam2world=self.c2w, dynamic_mask=self.dyn_mask, track_labels=labels.copy(),
        )
        static = np.flatnonzero(labels == STATIC)
        st.static_points, st.static_track_index = self.gt[static, 0], static
        st.static_energy = np.zeros(len(static))
        return st

    def error(self, st: ReconstructionState, objects=(1, 2, 3)) -> float:
        """Mean 3D error of the dynamic points (metres) over their observations on ``objects``."""
        ids = st.dynamic_track_index
        sel = np.isin(self.obj[ids], objects)
        P = st.dynamic_points[sel]
        ok = np.isfinite(P[..., 0])
        return float(np.linalg.norm(P - self.gt[ids[sel]], axis=-1)[ok].mean())

    def lifted_error(self) -> float:
        ids = np.flatnonzero(self.labels == DYNAMIC)
        k, t = np.nonzero(self.tracks.visible[ids])
        X = lift_observations(self.state(), k, t, self.tracks.uv[ids][k, t].astype(np.float64), self.K, self.c2w)
        return float(np.nanmean(np.linalg.norm(X - self.gt[ids][k, t], axis=1)))

    def absrel(self, d: np.ndarray, region: np.ndarray) -> float:
        ok = (self.depth > 0) & (d > 0) & region
        return float(np.mean(np.abs(d[ok] - self.depth[ok]) / self.depth[ok]))


@pytest.fixture(scope="module")
def setup() -> _Setup:
    return _Setup()


@pytest.fixture(scope="module")
def solved(setup):
    st = setup.state()
    nonrigid_ba.run(st, NonRigidConfig(energy_quantile=1.0))
    return st


@pytest.fixture(scope="module")
def reprojection_only(setup):
    st = setup.state()
    nonrigid_ba.run(st, NonRigidConfig(arap_weight=0.0, smooth_weight=0.0, energy_quantile=1.0))
    return st


def test_outputs_shapes_and_timing(setup, solved):
    D = int((setup.labels == DYNAMIC).sum())
    assert solved.dynamic_points.shape == (D, T, 3)
    assert solved.dynamic_track_index.shape == (D,) and solved.dynamic_energy.shape == (D,)
    vis = setup.tracks.visible[solved.dynamic_track_index]
    assert np.array_equal(np.isfinite(solved.dynamic_points[..., 0]), vis)
    assert solved.depth.shape == (T, H, W) and solved.depth.dtype == np.float32
    assert np.all((solved.depth > 0) == (setup.prior > 0))
    assert solved.timings["nonrigid"] > 0


def test_reduces_3d_error_against_lifted_prior(setup, solved):
    # measured: lifted prior 0.39 m, non-rigid BA 0.05 m
    assert setup.error(solved) < 0.3 * setup.lifted_error()


def test_motion_priors_help(setup, solved, reprojection_only):
    # measured: reprojection + anchor 0.157 m, + ARAP + smoothness 0.050 m; per object
    # (rigid, rigid, blob) 0.157/0.206/0.126 -> 0.054/0.050/0.046
    assert setup.error(solved) < 0.6 * setup.error(reprojection_only)
    for o in (1, 2, 3):
        assert setup.error(solved, (o,)) < 0.8 * setup.error(reprojection_only, (o,))


def test_dense_depth_improves_over_prior(setup, solved):
    everywhere = np.ones_like(setup.dyn_mask)
    # measured: prior 0.096 / 0.096 / 0.096 -> 0.026 / 0.030 / 0.025 (all / dynamic / static; static field)
    assert setup.absrel(solved.depth, everywhere) < 0.5 * setup.absrel(setup.prior, everywhere)
    assert setup.absrel(solved.depth, setup.dyn_mask) < 0.6 * setup.absrel(setup.prior, setup.dyn_mask)
    assert setup.absrel(solved.depth, ~setup.dyn_mask) < 0.5 * setup.absrel(setup.prior, ~setup.dyn_mask)


def test_energy_filter_removes_corrupted_tracks(setup):
    rng = np.random.default_rng(3)
    dyn = np.flatnonzero(setup.labels == DYNAMIC)
    bad = rng.choice(dyn, size=max(2, len(dyn) // 25), replace=False)
    uv = setup.tracks.uv.copy()
    for k in bad:  # the tracker jumps to another surface point and jitters from a random frame on
        frames = np.flatnonzero(setup.tracks.visible[k])
        t0 = frames[rng.integers(0, max(1, len(frames) // 2))]
        angle = rng.uniform(0, 2 * np.pi)
        uv[k, t0:] += 12.0 * np.array([np.cos(angle), np.sin(angle)]) + rng.normal(0, 2.0, (T - t0, 2))
    uv[..., 0] = np.clip(uv[..., 0], 0, W - 1)
    uv[..., 1] = np.clip(uv[..., 1], 0, H - 1)
    st = setup.state(Tracks(uv, setup.tracks.visible))
    nonrigid_ba.run(st, NonRigidConfig())
    kept = set(st.dynamic_track_index.tolist())
    removed_bad = np.mean([k not in kept for k in bad])
    removed_good = np.mean([k not in kept for k in dyn if k not in set(bad.tolist())])
    assert removed_bad >= 0.65, removed_bad
    assert removed_good <= 0.05, removed_good


def test_no_dynamic_tracks_warns_and_densifies(setup):
    labels = np.where(setup.labels == DYNAMIC, -1, setup.labels).astype(np.int8)
    st = setup.state(labels=labels)
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        nonrigid_ba.run(st, NonRigidConfig())
    assert any("no dynamic tracks" in w for w in st.warnings)
    assert st.dynamic_points.shape == (0, T, 3)
    # static region still gets the per-frame scale of the static points
    assert setup.absrel(st.depth, ~setup.dyn_mask) < 0.5 * setup.absrel(setup.prior, ~setup.dyn_mask)


def test_config_is_a_dataclass_with_documented_defaults():
    names = {f.name for f in dataclasses.fields(NonRigidConfig)}
    assert {"knn", "arap_weight", "smooth_weight", "depth_prior_weight", "energy_quantile", "energy_floor"} <= names


def test_static_field_corrects_a_structured_prior(setup):
    """A monocular-network-like prior (x 1.25, blurred, a smooth random 6 x 6 log-scale field per
    frame of strength 0.2): the static field fitted to (perfect) static points removes most of its
    static error; the normalised-convolution map of the same points removes less."""
    prior, _ = structured_depth_prior(setup.depth, setup.K, seed=5, strength=0.2)
    st = setup.state()
    st.depth_prior = prior
    static = ~setup.dyn_mask

    def absrel(log_map):
        d = prior * np.exp(log_map)
        ok = (setup.depth > 0) & static
        d = d * np.median(setup.depth[ok] / d[ok])  # the video's one scale is free
        return setup.absrel(d, static)

    field = absrel(nonrigid_ba.static_field(st, NonRigidConfig()))
    samples = nonrigid_ba.keep_prior_global_scale(nonrigid_ba.static_scales(st))
    legacy = nonrigid_ba.dense_depth(st, NonRigidConfig(), samples, [(np.zeros((0, 2)), np.zeros(0))] * T)
    before = absrel(np.zeros_like(prior))
    # measured: prior 0.145, normalised convolution 0.077, field 0.056 (0.044 without point offsets:
    # these static points are perfect, so their level is information too)
    assert field < 0.45 * before, (field, before)
    assert field < 0.85 * absrel(np.log(np.maximum(legacy, 1e-9) / np.maximum(prior, 1e-9))), field
