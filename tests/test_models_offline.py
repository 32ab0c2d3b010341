"""Offline model backends (dynamicverse.models): DIS flow, Lucas-Kanade tracks, FlowCache, depth.

Accuracy is measured against the exact correspondences of synthetic scenes
(``scene.frames.world.correspondences``), 20 frames at 128x224 with an orbiting camera and two
moving objects: ``scene`` (seed 0, normal objects) and ``busy`` (seed 3, objects at 1.5x size,
a third of the pixels moving, for occlusions). Measured values are noted at each assertion.
"""

from __future__ import annotations

import numpy as np
import pytest

from dynamicverse.errors import SchemaError
from dynamicverse.models import (
    ConstantDepth,
    DepthModel,
    DepthPrediction,
    DISFlow,
    FlowCache,
    FlowModel,
    GivenDepth,
    LucasKanadeTracker,
    PointTracker,
    corrupt_depth_prior,
    get_depth_model,
    get_flow_model,
    get_tracker,
)
from dynamicverse.models.tracker import auto_window
from dynamicverse.reconstruction.state import Tracks
from dynamicverse.synthetic import OBJECT_CODE, make_scene

T, H, W = 20, 128, 224


def _scene(seed, object_scale):
    s = make_scene(seed, T, H, W, 2, camera_motion="orbit", object_scale=object_scale)
    frames = [s.frames[i] for i in range(T)]
    return s.frames.world, frames, np.stack([f.rgb for f in frames])


@pytest.fixture(scope="module")
def scene():
    return _scene(0, 1.0)


@pytest.fixture(scope="module")
def busy():
    return _scene(3, 1.5)


@pytest.fixture(scope="module")
def lk_tracks(scene):
    _, _, rgb = scene
    return LucasKanadeTracker().track_with_seeds(rgb)


@pytest.fixture(scope="module")
def lk_busy(busy):
    _, _, rgb = busy
    return LucasKanadeTracker().track_with_seeds(rgb)


def _visible_gt(world, frames, i, j):
    """GT flow i -> j and the mask of static pixels whose point is visible in frame j."""
    c = world.correspondences(i, j)
    uv = c["uv"]
    gt = uv - np.stack(np.meshgrid(np.arange(W), np.arange(H)), -1)
    inside = (uv[..., 0] >= 0) & (uv[..., 0] <= W - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= H - 1) & (c["depth"] > 0)
    ui = np.clip(np.round(uv[..., 0]).astype(int), 0, W - 1)
    vi = np.clip(np.round(uv[..., 1]).astype(int), 0, H - 1)
    unoccluded = np.abs(frames[j].depth[vi, ui] - c["depth"]) < 0.02 * np.abs(c["depth"])
    ok = (c["surface"] < OBJECT_CODE) & inside & unoccluded & ~frames[j].dynamic_mask[vi, ui]
    return gt, ok


# ---- DIS flow ---------------------------------------------------------------------------


@pytest.mark.parametrize("which", ["scene", "busy"])
@pytest.mark.parametrize("gap", [1, 3])
def test_dis_flow_end_point_error_on_static_pixels(request, which, gap):
    # measured (medium preset) on "busy": gap 1 median 0.14 px, mean 0.30, p90 0.8-0.9;
    # gap 3 median 0.21-0.28, mean 0.70, p90 1.8 (errors concentrate next to the large moving
    # objects). On seeds 0-2 x orbit/rotation/translation at 96x160 with normal-size objects:
    # gap 1 median 0.05-0.10, mean 0.06-0.13; gap 3 median 0.08-0.15, mean 0.11-0.22.
    # On "scene": gap 1 median 0.07-0.09, mean 0.11-0.16; gap 3 median 0.13, mean 0.23.
    limits = {("scene", 1): (0.15, 0.3), ("scene", 3): (0.25, 0.4), ("busy", 1): (0.25, 0.5), ("busy", 3): (0.45, 1.0)}
    med_max, mean_max = limits[which, gap]
    world, frames, rgb = request.getfixturevalue(which)
    model = DISFlow()
    for i in (2, 9):
        flow = model.flow(rgb[i], rgb[i + gap])
        assert flow.shape == (H, W, 2) and flow.dtype == np.float32
        gt, ok = _visible_gt(world, frames, i, i + gap)
        assert ok.mean() > 0.3
        epe = np.linalg.norm(flow - gt, axis=-1)[ok]
        assert np.median(epe) < med_max, np.median(epe)
        assert epe.mean() < mean_max, epe.mean()


