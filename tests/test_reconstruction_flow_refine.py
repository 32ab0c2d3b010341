"""Stage 5 of dynamic bundle adjustment: sliding-window depth refinement with optical flow.

A small synthetic scene (16 frames, 128 x 224) with ground-truth cameras and K and DIS flow
("medium"). The input depth is the ground truth with a smooth per-frame scale error (10 %)
and a low-frequency multiplicative distortion (8 %), as left by a monocular prior. Measured
values are in docs/reconstruction.md ("Stage 5"); thresholds leave a margin.
"""

from __future__ import annotations

import numpy as np
import pytest

from dynamicverse.models.base import FlowCache
from dynamicverse.models.flow import DISFlow
from dynamicverse.reconstruction import flow_refine
from dynamicverse.reconstruction.config import FlowRefineConfig
from dynamicverse.reconstruction.state import ReconstructionState, Tracks
from dynamicverse.synthetic import make_scene
from recon_helpers import ground_truth_tracks, ground_truth_video

T, H, W = 16, 128, 224


class _Setup:
    def __init__(self, seed: int, motion: str):
        scene = make_scene(seed, T, H, W, 3, camera_motion=motion)
        self.rgb, self.depth, self.K, self.c2w, inst = ground_truth_video(scene)
        self.dyn = inst > 0
        rng = np.random.default_rng(seed)
        a = np.convolve(rng.standard_normal(T + 8), np.ones(5) / 5, "same")[4:-4]
        a = (a - a.mean()) / a.std()
        yy, xx = np.mgrid[0:H, 0:W] / max(H, W)
        low = np.stack([
            0.08 * np.sin(2 * np.pi * (xx * rng.uniform(0.5, 1) + yy * rng.uniform(0.5, 1)) + rng.uniform(0, 6))
            for _ in range(T)
        ])
        self.input = np.where(self.depth > 0, self.depth * np.exp(0.1 * a[:, None, None] + low), 0).astype(np.float32)
        self.flow = FlowCache(DISFlow("medium"), self.rgb, max_entries=None)

    def state(self) -> ReconstructionState:
        st = ReconstructionState(
            frames=self.rgb, depth_prior=self.input, K=self.K, tracks=Tracks(np.zeros((0, T, 2)), np.zeros((0, T), bool)),
            flow=self.flow, cam2world=self.c2w, dynamic_mask=self.dyn,
        )
        st.depth = self.input.copy()
        return st

    def absrel(self, d: np.ndarray, region: np.ndarray) -> float:
        ok = (self.depth > 0) & (d > 0) & region
        return float(np.mean(np.abs(d[ok] - self.depth[ok]) / self.depth[ok]))


@pytest.fixture(scope="module", params=[(1, "translation"), (0, "orbit")], ids=["translation", "orbit"])
def refined(request):
    s = _Setup(*request.param)
    st = s.state()
    # The stage alone on a prior with per-frame scale errors: lift the pipeline's guard against
    # wholesale rescaling, which this scenario needs (tested separately below).
    flow_refine.run(st, FlowRefineConfig(max_frame_correction=np.inf))
    return s, st


def test_reduces_static_absrel(refined):
    s, st = refined
    before, after = s.absrel(s.input, ~s.dyn), s.absrel(st.depth, ~s.dyn)
    # measured (regularization 30, the default): translation 0.092 -> 0.057, orbit 0.098 -> 0.043
    assert after < 0.7 * before, (before, after)
    assert st.timings["flow_refine"] > 0


def test_leaves_dynamic_pixels_unchanged(refined):
    s, st = refined
    assert np.array_equal(st.depth[s.dyn], s.input[s.dyn])
    assert np.all((st.depth > 0) == (s.input > 0))
    assert st.depth.dtype == np.float32 and st.depth.shape == (T, H, W)


def test_pure_rotation_keeps_depth():
    """Without parallax the flow says nothing about depth: the correction stays ~0."""
    s = _Setup(2, "rotation")
    st = s.state()
    flow_refine.run(st, FlowRefineConfig(max_iterations=10))
    ratio = st.depth[s.input > 0] / s.input[s.input > 0]
    assert np.abs(np.log(ratio)).max() < 0.2
    assert abs(s.absrel(st.depth, ~s.dyn) - s.absrel(s.input, ~s.dyn)) < 0.02


