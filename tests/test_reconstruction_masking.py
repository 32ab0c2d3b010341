"""Stage 1 of dynamic bundle adjustment: epipolar / homography motion masks and track labels.

Small synthetic scenes (16 frames, 128 x 224) with DIS flow; ground truth from the renderer.
Measured values (default MaskingConfig, seed 1) are in docs/reconstruction.md, Stage 1; the
asserted thresholds leave a margin below them.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy import ndimage

from dynamicverse.models.base import FlowCache
from dynamicverse.models.flow import DISFlow
from dynamicverse.reconstruction import masking
from dynamicverse.reconstruction.config import MaskingConfig
from dynamicverse.reconstruction.state import DISCARDED, DYNAMIC, STATIC, ReconstructionState, Tracks
from dynamicverse.synthetic import OBJECT_CODE, make_scene

T, H, W = 16, 128, 224
SEED = 1


class _Video:
    def __init__(self, motion: str):
        self.scene = make_scene(SEED, T, H, W, 3, camera_motion=motion)
        frames = [self.scene.frames[i] for i in range(T)]
        self.world = self.scene.frames.world
        self.rgb = np.stack([f.rgb for f in frames])
        self.depth = np.stack([f.depth for f in frames])
        self.gt = np.stack([f.dynamic_mask for f in frames])
        self.K = frames[0].K
        self.cam2world = np.stack([f.cam2world for f in frames])

    def flow_provider(self) -> FlowCache:
        return FlowCache(DISFlow("medium"), self.rgb, max_entries=None)

    def true_F(self, i: int, j: int) -> np.ndarray:
        """F = K^-T [t]x R K^-1 of the relative pose camera i -> camera j (x_j^T F x_i = 0)."""
        M = np.linalg.inv(self.cam2world[j]) @ self.cam2world[i]
        R, t = M[:3, :3], M[:3, 3]
        tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
        Ki = np.linalg.inv(self.K)
        return Ki.T @ tx @ R @ Ki

    def gt_flow(self, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        """(H, W, 2) float64 exact flow i -> j and (H, W) bool static pixels landing in the image."""
        c = self.world.correspondences(i, j)
        vv, uu = np.mgrid[0:H, 0:W]
        flow = c["uv"] - np.stack([uu, vv], axis=-1)
        u2, v2 = c["uv"][..., 0], c["uv"][..., 1]
        ok = (c["surface"] < OBJECT_CODE) & (c["depth"] > 0) & (u2 >= 0) & (u2 <= W - 1) & (v2 >= 0) & (v2 <= H - 1)
        return flow, ok


_VIDEOS: dict[str, _Video] = {}


@pytest.fixture(scope="module")
def video():
    def get(motion: str) -> _Video:
        if motion not in _VIDEOS:
            _VIDEOS[motion] = _Video(motion)
        return _VIDEOS[motion]

    return get


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def _partial_semantic(gt: np.ndarray) -> np.ndarray:
    """A deliberately incomplete semantic mask: the ground truth of every other frame, eroded."""
    sem = np.zeros_like(gt)
    for t in range(0, len(gt), 2):
        sem[t] = ndimage.binary_erosion(gt[t], iterations=2)
    return sem


# --------------------------------------------------------------------------------------
# Sampson distance and the fundamental matrix
# --------------------------------------------------------------------------------------


def test_sampson_zero_for_exact_static_correspondences(video):
    v = video("orbit")
    F = v.true_F(0, 6)
    flow, ok = v.gt_flow(0, 6)
    assert ok.mean() > 0.5
    err = masking.sampson_error_map(F, flow)
    assert err.shape == (H, W) and err.dtype == np.float32
    assert float(err[ok].max()) < 1e-3
    # moving-object pixels violate the epipolar geometry of the camera
    moving = v.gt[0] & np.isfinite(err)
    assert float(np.median(err[moving])) > 0.3


def test_sampson_equals_geometric_distance_simple_case():
    # Sideways translation t = (1, 0, 0), K = I: epipolar lines are the rows, F = [t]x.
    F = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    flow = np.zeros((5, 7, 2), np.float32)
    flow[..., 0] = 3.0  # along the epipolar line: no error
    assert np.allclose(masking.sampson_error_map(F, flow), 0.0)
    for delta in (0.5, 1.0, 2.0, 4.0):
        flow[..., 1] = delta  # off the line by delta pixels
        err = masking.sampson_error_map(F, flow)
        # Sampson = the smallest joint move of both points onto corresponding rows: delta/2
        # each, sqrt(2 (delta/2)^2) = delta / sqrt(2) (exact here: the constraint is linear).
        assert np.allclose(err, delta / np.sqrt(2.0), atol=1e-6)


def test_sampson_grows_off_the_epipolar_line(video):
    v = video("translation")
    F = v.true_F(2, 10)
    flow, ok = v.gt_flow(2, 10)
    ys, xs = np.nonzero(ok)
    pick = np.linspace(0, len(ys) - 1, 50).astype(int)
    ys, xs = ys[pick], xs[pick]
    x1 = np.stack([xs, ys, np.ones_like(xs)], -1).astype(np.float64)
    l2 = x1 @ F.T  # epipolar lines in image 2
    n2 = l2[:, :2] / np.linalg.norm(l2[:, :2], axis=1, keepdims=True)
    previous = np.zeros(len(ys))
    for delta in (0.5, 1.0, 2.0, 4.0):
        moved = flow.copy()
        moved[ys, xs] += delta * n2
        err = masking.sampson_error_map(F, moved)[ys, xs].astype(np.float64)
        x2 = x1[:, :2] + moved[ys, xs]
        l1 = np.c_[x2, np.ones(len(ys))] @ F  # epipolar lines in image 1
        expected = delta * np.linalg.norm(l2[:, :2], axis=1) / np.sqrt(
            (l2[:, :2] ** 2).sum(1) + (l1[:, :2] ** 2).sum(1)
        )
        assert np.allclose(err, expected, rtol=1e-3, atol=1e-4)
        assert np.all(err > previous)
        # between delta / sqrt(2) (lines alike in both images) and delta (line in image 1 degenerate)
        assert np.all(err > 0.6 * delta) and np.all(err <= delta * (1 + 1e-5))
        previous = err


def test_fundamental_from_exact_flow(video):
    v = video("orbit")
    flow, ok = v.gt_flow(0, 6)
    F, ratio = masking.fundamental_from_flow(flow, exclude=~ok, sample_step=4, ransac_threshold_px=0.5, seed=0)
    assert F is not None and F.shape == (3, 3) and F.dtype == np.float64
    assert ratio > 0.95
    err = masking.sampson_error_map(F, flow)
    assert float(np.percentile(err[ok], 95)) < 0.05


def test_fundamental_degenerate_cases(video):
    for motion in ("static", "rotation"):
        v = video(motion)
        flow, ok = v.gt_flow(0, 8)
        F, _ = masking.fundamental_from_flow(flow, exclude=~ok, seed=0)
        assert F is None, motion
        fit = masking.fit_pair(flow, exclude=~ok, seed=0)
        assert fit.H is not None and "parallax" in fit.reason
    flow, _ = video("orbit").gt_flow(0, 6)
    F, ratio = masking.fundamental_from_flow(flow, exclude=np.ones((H, W), bool))
    assert F is None and ratio == 0.0


# --------------------------------------------------------------------------------------
# Motion masks with DIS flow
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("motion, min_iou, min_iou_sem", [("orbit", 0.42, 0.5), ("translation", 0.6, 0.68)])
def test_epipolar_mask_iou(video, motion, min_iou, min_iou_sem):
    v = video(motion)
    report: list[str] = []
    mask = masking.epipolar_masks(v.flow_provider(), T, MaskingConfig(), None, seed=0, report=report)
    assert mask.shape == (T, H, W) and mask.dtype == bool
    assert report == []  # these cameras translate: epipolar geometry everywhere
    sem = _partial_semantic(v.gt)
    mask_sem = masking.epipolar_masks(v.flow_provider(), T, MaskingConfig(), sem, seed=0)
    iou, iou_sem, iou_sem_only = _iou(mask, v.gt), _iou(mask_sem, v.gt), _iou(sem, v.gt)
    print(f"{motion}: IoU epipolar {iou:.3f}, with semantic {iou_sem:.3f} (semantic alone {iou_sem_only:.3f})")
    assert iou > min_iou
    assert iou_sem > min_iou_sem and iou_sem > iou_sem_only
    assert mask_sem[sem].all()  # the union covers the semantic mask


@pytest.mark.parametrize("motion, min_iou", [("static", 0.7), ("rotation", 0.6)])
def test_degenerate_camera_fallback(video, motion, min_iou):
    v = video(motion)
    report: list[str] = []
    mask = masking.epipolar_masks(v.flow_provider(), T, MaskingConfig(), None, seed=0, report=report)
    assert len(report) >= 1 and "homography-residual fallback" in report[0]
    iou = _iou(mask, v.gt)
    sem = _partial_semantic(v.gt)
    mask_sem = masking.epipolar_masks(v.flow_provider(), T, MaskingConfig(), sem, seed=0)
    print(f"{motion}: fallback IoU {iou:.3f}, with semantic {_iou(mask_sem, v.gt):.3f}")
    assert iou > min_iou
    assert mask_sem[sem].all() and _iou(mask_sem, v.gt) > _iou(sem, v.gt)


def test_semantic_only_and_union_flags(video):
    v = video("translation")
    sem = _partial_semantic(v.gt)
    only = masking.epipolar_masks(v.flow_provider(), T, MaskingConfig(use_epipolar=False), sem)
    assert np.array_equal(only, sem)
    no_sem = masking.epipolar_masks(v.flow_provider(), T, MaskingConfig(use_semantic=False), sem)
    assert not no_sem[sem].all()  # the semantic pixels are not forced in


def test_determinism(video):
    v = video("orbit")
    a = masking.epipolar_masks(v.flow_provider(), T, MaskingConfig(), None, seed=3)
    b = masking.epipolar_masks(v.flow_provider(), T, MaskingConfig(), None, seed=3)
    assert np.array_equal(a, b)


# --------------------------------------------------------------------------------------
# Track labels
# --------------------------------------------------------------------------------------


def _gt_tracks(v: _Video, step: int = 6) -> tuple[Tracks, np.ndarray]:
    """Tracks from exact correspondences of grid pixels of frame 0; visible where in the image
    and unoccluded (predicted depth within 2 % of the rendered depth). Returns the tracks and
    (N,) bool ground truth "on a moving object"."""
    vv, uu = np.mgrid[step // 2 : H : step, step // 2 : W : step]
    vv, uu = vv.ravel(), uu.ravel()
    N = len(vv)
    uv = np.zeros((N, T, 2), np.float32)
    vis = np.zeros((N, T), bool)
    on_object = None
    for j in range(T):
        c = v.world.correspondences(0, j)
        if on_object is None:
            on_object = c["surface"][vv, uu] >= OBJECT_CODE
        p = c["uv"][vv, uu]
        z = c["depth"][vv, uu]
        ui, vi = np.rint(p[:, 0]).astype(int), np.rint(p[:, 1]).astype(int)
        inside = (z > 0) & (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
        zr = np.where(inside, v.depth[j, np.clip(vi, 0, H - 1), np.clip(ui, 0, W - 1)], 0)
        vis[:, j] = inside & (np.abs(zr - z) < 0.02 * np.maximum(z, 1e-6))
        uv[:, j] = np.where(inside[:, None], p, 0)
    return Tracks(uv, vis), on_object


def test_label_tracks_ground_truth_mask(video):
    v = video("orbit")
    tracks, on_object = _gt_tracks(v)
    config = MaskingConfig(boundary_px=3)
    labels = masking.label_tracks(tracks, v.gt, config)
    assert labels.shape == (len(tracks),) and labels.dtype == np.int8
    kept = labels != DISCARDED
    # with the exact mask, every kept track is right
    assert np.all(labels[kept & on_object] == DYNAMIC)
    assert np.all(labels[kept & ~on_object] == STATIC)
    # reference distance to the boundary (scipy EDT): tracks far from it in all visible frames are kept
    dist = np.stack([np.where(m, ndimage.distance_transform_edt(m), ndimage.distance_transform_edt(~m)) for m in v.gt])
    ui = np.clip(np.rint(tracks.uv[..., 0]).astype(int), 0, W - 1)
    vi = np.clip(np.rint(tracks.uv[..., 1]).astype(int), 0, H - 1)
    d = np.where(tracks.visible, dist[np.arange(T)[None, :], vi, ui], np.inf).min(axis=1)
    assert np.all(labels[d > config.boundary_px + 1e-6] != DISCARDED)
    assert np.all(labels[(d <= config.boundary_px) & (tracks.visible.any(1))] == DISCARDED)
    print(f"GT mask: {kept.mean():.3f} of tracks kept, {(labels == DYNAMIC).sum()} dynamic")
    assert kept.mean() > 0.7 and (labels == DYNAMIC).sum() >= 10


def test_label_tracks_rules():
    mask = np.zeros((4, 40, 40), bool)
    mask[:, 10:30, 10:30] = True
    uv = np.array(
        [
            [[2, 2]] * 4,  # far outside: static
            [[20, 20]] * 4,  # deep inside: dynamic
            [[11, 20]] * 4,  # 2 px inside the edge: discarded
            [[20, 20], [20, 20], [20, 20], [2, 2]],  # inside 3/4: dynamic
            [[20, 20], [2, 2], [2, 2], [2, 2]],  # inside 1/4: ambiguous
            [[2, 2]] * 4,  # never visible
        ],
        np.float32,
    )
    vis = np.ones(uv.shape[:2], bool)
    vis[5] = False
    labels = masking.label_tracks(Tracks(uv, vis), mask, MaskingConfig(boundary_px=3, dynamic_fraction=0.5))
    assert labels.tolist() == [STATIC, DYNAMIC, DISCARDED, DYNAMIC, DISCARDED, DISCARDED]


# --------------------------------------------------------------------------------------
# Stage entry point
# --------------------------------------------------------------------------------------


def _state(v: _Video, tracks: Tracks, semantic=None) -> ReconstructionState:
    return ReconstructionState(
        frames=v.rgb, depth_prior=v.depth, K=v.K.copy(), tracks=tracks, flow=v.flow_provider(), semantic_mask=semantic
    )


def test_run_fills_state_and_labels_tracks(video):
    v = video("translation")
    tracks, on_object = _gt_tracks(v)
    state = _state(v, tracks, _partial_semantic(v.gt))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no degraded frames for a translating camera
        masking.run(state, MaskingConfig(), seed=0)
    assert state.dynamic_mask.shape == (T, H, W) and state.dynamic_mask.dtype == bool
    assert state.track_labels.shape == (len(tracks),) and state.track_labels.dtype == np.int8
    assert state.timings["masking"] > 0 and state.warnings == []
    labels = state.track_labels
    kept = labels != DISCARDED
    correct = (labels == DYNAMIC) == on_object
    acc = float(correct[kept].mean())
    static_kept = float((labels[~on_object] == STATIC).mean())
    dyn_kept = float((labels[on_object] == DYNAMIC).mean())
    print(f"estimated mask: accuracy {acc:.3f} on {kept.mean():.3f} kept; static kept {static_kept:.3f}, dynamic found {dyn_kept:.3f}")
    assert acc > 0.97 and static_kept > 0.8 and dyn_kept > 0.3


def test_run_warns_on_static_camera(video):
    v = video("static")
    tracks, _ = _gt_tracks(v, step=16)
    state = _state(v, tracks)
    with pytest.warns(RuntimeWarning, match="homography-residual fallback"):
        masking.run(state, MaskingConfig(), seed=0)
    assert state.warnings and "without epipolar geometry" in state.warnings[0]
    assert _iou(state.dynamic_mask, v.gt) > 0.7