def test_dis_flow_checks_input_and_presets(scene):
    _, _, rgb = scene
    with pytest.raises(ValueError, match="preset"):
        DISFlow("slow")
    with pytest.raises(SchemaError):
        DISFlow().flow(rgb[0], rgb[1][:10])
    with pytest.raises(SchemaError):
        DISFlow().flow(rgb[0].astype(np.float32), rgb[1])
    fast = DISFlow("fast").flow(rgb[0], rgb[1])
    np.testing.assert_array_equal(fast, DISFlow("fast").flow(rgb[0], rgb[1]))
    assert isinstance(DISFlow(), FlowModel)


# ---- FlowCache --------------------------------------------------------------------------


class _CountingFlow:
    def __init__(self):
        self.calls = []

    def flow(self, a, b):
        self.calls.append((int(a[0, 0, 0]), int(b[0, 0, 0])))
        return np.full(a.shape[:2] + (2,), float(b[0, 0, 0]) - float(a[0, 0, 0]), np.float32)


def test_flow_cache_caches_and_evicts_lru():
    frames = np.stack([np.full((4, 5, 3), t, np.uint8) for t in range(6)])
    model = _CountingFlow()
    cache = FlowCache(model, frames, max_entries=2)
    f01 = cache(0, 1)
    assert f01.shape == (4, 5, 2) and f01.dtype == np.float32 and np.all(f01 == 1)
    assert cache(0, 1) is f01 and model.calls == [(0, 1)] and (cache.hits, cache.misses) == (1, 1)
    assert not f01.flags.writeable
    cache(3, 1)  # cache: (0,1), (3,1)
    cache(0, 1)  # touch (0,1): (3,1) is now least recently used
    cache(2, 5)  # evicts (3,1)
    assert len(cache) == 2 and (0, 1) in cache and (2, 5) in cache and (3, 1) not in cache
    np.testing.assert_array_equal(cache(3, 1), -2)
    assert model.calls == [(0, 1), (3, 1), (2, 5), (3, 1)]
    assert np.all(cache(4, 4) == 0) and len(model.calls) == 4  # identity pair: zero flow, no model call
    with pytest.raises(IndexError):
        cache(0, 6)
    with pytest.raises(ValueError):
        FlowCache(model, frames, max_entries=0)
    unbounded = FlowCache(model, frames, max_entries=None)
    for t in range(5):
        unbounded(t, t + 1)
    assert len(unbounded) == 5


def test_flow_cache_with_dis(scene):
    _, _, rgb = scene
    cache = FlowCache(DISFlow(), rgb)
    np.testing.assert_array_equal(cache(0, 3), DISFlow().flow(rgb[0], rgb[3]))


# ---- Lucas-Kanade tracker ---------------------------------------------------------------


def _errors(world, frames, tracks: Tracks, seed_of):
    """Per visible non-seed observation: (error px, seed on background, GT occluded or off-screen, lands on object)."""
    rows = []
    for s in np.unique(seed_of):
        sel = np.nonzero(seed_of == s)[0]
        u0 = np.round(tracks.uv[sel, s]).astype(int)
        for t in range(T):
            if t == s:
                continue
            c = world.correspondences(int(s), t)
            gt, gd = c["uv"][u0[:, 1], u0[:, 0]], c["depth"][u0[:, 1], u0[:, 0]]
            bg = c["surface"][u0[:, 1], u0[:, 0]] < OBJECT_CODE
            g = np.clip(np.round(gt).astype(int), 0, [W - 1, H - 1])
            inb = (gt[:, 0] >= -0.5) & (gt[:, 0] <= W - 0.5) & (gt[:, 1] >= -0.5) & (gt[:, 1] <= H - 0.5)
            hidden = ~inb | (frames[t].depth[g[:, 1], g[:, 0]] < 0.9 * gd)
            p = np.round(tracks.uv[sel, t]).astype(int)
            on_obj = frames[t].dynamic_mask[np.clip(p[:, 1], 0, H - 1), np.clip(p[:, 0], 0, W - 1)]
            err = np.linalg.norm(tracks.uv[sel, t] - gt, axis=1)
            vis = tracks.visible[sel, t]
            rows.append(np.stack([err[vis], bg[vis], hidden[vis], on_obj[vis], np.full(vis.sum(), abs(t - s))], 1))
    return np.concatenate(rows)