def test_guard_refuses_wholesale_rescaling():
    """With the default guard, frames whose correction would be a large rescale keep their input."""
    s = _Setup(1, "translation")
    st = s.state()
    flow_refine.run(st, FlowRefineConfig(max_frame_correction=0.01))
    refused = [w for w in st.warnings if "refused" in w]
    assert refused and "keep their input depth" in refused[0]
    unchanged = [t for t in range(T) if np.array_equal(st.depth[t], s.input[t])]
    assert len(unchanged) > 0


def test_helpers():
    A = flow_refine.interpolation_matrix(11, 3)
    assert np.allclose(A.sum(1), 1) and np.allclose(A[0], [1, 0, 0]) and np.allclose(A[5], [0, 1, 0]) and np.allclose(A[10], [0, 0, 1])
    assert flow_refine.pairs_of(4, 5) == [(0, 1), (0, 2), (1, 0), (1, 2), (1, 3), (2, 0), (2, 1), (2, 3), (3, 1), (3, 2)]
    K = np.array([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]])
    uv = np.array([[50.0, 40.0], [60.0, 40.0]])
    flow, z = flow_refine.induced_flow(uv, np.array([2.0, 4.0]), K, np.eye(3), np.array([0.2, 0, 0]))
    assert np.allclose(flow, [[10.0, 0], [5.0, 0]]) and np.allclose(z, [2, 4])


def test_hand_written_flow_jacobian_matches_autodiff():
    import torch

    from dynamicverse.geometry.lie import so3_exp
    from dynamicverse.reconstruction.solver import autodiff_linearization

    rng = np.random.default_rng(3)
    B = 40
    inputs = [torch.tensor(rng.normal(0, 0.1, (B, 1))) for _ in range(4)]
    w = rng.uniform(0, 1, (B, 4))
    R = so3_exp(torch.tensor(rng.normal(0, 0.05, (B, 3)))).reshape(B, 9)
    data = (torch.tensor(w / w.sum(1, keepdims=True)), torch.tensor(rng.uniform(0, 200, (B, 2))),
            torch.tensor(rng.uniform(2, 6, B)), R, torch.tensor(rng.normal(0, 0.1, (B, 3))),
            torch.tensor([[180.0, 185.0]] * B, dtype=torch.float64), torch.tensor([[112.0, 64.0]] * B, dtype=torch.float64),
            torch.tensor(rng.uniform(0, 200, (B, 2))))
    r_auto, j_auto = autodiff_linearization(flow_refine._flow_residual, (0, 1, 2, 3), inputs, data)
    r_hand, j_hand = flow_refine._flow_linearization(*inputs, *data)
    assert torch.allclose(r_auto, r_hand)
    for a, h in zip(j_auto, j_hand):
        assert a.shape == h.shape == (B, 2, 1) and torch.allclose(a, h, atol=1e-9)


def test_static_points_guard_the_refinement():
    """With the static points of a (perfect) static BA, point_disagreement measures each frame's
    distance from them, and the stage keeps no frame's correction that moves away from them
    while still refining the rest."""
    scene = make_scene(0, T, H, W, 3, camera_motion="orbit")
    s = _Setup(0, "orbit")
    tracks, obj = ground_truth_tracks(scene, step=8)
    static = np.flatnonzero(obj == 0)
    vv, uu = np.mgrid[4:H:8, 4:W:8]
    world = scene.frames.world.correspondences(0, 0)["points"][vv, uu].reshape(-1, 3)
    st = s.state()
    st.tracks, st.static_track_index = tracks, static
    st.static_points, st.static_energy = world[static], np.zeros(len(static))
    wrong = s.depth.copy()
    wrong[3] *= np.exp(0.1)
    truth, off = flow_refine.point_disagreement(st, s.depth, wrong)
    assert truth.max() < 0.01 and off[3] > 0.08 and np.delete(off, 3).max() < 0.01, (truth, off)
    # a point's own depth error (the same in every frame that sees it) does not count: each point
    # moved along its ray from the first camera by a random 5 % (mean absolute log 0.04)
    moved = st.static_points.copy()
    centre = st.cam2world[0, :3, 3]
    st.static_points = centre + (moved - centre) * np.exp(np.random.default_rng(0).normal(0, 0.05, len(moved)))[:, None]
    truth, off = flow_refine.point_disagreement(st, s.depth, wrong)
    assert truth.max() < 0.01 and off[3] > 0.08, (truth, off)  # measured 0.003, 0.093
    st.static_points = moved
    flow_refine.run(st, FlowRefineConfig(max_frame_correction=np.inf))
    before, after = flow_refine.point_disagreement(st, s.input, st.depth)
    assert np.all(after <= before)
    assert s.absrel(st.depth, ~s.dyn) < 0.8 * s.absrel(s.input, ~s.dyn)
