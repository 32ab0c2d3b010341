"""Stage 4: non-rigid bundle adjustment of the dynamic tracks, then dense depth (paper eq. 4,
appendix A.2 "Non-Rigid BA term" and "Dynamic Motion Prior").

Cameras and intrinsics are frozen (the paper freezes them: wrong motion evidence harms them).
Every DYNAMIC track k is a *control point* with one free world point ``X_{k,t}`` per frame t
where it is visible; the solver variable ``"point"`` has one row per such observation. The
energy is

* ``C_NR``: reprojection ``pi_K(X_{k,t}, xi_t) - Z_{k,t}`` (pixels, robust loss);
* ``C_arap``: for neighbour pairs (k, m) (kNN in 3D, :func:`arap_edges`) and consecutive frames
  t, t+1 where all four points exist, ``w_arap 2 (d_t - d_{t+1}) / (d_t + d_{t+1})`` with
  ``d_t = |X_{k,t} - X_{m,t}|``: the paper's distance change, divided by the mean distance so
  that it is scale-invariant (see ``_make_arap``);
* ``C_smooth``: ``w_smooth (X_{k,t} - X_{k,t+1}) / zbar`` for consecutive visible frames, with
  ``zbar`` the mean camera depth of the two points (scale-invariant likewise);
* a log-depth anchor ``w_d (log z_cam(X_{k,t}) - log d_{k,t})`` -- an ADDITION to the paper:
  reprojection fixes each point only up to its depth along the viewing ray and the motion
  priors are relative, so without it the solve can slide (or shrink) the object along the rays.
  ``d_{k,t}`` is the depth prior at the track pixel, multiplied (``anchor_static_scale``) by the
  frame's median scale of the static points ``z / d_prior`` -- a second addition, as monocular
  priors mostly err by a per-frame scale that the static BA has already measured.

Points start at the observation lifted with that (corrected) depth. Control points are then
scored by an energy (mean reprojection error in pixels + the mean absolute weighted prior
residuals they take part in) and the highest are filtered. Finally the dense depth is the prior
times a per-pixel scale map interpolated from the control points (inside the dynamic mask) and
the static points (outside), see :func:`dense_depth`.
"""

from __future__ import annotations

import time

import cv2
import numpy as np
import torch
from scipy.ndimage import gaussian_filter
from scipy.spatial import cKDTree

from dynamicverse.reconstruction import scale_field
from dynamicverse.reconstruction.cameras import world2cam_of
from dynamicverse.reconstruction.config import NonRigidConfig
from dynamicverse.reconstruction.solver import Problem, solve
from dynamicverse.reconstruction.state import DYNAMIC, ReconstructionState
from dynamicverse.reconstruction.tracks_util import sample_nearest, select_tracks

__all__ = ["run", "arap_edges", "static_scales", "dense_depth", "scale_map"]


# -- residuals of ONE element (see dynamicverse.reconstruction.solver) -----------------------


def _cam(point, R, t):
    """World point (3,) -> camera frame, with world-to-camera R (9,) row-major and t (3,)."""
    return R.reshape(3, 3) @ point + t


def _reprojection(point, R, t, f, c, uv):
    """Pixel of X_{k,t} minus the track pixel (2,), pixels."""
    p = _cam(point, R, t)
    return f * p[:2] / p[2] + c - uv


def _make_anchor(weight: float):
    def fn(point, R, t, log_d):
        z = R[6:9] @ point + t[2]
        return weight * (torch.log(z.clamp_min(1e-6)) - log_d).reshape(1)

    return fn


def _make_smooth(weight: float):
    """``w (X_{k,t} - X_{k,t+1}) / zbar`` (3,): displacement relative to the mean camera depth
    ``zbar`` of the two points (scale-invariant, see :func:`_make_arap`)."""

    def fn(a, b, Ra, ta, Rb, tb):
        zbar = 0.5 * ((Ra[6:9] @ a + ta[2]) + (Rb[6:9] @ b + tb[2]))
        return weight * (a - b) / zbar.clamp_min(1e-6)

    return fn