def test_lk_tracks_are_accurate(scene, lk_tracks):
    world, frames, _ = scene
    tracks, seed_of = lk_tracks
    assert isinstance(tracks, Tracks) and tracks.uv.dtype == np.float32 and tracks.uv.shape[1] == T
    assert len(tracks) > 300 and tracks.visible.sum() > 3000
    r = _errors(world, frames, tracks, seed_of)
    # measured (the automatic 17-px window at this size): median 0.26 px over all visible
    # observations (static and moving, 1-19 frames from the seed; p90 1.1), 0.15 px one frame
    # from the seed, 0.23 px on visible static points (on "busy": 0.45, 0.21, 0.38; with the
    # earlier fixed 21-px window 0.27, 0.14, 0.25 and 0.48, 0.20, 0.40).
    assert np.median(r[:, 0]) < 0.4, np.median(r[:, 0])
    assert np.median(r[r[:, 4] == 1, 0]) < 0.2
    static = (r[:, 1] == 1) & (r[:, 2] == 0)
    assert np.median(r[static, 0]) < 0.35
    # seeds are exact integer pixels and visible at their seed frame
    for s in np.unique(seed_of):
        sel = seed_of == s
        assert tracks.visible[sel, s].all()
        np.testing.assert_array_equal(tracks.uv[sel, s], np.round(tracks.uv[sel, s]))
    # every visible observation is inside the image
    uv = tracks.uv[tracks.visible]
    assert uv.min() >= 0 and uv[:, 0].max() <= W - 1 and uv[:, 1].max() <= H - 1


def test_lk_tracks_run_both_ways_from_seeds(lk_tracks):
    tracks, seed_of = lk_tracks
    assert set(np.unique(seed_of)) == {0, 10}
    late = seed_of == 10
    assert tracks.visible[late, :10].any(axis=1).mean() > 0.5  # observed before the seed frame
    assert tracks.visible[late, 11:].any(axis=1).mean() > 0.5
    assert tracks.visible[late, 0].sum() > 0.1 * late.sum()  # some reach all the way back
    assert tracks.visible[seed_of == 0, 19].sum() > 0.1 * (seed_of == 0).sum()


def test_lk_drops_occluded_and_offscreen_points(busy, lk_busy):
    world, frames, rgb = busy
    tracks, seed_of = lk_busy
    r = _errors(world, frames, tracks, seed_of)
    bg = r[:, 1] == 1
    # measured: 4.7% of visible background observations are occluded or off-screen in truth,
    # 1.1% land on a moving object's pixels; without the checks (huge fb threshold, no
    # appearance check) 19% and 4.3% (on "scene": 1.1% / 0.5%; with the earlier fixed 21-px
    # window 4.4% / 0.8% against 18% / 4.1%).
    assert r[bg, 2].mean() < 0.08
    assert r[bg, 3].mean() < 0.02
    loose, loose_seed = LucasKanadeTracker(fb_threshold_px=1e6, ncc_threshold=None).track_with_seeds(rgb)
    rl = _errors(world, frames, loose, loose_seed)
    assert rl[rl[:, 1] == 1, 2].mean() > 2 * r[bg, 2].mean()
    assert rl[rl[:, 1] == 1, 3].mean() > 2 * r[bg, 3].mean()
    assert loose.visible.sum() > tracks.visible.sum()
    # a tighter forward-backward threshold keeps fewer observations
    tight = LucasKanadeTracker(fb_threshold_px=0.05).track(rgb)
    assert tight.visible.sum() < tracks.visible.sum()


