"""Stages 2 and 3 on synthetic scenes with ground-truth tracks and a corrupted depth prior."""

import warnings

import numpy as np
import pytest

from dynamicverse.eval import ate
from dynamicverse.models import corrupt_depth_prior
from dynamicverse.reconstruction import camera_init, static_ba
from dynamicverse.reconstruction.config import CameraInitConfig, StaticBAConfig
from dynamicverse.reconstruction.state import ReconstructionState
from dynamicverse.synthetic import make_scene
from recon_helpers import ground_truth_tracks, ground_truth_video, labels_from_objects


def _state(motion, seed=0, outliers=0):
    scene = make_scene(seed, 16, 96, 160, 2, camera_motion=motion)
    rgb, depth, K, c2w, _ = ground_truth_video(scene)
    tracks, obj = ground_truth_tracks(scene, step=6, seed_frames=(0, 8), noise_px=0.3)
    rng = np.random.default_rng(seed)
    bad = rng.choice(np.flatnonzero(obj == 0), outliers, replace=False)
    tracks.uv[bad, 8:] += rng.normal(0, 10, tracks.uv[bad, 8:].shape).astype(np.float32)
    prior, K_prior = corrupt_depth_prior(depth, K, seed, focal_error=0.2)
    state = ReconstructionState(frames=rgb, depth_prior=prior, K=K_prior.copy(), tracks=tracks, flow=None)
    state.track_labels = labels_from_objects(obj)
    return state, K, c2w, K_prior, bad


@pytest.fixture(scope="module")
def orbit():
    state, K, c2w, K_prior, bad = _state("orbit", outliers=25)
    camera_init.run(state, CameraInitConfig())
    after_init = (state.K.copy(), state.cam2world.copy())
    static_ba.run(state, StaticBAConfig())
    return state, K, c2w, K_prior, after_init, bad


def test_camera_init_recovers_focal_and_poses_from_a_20_percent_wrong_focal(orbit):
    _, K, c2w, K_prior, (K_init, c2w_init), _ = orbit
    assert abs(K_prior[0, 0] / K[0, 0] - 1) == pytest.approx(0.2)
    assert abs(K_init[0, 0] / K[0, 0] - 1) < 0.05  # measured 0.9 %
    assert ate(c2w_init, c2w).rmse < 0.02  # measured 9.8 mm over a 0.59 m path


def test_static_ba_improves_on_camera_init(orbit):
    state, K, c2w, _, (K_init, c2w_init), _ = orbit
    assert ate(state.cam2world, c2w).rmse < 0.6 * ate(c2w_init, c2w).rmse  # measured 2.7 vs 9.8 mm
    assert abs(state.K[0, 0] / K[0, 0] - 1) < 0.03  # measured 0.7 %
    assert np.median(state.static_energy) < 1.0  # track noise 0.3 px per axis


def test_static_ba_keeps_no_high_energy_points_from_corrupted_tracks(orbit):
    state, bad = orbit[0], orbit[-1]
    threshold = StaticBAConfig().outlier_threshold_px
    assert state.static_energy.max() <= threshold
    # A corrupted track may stay if its good half survives; its corrupted observations must not.
    index = {k: i for i, k in enumerate(state.static_track_index)}
    for k in bad[np.isin(bad, state.static_track_index)]:
        assert state.static_energy[index[k]] < threshold


def test_rotation_heavy_camera_gets_its_focal():
    state, K, c2w, _, _ = _state("rotation")
    camera_init.run(state, CameraInitConfig())
    static_ba.run(state, StaticBAConfig())
    assert abs(state.K[0, 0] / K[0, 0] - 1) < 0.03  # measured 0.4-1 %
    assert ate(state.cam2world, c2w).rmse < 0.01


def test_translating_camera_keeps_the_focal_prior_with_a_warning():
    state, K, c2w, K_prior, _ = _state("translation", seed=1)
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        camera_init.run(state, CameraInitConfig())
    assert not state.focal_observable and any("not determined by the data" in w for w in state.warnings)
    assert state.K[0, 0] == pytest.approx(K_prior[0, 0])
    static_ba.run(state, StaticBAConfig())
    assert state.K[0, 0] == pytest.approx(K_prior[0, 0])
    # Translation only: a wrong focal scales the trajectory, which Sim(3) alignment absorbs.
    assert ate(state.cam2world, c2w).rmse < 0.01