def _dist(a, b):
    return torch.sqrt(torch.sum((a - b) ** 2) + 1e-12)


def _make_arap(weight: float):
    """``w 2 (|X_k,t - X_m,t| - |X_k,t+1 - X_m,t+1|) / (|X_k,t - X_m,t| + |X_k,t+1 - X_m,t+1|)`` (1,).

    The paper's metric distance change divided by the mean distance: the same for a structure
    and its copy scaled about the cameras, so the prior does not reward shrinking the dynamic
    structure toward the cameras (metric ARAP and smoothness do: all their residuals scale with
    depth, and the anchor alone holds it; measured 7 % too close on rigid objects)."""

    def fn(a, b, c, d):
        d1, d2 = _dist(a, b), _dist(c, d)
        return weight * (2 * (d1 - d2) / (d1 + d2)).reshape(1)

    return fn


# -- helpers ---------------------------------------------------------------------------------


def _project(points: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points (n, 3) in a camera (world-to-camera R (3,3), t (3,)) -> (uv (n, 2) px, z (n,) m)."""
    p = points @ R.T + t
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([K[0, 0] * p[:, 0] / z + K[0, 2], K[1, 1] * p[:, 1] / z + K[1, 2]], axis=1)
    return uv, z


def triangulation_depth_error(state: ReconstructionState) -> np.ndarray:
    """Expected relative depth error (M,) of each static point from its triangulation.

    ``energy / (f * theta)``: the point's mean reprojection error in pixels over the focal
    length times its parallax angle ``theta`` (radians; twice the largest angle between a
    viewing ray and the mean ray over the frames where its track is visible). A point seen
    only by a rotating or static camera has ``theta ~ 0`` and an unbounded error.
    """
    pts = np.asarray(state.static_points, np.float64)
    vis = state.tracks.visible[np.asarray(state.static_track_index)]
    centres = state.cam2world[:, :3, 3]
    rays = pts[:, None, :] - centres[None]  # (M, T, 3)
    rays /= np.linalg.norm(rays, axis=2, keepdims=True)
    mean = np.where(vis[..., None], rays, 0).sum(1)
    mean /= np.maximum(np.linalg.norm(mean, axis=1, keepdims=True), 1e-12)
    cos = np.clip(np.einsum("mtk,mk->mt", rays, mean), -1, 1)
    theta = 2 * np.where(vis, np.arccos(cos), 0).max(axis=1)
    energy = np.maximum(np.asarray(state.static_energy, np.float64), 0.1)
    with np.errstate(divide="ignore"):
        return energy / (state.K[0, 0] * theta)


def static_scales(state: ReconstructionState, max_depth_error: float = np.inf, *,
                  soft_depth_error: float | None = None) -> list[tuple[np.ndarray, ...]]:
    """Scale samples of the static points per frame.

    Each static point (``state.static_points``, world, metres) is projected into every frame t
    with the frozen cameras; it counts in frame t where its track is visible there (occlusion
    safe; every frame if ``static_track_index`` is None), it lands inside the image in front of
    the camera, outside the dynamic mask and on a valid prior pixel. Points whose
    :func:`triangulation_depth_error` exceeds ``max_depth_error`` are left out: their depth says
    less than the prior's.

    With ``soft_depth_error`` every point counts, with a weight ``1 / (1 + (e / soft_depth_error)^2)``
    of its triangulation depth error ``e`` (1 where that is unknown); the weight and the
    point's index into ``static_points`` are then returned too.

    Returns:
        per frame t, ``(uv (n_t, 2) pixels, log(z / d_prior) (n_t,))`` [``+ (weight (n_t,), point (n_t,))``].
    """
    T, H, W = state.depth_prior.shape
    soft = soft_depth_error is not None
    out = [(np.zeros((0, 2)), np.zeros(0)) + ((np.zeros(0), np.zeros(0, np.int64)) if soft else ()) for _ in range(T)]
    if state.static_points is None or len(state.static_points) == 0 or state.cam2world is None:
        return out
    pts = np.asarray(state.static_points, np.float64)
    weight, index = np.ones(len(pts)), np.arange(len(pts))
    R, tw = world2cam_of(state.cam2world)
    vis = None
    if state.static_track_index is not None and len(state.static_track_index) == len(pts):
        vis = state.tracks.visible[np.asarray(state.static_track_index)]
        if state.static_energy is not None and (soft or np.isfinite(max_depth_error)):
            error = triangulation_depth_error(state)
            if soft:
                weight = 1 / (1 + (error / soft_depth_error) ** 2)
            else:
                sure = error <= max_depth_error
                pts, vis, weight, index = pts[sure], vis[sure], weight[sure], index[sure]
    for t in range(T):
        uv, z = _project(pts, R[t], tw[t], state.K)
        ok = np.isfinite(uv).all(1) & (z > 0)
        ok &= (uv[:, 0] > -0.5) & (uv[:, 0] < W - 0.5) & (uv[:, 1] > -0.5) & (uv[:, 1] < H - 0.5)
        if vis is not None:
            ok &= vis[:, t]
        uv, z, w, i = uv[ok], z[ok], weight[ok], index[ok]
        d = sample_nearest(state.depth_prior, uv, np.full(len(uv), t)).astype(np.float64)
        good = d > 0
        if state.dynamic_mask is not None:
            u = np.rint(uv[:, 0]).astype(int)
            v = np.rint(uv[:, 1]).astype(int)
            good &= ~state.dynamic_mask[t, v, u]
        out[t] = (uv[good], np.log(z[good] / d[good])) + ((w[good], i[good]) if soft else ())
    return out


def keep_prior_global_scale(samples: list[tuple[np.ndarray, ...]]) -> list[tuple[np.ndarray, ...]]:
    """Remove the video-wide median from per-frame static log-scale samples ``(uv, log scale, ...)``.

    Bundle adjustment leaves the global scale free (it drifts along the gauge direction), while
    a depth prior is metric on average and wrong mostly per frame. So the prior sets the
    video's scale, and the static points correct only per-frame drift and spatial distortion.
    """
    values = [sample[1] for sample in samples if len(sample[1])]
    if not values:
        return samples
    g = float(np.median(np.concatenate(values)))
    return [(sample[0], sample[1] - g, *sample[2:]) for sample in samples]


def static_field(state: ReconstructionState, config: NonRigidConfig) -> np.ndarray:
    """(T, H, W) float32 log scale of the static depth: per-frame smooth fields
    (:func:`~dynamicverse.reconstruction.scale_field.fit_fields`) fitted to ``log(z / d_prior)``
    of every static point in every frame it is seen in, weighted by its triangulation
    (``soft_depth_error`` = ``max_static_depth_error``) and with the video-wide median removed;
    with ``field_point_offsets`` each point has a free offset of its own (the points' systematic
    errors are then not taken for the prior's).
    Nodes are ``field_spacing_factor`` x the mean sample spacing apart; the smoothness weight is
    chosen among ``field_smoothness`` by two-fold cross-validation over the points, or the
    prior is kept (zero field) when no candidate predicts held-out points better
    (:func:`~dynamicverse.reconstruction.scale_field.select_fields`)."""
    T, H, W = state.depth_prior.shape
    samples = keep_prior_global_scale(static_scales(state, soft_depth_error=config.max_static_depth_error))
    count = sum(len(sample[1]) for sample in samples) / T
    grid = scale_field.grid_for_spacing(H, W, config.field_spacing_factor * np.sqrt(H * W / max(count, 1.0)))
    folds = [sample[3] % 2 for sample in samples]
    fields, _ = scale_field.select_fields(samples, folds, H, W, grid, smoothness=tuple(config.field_smoothness),
                                          temporal=config.field_temporal, loss_scale=config.field_loss_scale,
                                          point_offsets=config.field_point_offsets)
    return scale_field.dense_fields(fields, H, W)


def arap_edges(X0: np.ndarray, vis: np.ndarray, knn: int, max_distance_factor: float) -> np.ndarray:
    """Neighbour pairs of the ARAP term.

    For each control point k the *reference frame* is, among the frames where k is visible,
    the one where most control points are visible; its ``knn`` nearest neighbours are searched
    (in 3D, on the initial points ``X0`` at that frame) among the control points visible there.
    Pairs farther apart than ``max_distance_factor`` times the median neighbour distance are
    dropped (they usually join separate objects).

    Args:
        X0: (D, T, 3) initial world points (anything where not visible).
        vis: (D, T) bool.
    Returns:
        (E, 2) int64 unique pairs ``k < m``.
    """
    D, T = vis.shape
    if D < 2 or knn <= 0:
        return np.zeros((0, 2), np.int64)
    count = vis.sum(0)
    ref = np.argmax(np.where(vis, count[None, :], -1), axis=1)
    pairs, dists = [], []
    for r in np.unique(ref):
        cand = np.flatnonzero(vis[:, r])
        group = np.flatnonzero(ref == r)
        if len(cand) < 2:
            continue
        k = min(knn + 1, len(cand))
        dist, idx = cKDTree(X0[cand, r]).query(X0[group, r], k=k)
        dist, idx = dist.reshape(len(group), k), idx.reshape(len(group), k)
        a = np.repeat(group, k)
        b = cand[idx.ravel()]
        keep = a != b
        pairs.append(np.stack([a[keep], b[keep]], 1))
        dists.append(dist.ravel()[keep])
    if not pairs:
        return np.zeros((0, 2), np.int64)
    pairs, dists = np.concatenate(pairs), np.concatenate(dists)
    pairs = pairs[dists <= max_distance_factor * np.median(dists)]
    pairs = np.unique(np.sort(pairs, axis=1), axis=0)
    return pairs.astype(np.int64)


# -- the non-rigid solve ---------------------------------------------------------------------


def _running_median(x: np.ndarray, vis: np.ndarray, window: int) -> np.ndarray:
    """(D, T) median of ``x`` over the ``window`` visible frames of each track centred on t
    (computed over the track's visible frames only; anything where not visible)."""
    out = x.copy()
    half = max(window // 2, 0)
    for i in range(len(x)):
        f = np.flatnonzero(vis[i])
        if len(f) < 3:
            continue
        v = x[i, f]
        pad = np.pad(v, half, mode="edge")
        win = np.lib.stride_tricks.sliding_window_view(pad, 2 * half + 1)
        out[i, f] = np.median(win, axis=1)
    return out


def _solve_dynamic(state, config: NonRigidConfig, dyn_ids: np.ndarray, frame_scale: np.ndarray, device: str):
    """Solve the dynamic points of tracks ``dyn_ids``.

    Returns ``(track ids (D,), points (D, T, 3) NaN where unobserved, energy (D,), info dict)``.
    """
    T = state.num_frames
    K = state.K
    R, tw = world2cam_of(state.cam2world)
    uv = state.tracks.uv[dyn_ids].astype(np.float64)  # (D, T, 2)
    vis = state.tracks.visible[dyn_ids].copy()
    D = len(dyn_ids)
    kk, tt = np.nonzero(vis)
    d = np.zeros((D, T))
    d[kk, tt] = sample_nearest(state.depth_prior, uv[kk, tt], tt) * frame_scale[tt]
    valid_d = d > 0
    # observations without prior depth: track's median depth (no anchor there); tracks without any: dropped
    med = np.array([np.median(d[i, valid_d[i]]) if valid_d[i].any() else np.nan for i in range(D)])
    has = np.isfinite(med)
    dyn_ids, uv, vis, d, valid_d, med = dyn_ids[has], uv[has], vis[has], d[has], valid_d[has], med[has]
    D = len(dyn_ids)
    init_d = np.where(valid_d, d, med[:, None])
    # prior depth hit by a track at an occlusion edge (background depth on an object track):
    # replaced by the running median of the track's depths for the start and the anchor
    run_med = _running_median(np.log(init_d), vis, config.depth_median_window)
    jump = np.abs(np.log(init_d) - run_med) > config.depth_jump_log
    init_d = np.where(jump, np.exp(run_med), init_d)
    d = np.where(valid_d, init_d, 0.0)
    # lift: X = R^T (z K^-1 [u v 1] - t)
    cam = np.stack([(uv[..., 0] - K[0, 2]) / K[0, 0] * init_d, (uv[..., 1] - K[1, 2]) / K[1, 1] * init_d, init_d], -1)
    X0 = np.einsum("tji,dtj->dti", R, cam - tw[None])  # R^T (cam - t)
    row = np.full((D, T), -1, np.int64)
    kk, tt = np.nonzero(vis)
    row[kk, tt] = np.arange(len(kk))
    O = len(kk)

    problem = Problem({"point": (O, 3)}, device=device)
    Rf, tf = R.reshape(T, 9), tw
    f = np.array([K[0, 0], K[1, 1]])
    c = K[:2, 2]
    problem.add(
        _reprojection, [("point", row[kk, tt])],
        [Rf[tt], tf[tt], np.tile(f, (O, 1)), np.tile(c, (O, 1)), uv[kk, tt]],
        loss=config.loss, scale=config.loss_scale_px, name="reprojection",
    )
    ka = valid_d[kk, tt]
    if config.depth_prior_weight > 0:
        problem.add(
            _make_anchor(config.depth_prior_weight), [("point", row[kk, tt][ka])],
            [Rf[tt[ka]], tf[tt[ka]], np.log(d[kk[ka], tt[ka]])],
            loss=config.prior_loss, scale=config.depth_prior_weight * config.anchor_loss_scale_log, name="anchor",
        )
    # temporal smoothness: consecutive visible frames
    sk, st = np.nonzero(vis[:, :-1] & vis[:, 1:])
    if config.smooth_weight > 0:
        problem.add(
            _make_smooth(config.smooth_weight), [("point", row[sk, st]), ("point", row[sk, st + 1])],
            [Rf[st], tf[st], Rf[st + 1], tf[st + 1]],
            loss=config.prior_loss, scale=config.smooth_weight * config.smooth_loss_scale, name="smooth",
        )
    # ARAP over neighbour pairs
    edges = arap_edges(X0, vis, config.knn, config.arap_max_distance_factor)
    ae, at = np.zeros(0, np.int64), np.zeros(0, np.int64)
    if len(edges) and config.arap_weight > 0:
        both = vis[edges[:, 0]] & vis[edges[:, 1]]
        ae, at = np.nonzero(both[:, :-1] & both[:, 1:])
        a, b = edges[ae, 0], edges[ae, 1]
        problem.add(
            _make_arap(config.arap_weight),
            [("point", row[a, at]), ("point", row[b, at]), ("point", row[a, at + 1]), ("point", row[b, at + 1])],
            loss=config.prior_loss, scale=config.arap_weight * config.arap_loss_scale, name="arap",
        )
    values, report = solve(problem, {"point": X0[kk, tt]}, max_iterations=config.max_iterations, linear_solver="cg")

    # energy per control point
    res = {b.name: r.detach().cpu().numpy() for b, r in zip(problem.blocks, problem.residuals(values))}
    energy = np.zeros(D)

    def mean_into(ids, mag):
        s = np.bincount(ids, weights=mag, minlength=D)
        n = np.bincount(ids, minlength=D)
        return s / np.maximum(n, 1)

    energy += mean_into(kk, np.linalg.norm(res["reprojection"], axis=1))
    if "anchor" in res:
        energy += mean_into(kk[ka], np.abs(res["anchor"][:, 0]))
    if "smooth" in res:
        energy += mean_into(sk, np.linalg.norm(res["smooth"], axis=1))
    if "arap" in res:
        mag = np.abs(res["arap"][:, 0])
        energy += mean_into(np.r_[edges[ae, 0], edges[ae, 1]], np.r_[mag, mag])
    points = np.full((D, T, 3), np.nan)
    points[kk, tt] = values["point"]
    info = {"report": report, "edges": len(edges), "observations": O, "initial_points": X0}
    return dyn_ids, points, energy, info


# -- dense depth -----------------------------------------------------------------------------


def scale_map(uv: np.ndarray, log_s: np.ndarray, H: int, W: int, sigma_px: float, fallback: float) -> np.ndarray:
    """Interpolated (H, W) float32 log-scale map from scattered samples.

    Normalised Gaussian convolution on a coarse grid (cells of about ``sigma_px / 2`` pixels):
    ``(G * sum log_s + lam fallback) / (G * count + lam)`` with ``lam`` = the weight of a
    quarter of a sample, so the map tends to ``fallback`` (the median log scale) away from
    every sample; bilinear upsampling to full resolution.

    Args:
        uv: (n, 2) sample pixels; log_s: (n,) log scale at them; sigma_px: Gaussian sigma, pixels.
    """
    if len(uv) == 0:
        return np.full((H, W), fallback, np.float32)
    cell = max(1, int(sigma_px // 2))
    Hc, Wc = -(-H // cell), -(-W // cell)
    ci = np.clip(np.rint(uv[:, 1]).astype(int) // cell, 0, Hc - 1)
    cj = np.clip(np.rint(uv[:, 0]).astype(int) // cell, 0, Wc - 1)
    flat = ci * Wc + cj
    num = np.bincount(flat, weights=log_s, minlength=Hc * Wc).reshape(Hc, Wc)
    den = np.bincount(flat, minlength=Hc * Wc).astype(np.float64).reshape(Hc, Wc)
    s = sigma_px / cell
    num = gaussian_filter(num, s, mode="constant")
    den = gaussian_filter(den, s, mode="constant")
    lam = 0.25 / (2 * np.pi * s * s)
    coarse = ((num + lam * fallback) / (den + lam)).astype(np.float32)
    full = cv2.resize(coarse, (Wc * cell, Hc * cell), interpolation=cv2.INTER_LINEAR)
    return full[:H, :W]


def _sigma(config: NonRigidConfig, area: float, n: int, H: int, W: int) -> float:
    spacing = np.sqrt(max(area, 1.0) / max(n, 1))
    return float(np.clip(config.interp_sigma_factor * spacing, config.interp_min_sigma_px, max(H, W) / 4))


def dense_depth(state: ReconstructionState, config: NonRigidConfig, static_samples, dyn_samples,
                static_log: np.ndarray | None = None) -> np.ndarray:
    """(T, H, W) float32 dense depth: the prior times an interpolated scale map.

    Per frame, the log scale ``log(z / d_prior)`` is interpolated (:func:`scale_map`) inside
    the dynamic mask from the dynamic control points and outside from the static points (or
    is ``static_log`` (T, H, W) there when given, :func:`static_field`); the fallback far from
    any sample is the median log scale of the region's samples in that frame (the other
    region's, then all frames', then 0). Invalid prior pixels stay 0.

    Args:
        static_samples, dyn_samples: per frame ``(uv (n, 2), log scale (n,))``.
    """
    T, H, W = state.depth_prior.shape
    mask = state.dynamic_mask if state.dynamic_mask is not None else np.zeros((T, H, W), bool)
    all_s = np.concatenate([s for _, s in static_samples] + [s for _, s in dyn_samples])
    global_med = float(np.median(all_s)) if len(all_s) else 0.0
    out = np.zeros((T, H, W), np.float32)
    for t in range(T):
        (su, ss), (du, ds) = static_samples[t], dyn_samples[t]
        med_s = float(np.median(ss)) if len(ss) else None
        med_d = float(np.median(ds)) if len(ds) else None
        fb_s = med_s if med_s is not None else (med_d if med_d is not None else global_med)
        fb_d = med_d if med_d is not None else fb_s
        m = mask[t]
        if static_log is not None:
            log_map = static_log[t]
        else:
            log_map = scale_map(su, ss, H, W, _sigma(config, (~m).sum(), len(su), H, W), fb_s)
        if m.any():
            log_dyn = scale_map(du, ds, H, W, _sigma(config, m.sum(), len(du), H, W), fb_d)
            log_map = np.where(m, log_dyn, log_map)
        prior = state.depth_prior[t]
        out[t] = np.where(prior > 0, prior * np.exp(log_map), 0.0)
    return out


def run(state: ReconstructionState, config: NonRigidConfig, *, device: str = "cpu") -> None:
    """Stage 4: fill ``state.dynamic_points`` (D, T, 3), ``dynamic_track_index`` (D,),
    ``dynamic_energy`` (D,) and ``state.depth`` (T, H, W); cameras and K unchanged.

    Needs ``state.cam2world``. Uses ``track_labels`` (DYNAMIC tracks are the control points;
    none: the dynamic part is skipped with a warning), ``static_points`` (scale of the prior
    per frame and outside the dynamic mask) and ``dynamic_mask`` (where each scale applies).
    """
    start = time.perf_counter()
    if state.cam2world is None:
        raise ValueError("nonrigid_ba needs state.cam2world (run camera_init / static_ba first)")
    T, H, W = state.depth_prior.shape
    static_samples = keep_prior_global_scale(static_scales(state, config.max_static_depth_error))
    frame_scale = np.ones(T)
    if config.anchor_static_scale:
        for t, (_, s) in enumerate(static_samples):
            if len(s):
                frame_scale[t] = np.exp(np.median(s))
    dyn_ids = np.zeros(0, np.int64)
    if state.track_labels is not None:
        dyn_ids = np.flatnonzero((state.track_labels == DYNAMIC) & (state.tracks.visible.sum(1) > 0))
    dyn_ids = select_tracks(dyn_ids, state.tracks.visible.sum(1), config.max_control_points)
    dyn_samples = [(np.zeros((0, 2)), np.zeros(0)) for _ in range(T)]
    state.dynamic_points = np.zeros((0, T, 3))
    state.dynamic_track_index = np.zeros(0, np.int64)
    state.dynamic_energy = np.zeros(0)
    if len(dyn_ids) == 0:
        state.warn("nonrigid_ba: no dynamic tracks; dynamic points skipped, dense depth from static points only")
    else:
        ids, points, energy, _ = _solve_dynamic(state, config, dyn_ids, frame_scale, device)
        if len(ids) == 0:
            state.warn("nonrigid_ba: no dynamic track has a valid prior depth; dynamic points skipped")
        else:
            limit = max(float(np.quantile(energy, config.energy_quantile)), config.energy_floor)
            keep = energy <= limit
            ids, points, energy = ids[keep], points[keep], energy[keep]
            state.dynamic_points, state.dynamic_track_index, state.dynamic_energy = points, ids.astype(np.int64), energy
            R, tw = world2cam_of(state.cam2world)
            uvs = state.tracks.uv[ids].astype(np.float64)
            for t in range(T):
                sel = np.isfinite(points[:, t, 0])
                _, z = _project(points[sel, t], R[t], tw[t], state.K)
                uv = uvs[sel, t]
                dp = sample_nearest(state.depth_prior, uv, np.full(len(uv), t)).astype(np.float64)
                good = (dp > 0) & (z > 0)
                dyn_samples[t] = (uv[good], np.log(z[good] / dp[good]))
    if not any(len(s) for _, s in static_samples):
        state.warn("nonrigid_ba: no static points; the static depth keeps the prior's scale")
    static_log = static_field(state, config) if config.static_field and any(len(s) for _, s in static_samples) else None
    state.depth = dense_depth(state, config, static_samples, dyn_samples, static_log)
    state.timings["nonrigid"] = time.perf_counter() - start