def test_lk_deterministic_options_and_validation(scene, lk_tracks):
    _, _, rgb = scene
    again = LucasKanadeTracker().track(rgb)
    np.testing.assert_array_equal(again.uv, lk_tracks[0].uv)
    np.testing.assert_array_equal(again.visible, lk_tracks[0].visible)
    assert isinstance(LucasKanadeTracker(), PointTracker)
    capped, seed_of = LucasKanadeTracker(max_tracks=100).track_with_seeds(rgb)
    assert len(capped) <= 100 and set(np.unique(seed_of)) == {0, 10}
    sparse = LucasKanadeTracker(grid_step=20, seed_every=5).track_with_seeds(rgb[:12])
    assert set(np.unique(sparse[1])) == {0, 5, 10} and len(sparse[0]) < len(lk_tracks[0])
    gf = LucasKanadeTracker(good_features=True).track(rgb[:6])
    assert len(gf) > 50 and gf.visible[:, 5].any()
    flat = np.full((3, 32, 48, 3), 128, np.uint8)
    assert len(LucasKanadeTracker().track(flat)) == 0  # no texture: no seeds
    one = LucasKanadeTracker().track(rgb[:1])
    assert one.uv.shape[1] == 1 and one.visible.all()
    for bad in (dict(grid_step=0), dict(window=2), dict(fb_threshold_px=0), dict(max_tracks=0)):
        with pytest.raises(ValueError):
            LucasKanadeTracker(**bad)
    with pytest.raises(SchemaError):
        LucasKanadeTracker().track(rgb.astype(np.float32))


def test_lk_window_follows_the_image_size_unless_set():
    # 2/15 of the shorter side, odd, within [7, 21]: the 436 x 1024 benchmark keeps the old fixed 21
    sizes = ((32, 48), (64, 64), (96, 160), (128, 224), (146, 320), (147, 320), (436, 1024), (1024, 436))
    assert [auto_window(h, w) for h, w in sizes] == [7, 9, 13, 17, 19, 21, 21, 21]
    auto, fixed = LucasKanadeTracker(), LucasKanadeTracker(window=21)
    assert auto.window is None and auto.window_for(96, 160) == 13 and fixed.window_for(96, 160) == 21
    assert get_tracker("lucas_kanade", window=13).window_for(436, 1024) == 13  # the pipeline's tracker_options
    s = make_scene(0, 30, 96, 160, 1, camera_motion="orbit", nonrigid=False)
    frames = [s.frames[i] for i in range(30)]
    rgb = np.stack([f.rgb for f in frames])
    small = auto.track_with_seeds(rgb)
    np.testing.assert_array_equal(small[0].uv, LucasKanadeTracker(window=13).track(rgb).uv)
    # static points 15+ frames from their seed: median error 0.40 px with the 13-px window,
    # 0.54 px with 21 px (seed 1: 0.53 / 0.66); the 21-px window also biases the focal length
    # of the reconstruction (docs/reconstruction.md, "Structured depth priors")
    errors = []
    for tracks, seed_of in (small, fixed.track_with_seeds(rgb)):
        far = []
        for seed in np.unique(seed_of):
            sel = np.nonzero(seed_of == seed)[0]
            u0 = np.round(tracks.uv[sel, seed]).astype(int)
            for t in range(30):
                if abs(t - seed) >= 15:
                    c = s.frames.world.correspondences(int(seed), t)
                    vis = tracks.visible[sel, t] & (c["surface"][u0[:, 1], u0[:, 0]] < OBJECT_CODE)
                    far.append(np.linalg.norm(tracks.uv[sel, t] - c["uv"][u0[:, 1], u0[:, 0]], axis=1)[vis])
        errors.append(np.median(np.concatenate(far)))
    assert errors[0] < 0.85 * errors[1], errors


# ---- depth ------------------------------------------------------------------------------


def test_given_and_constant_depth(scene):
    _, frames, rgb = scene
    depth = np.stack([f.depth for f in frames])
    K = frames[0].K
    pred = GivenDepth(depth, K).predict(rgb)
    assert isinstance(pred, DepthPrediction) and pred.source == "ground_truth"
    np.testing.assert_array_equal(pred.depth, depth)
    np.testing.assert_array_equal(pred.K, K)
    assert pred.depth.dtype == np.float32 and pred.K.dtype == np.float64 and pred.confidence is None
    assert GivenDepth(depth, source="sensor").predict(rgb).K is None
    with pytest.raises(SchemaError):
        GivenDepth(depth).predict(rgb[:5])
    with pytest.raises(SchemaError):
        GivenDepth(-depth - 1)
    c = ConstantDepth(2.5).predict(rgb)
    assert c.depth.shape == (T, H, W) and np.all(c.depth == 2.5) and c.K is None and c.source.startswith("constant")
    with pytest.raises(ValueError):
        ConstantDepth(0.0)
    assert isinstance(ConstantDepth(), DepthModel) and isinstance(GivenDepth(depth), DepthModel)


def test_corrupt_depth_prior_statistics():
    rng = np.random.default_rng(0)
    Tn, Hn, Wn = 40, 48, 64
    depth = rng.uniform(1.0, 5.0, (Tn, Hn, Wn)).astype(np.float32)
    K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])
    out, K2 = corrupt_depth_prior(depth, K, seed=7, scale_drift=0.1, noise=0.05, focal_error=0.2)
    out2, K3 = corrupt_depth_prior(depth, K, seed=7, scale_drift=0.1, noise=0.05, focal_error=0.2)
    np.testing.assert_array_equal(out, out2)
    np.testing.assert_array_equal(K2, K3)
    assert not np.array_equal(out, corrupt_depth_prior(depth, K, seed=8)[0])
    assert out.dtype == np.float32 and out.shape == depth.shape and K2.dtype == np.float64
    log_ratio = np.log(out.astype(np.float64) / depth)
    scale = log_ratio.mean(axis=(1, 2))  # per-frame log scale
    assert abs(scale.mean()) < 1e-4 and abs(scale.std() - 0.1) < 1e-4
    assert np.corrcoef(scale[:-1], scale[1:])[0, 1] > 0.8  # smooth drift
    resid = log_ratio - scale[:, None, None]
    np.testing.assert_allclose(resid.std(axis=(1, 2)), 0.05, atol=1e-4)
    assert np.corrcoef(resid[:, :, :-1].ravel(), resid[:, :, 1:].ravel())[0, 1] > 0.8  # spatially correlated
    assert np.isclose(abs(K2[0, 0] / K[0, 0] - 1), 0.2) and K2[0, 0] / K[0, 0] == K2[1, 1] / K[1, 1]
    np.testing.assert_array_equal(K2[:2, 2], K[:2, 2])
    signs = {np.sign(corrupt_depth_prior(depth[:2], K, seed=s)[1][0, 0] - 100) for s in range(8)}
    assert signs == {-1.0, 1.0}
    holes = depth.copy()
    holes[:, :5] = 0
    assert np.all(corrupt_depth_prior(holes, K, seed=1)[0][:, :5] == 0)
    clean, Kc = corrupt_depth_prior(depth, K, seed=1, scale_drift=0, noise=0, focal_error=0)
    np.testing.assert_allclose(clean, depth, rtol=1e-6)
    np.testing.assert_array_equal(Kc, K)
    single, _ = corrupt_depth_prior(depth[0], K, seed=1)
    assert single.shape == (Hn, Wn)


# ---- registry ---------------------------------------------------------------------------


def test_registry():
    assert isinstance(get_flow_model("dis"), DISFlow)
    assert get_flow_model("dis", preset="fast").preset == "fast"
    assert isinstance(get_tracker("lucas_kanade", grid_step=5), LucasKanadeTracker)
    assert isinstance(get_depth_model("constant"), ConstantDepth)
    assert isinstance(get_depth_model("given", depth=np.ones((2, 4, 4))), GivenDepth)
    for fn in (get_flow_model, get_tracker, get_depth_model):
        with pytest.raises(ValueError, match="unknown"):
            fn("nope")
