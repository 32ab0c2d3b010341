"""Stage 5: sliding-window refinement of the static depth with optical flow (paper eq. 5,
appendix A.2 "Optical Flow Prior").

Cameras and intrinsics are frozen. The unknown of frame t is a multiplicative log-depth
correction on a coarse grid of ``grid = (rows, cols)`` nodes spanning the image (node (i, j)
at pixel ``(j (W-1)/(cols-1), i (H-1)/(rows-1))``), bilinear between nodes:
``depth_t(p) = depth_in_t(p) exp(c_t(p))``. A few hundred smooth unknowns per frame instead of
one per pixel keep the problem small and well posed (the flow constrains depth only through
the parallax, weakly per pixel).

Residuals, for each frame t and each t' with ``0 < |t' - t| <= window // 2``, at pixels p of a
grid every ``sample_step`` pixels (grown for large frames up to ``max_samples_per_frame``):

``F_cam^{t->t'}(p) - F_est^{t->t'}(p)`` (2,), pixels, robust loss (``loss``, Huber: L1 beyond
``loss_scale_px``, the paper's L1 with a quadratic core) where ``F_cam`` lifts p with the
corrected depth, moves it with the cameras from t to t' and projects it, minus p.

*Confidently static* samples (the paper's mask ``X^{global: t->t'}``), recomputed with the
current depth before each of ``rounds`` solves:

1. outside ``state.dynamic_mask`` in frame t, and the flow's target pixel outside it in t'
   and inside the image; valid depth (> 0);
2. forward-backward consistent: ``|F^{t->t'}(p) + F^{t'->t}(p + F^{t->t'}(p))| <=
   fb_threshold_px`` (backward flow sampled bilinearly) -- rejects occlusions and flow errors;
3. enough parallax: the induced flow moves by at least ``min_parallax_px`` per unit of log
   depth (pairs of a rotating camera, points near the epipole and far points are left out:
   there, flow noise would become large depth corrections);
4. the flow induced by the current depth agrees with the estimated flow:
   ``|F_cam - F_est| <= max(agree_threshold_px, agree_factor * median over the pair's samples
   passing 1-2)`` -- rejects unmasked moving pixels; relative to the median so that a biased
   input depth (every residual large) still keeps the bulk of the static pixels.

Regulariser: ``regularization * (c_a - c_b)`` for horizontally and vertically adjacent nodes
of a frame, plus ``prior_weight * c`` per node (frames or nodes without parallax or without
samples stay at the input depth). The correction is applied to ``state.depth`` outside the
dynamic mask only; dynamic pixels keep their stage-4 depth.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from dynamicverse.reconstruction.cameras import world2cam_of
from dynamicverse.reconstruction.config import FlowRefineConfig
from dynamicverse.reconstruction.scale_field import interpolation_matrix
from dynamicverse.reconstruction.solver import Problem, solve
from dynamicverse.reconstruction.state import ReconstructionState
from dynamicverse.reconstruction.tracks_util import sample_nearest

__all__ = ["run", "interpolation_matrix", "pairs_of", "induced_flow"]


def point_disagreement(state: ReconstructionState, *depths: np.ndarray) -> tuple[np.ndarray, ...] | None:
    """Per frame, how far each (T, H, W) depth video of ``depths`` is from the static points of
    static BA, point by point: the mean absolute ``log z_point - log depth`` at the points' pixels
    in the frames that see them, less that point's mean over those frames (each point weighted by
    its triangulation, as in ``nonrigid_ba.static_field``): how the depth's error changes from
    frame to frame, not the points' own errors, which are the same in every frame that sees
    them (see ``NonRigidConfig.field_point_offsets``). (T,) each, 0 in frames without points;
    None when there are no static points."""
    from dynamicverse.reconstruction.nonrigid_ba import static_scales
    from dynamicverse.reconstruction.scale_field import centred_by_point

    samples = static_scales(state, soft_depth_error=0.02)
    if not any(len(sample[1]) for sample in samples):
        return None
    T = len(samples)
    frames = np.concatenate([np.full(len(sample[1]), t) for t, sample in enumerate(samples)])
    uv = np.concatenate([sample[0] for sample in samples])
    log_s = np.concatenate([sample[1] for sample in samples])
    w = np.concatenate([sample[2] for sample in samples])
    point = np.concatenate([sample[3] for sample in samples])
    prior = sample_nearest(state.depth_prior, uv, frames).astype(np.float64)
    count = np.maximum(np.bincount(frames, weights=w, minlength=T), 1e-12)
    out = []
    for d in depths:
        r = centred_by_point(log_s - np.log(np.maximum(sample_nearest(d, uv, frames), 1e-12) / prior), w, point)
        out.append(np.bincount(frames, weights=w * np.abs(r), minlength=T) / count)
    return tuple(out)


def pairs_of(T: int, window: int) -> list[tuple[int, int]]:
    """Ordered frame pairs (t, t') with ``0 < |t' - t| <= window // 2`` inside the video."""
    half = max(window // 2, 1)
    return [(t, s) for t in range(T) for s in range(max(0, t - half), min(T, t + half + 1)) if s != t]


def induced_flow(uv: np.ndarray, depth: np.ndarray, K: np.ndarray, R_rel: np.ndarray, t_rel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flow induced by depth and a camera motion, assuming a static scene.

    Args:
        uv: (n, 2) pixels of frame t; depth: (n,) their z-depth, metres.
        R_rel, t_rel: camera t -> camera t' (``X_t' = R_rel X_t + t_rel``), (3, 3) and (3,).
    Returns:
        ``(flow (n, 2) pixels, z' (n,) depth in t')``.
    """
    x = (uv[:, 0] - K[0, 2]) / K[0, 0] * depth
    y = (uv[:, 1] - K[1, 2]) / K[1, 1] * depth
    Y = np.stack([x, y, depth], 1) @ R_rel.T + t_rel
    with np.errstate(divide="ignore", invalid="ignore"):
        u2 = K[0, 0] * Y[:, 0] / Y[:, 2] + K[0, 2]
        v2 = K[1, 1] * Y[:, 1] / Y[:, 2] + K[1, 2]
    return np.stack([u2, v2], 1) - uv, Y[:, 2]


def _bilinear(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(H, W, C) image sampled bilinearly at (n, 2) pixels (clamped at the border) -> (n, C)."""
    H, W = img.shape[:2]
    u = np.clip(uv[:, 0], 0, W - 1)
    v = np.clip(uv[:, 1], 0, H - 1)
    u0 = np.minimum(np.floor(u).astype(int), W - 2) if W > 1 else np.zeros(len(u), int)
    v0 = np.minimum(np.floor(v).astype(int), H - 2) if H > 1 else np.zeros(len(v), int)
    a, b = (u - u0)[:, None], (v - v0)[:, None]
    u1, v1 = np.minimum(u0 + 1, W - 1), np.minimum(v0 + 1, H - 1)
    return (img[v0, u0] * (1 - a) * (1 - b) + img[v0, u1] * a * (1 - b) + img[v1, u0] * (1 - a) * b + img[v1, u1] * a * b)


# -- the data residual, for ONE sample, and its hand-written batched linearisation ------------


def _flow_residual(g0, g1, g2, g3, w, uv, d0, R, t, f, c, target):
    """Induced minus estimated flow (2,), pixels. ``g*``: (1,) log corrections of the 4 nodes
    around the pixel, ``w`` (4,) bilinear weights, ``d0`` () input depth, R (9,), t (3,)
    camera t -> t', ``target`` (2,) = p + estimated flow."""
    corr = w[0] * g0[0] + w[1] * g1[0] + w[2] * g2[0] + w[3] * g3[0]
    z = d0 * torch.exp(corr)
    X = torch.stack([(uv[0] - c[0]) / f[0] * z, (uv[1] - c[1]) / f[1] * z, z])
    Y = R.reshape(3, 3) @ X + t
    return f * Y[:2] / Y[2] + c - target


def _flow_linearization(g0, g1, g2, g3, w, uv, d0, R, t, f, c, target):
    """Batched ``(r (B, 2), [J (B, 2, 1)] * 4)`` of :func:`_flow_residual`:
    ``dr/dg_i = w_i dpi/dY R X`` (``dX/dcorr = X``)."""
    corr = (w * torch.cat([g0, g1, g2, g3], 1)).sum(1)
    z = d0 * torch.exp(corr)
    X = torch.stack([(uv[:, 0] - c[:, 0]) / f[:, 0] * z, (uv[:, 1] - c[:, 1]) / f[:, 1] * z, z], 1)
    Y = torch.einsum("bij,bj->bi", R.reshape(-1, 3, 3), X) + t
    r = f * Y[:, :2] / Y[:, 2:3] + c - target
    dY = torch.einsum("bij,bj->bi", R.reshape(-1, 3, 3), X)  # dY/dcorr
    dr = f * (dY[:, :2] / Y[:, 2:3] - Y[:, :2] * dY[:, 2:3] / Y[:, 2:3] ** 2)  # (B, 2)
    return r, [(dr * w[:, i: i + 1]).unsqueeze(-1) for i in range(4)]


def _make_difference(weight: float):
    def fn(a, b):
        return weight * (a - b)

    return fn


def _make_zero(weight: float):
    def fn(a):
        return weight * a

    return fn


class _Samples:
    """Sample pixels of every frame (``u``, ``v`` (S,), ``uv`` (S, 2)) and the 4 grid nodes
    around each (``nodes`` (S, 4) flat node index ``i * cols + j``) with their bilinear
    ``weights`` (S, 4); ``Ay`` (H, rows), ``Ax`` (W, cols) interpolate a whole frame. Needs a
    grid of at least 2 x 2 nodes."""

    def __init__(self, H: int, W: int, step: int, grid: tuple[int, int]):
        vv, uu = np.mgrid[step // 2: H: step, step // 2: W: step]
        self.v, self.u = vv.ravel(), uu.ravel()
        self.uv = np.stack([self.u, self.v], 1).astype(np.float64)
        gr, gc = grid
        Ay, Ax = interpolation_matrix(H, gr), interpolation_matrix(W, gc)
        self.Ay, self.Ax = Ay, Ax
        # 4 nodes with weights (nonzero entries of the separable bilinear interpolation)
        iy = np.clip(np.floor(self.v * (gr - 1) / max(H - 1, 1)).astype(int), 0, max(gr - 2, 0))
        ix = np.clip(np.floor(self.u * (gc - 1) / max(W - 1, 1)).astype(int), 0, max(gc - 2, 0))
        iy1, ix1 = np.minimum(iy + 1, gr - 1), np.minimum(ix + 1, gc - 1)
        wy0, wy1 = Ay[self.v, iy], Ay[self.v, iy1]
        wx0, wx1 = Ax[self.u, ix], Ax[self.u, ix1]
        self.nodes = np.stack([iy * gc + ix, iy * gc + ix1, iy1 * gc + ix, iy1 * gc + ix1], 1)
        self.weights = np.stack([wy0 * wx0, wy0 * wx1, wy1 * wx0, wy1 * wx1], 1)


def _flow_matches(state, config, samples: _Samples, depth_t: np.ndarray, t: int, s: int) -> tuple[np.ndarray, np.ndarray]:
    """Samples of frame ``t`` whose estimated flow to frame ``s`` is trustworthy, whatever the
    depth: static in both frames, landing inside frame ``s``, forward-backward consistent.

    Returns ``(indices into samples (n,), targets p + F_est (n, 2) in frame s, pixels)``. Computed
    once per frame pair (the flow is the expensive part of the stage), reused every round.
    """
    T, H, W = state.depth_prior.shape
    dyn = state.dynamic_mask
    ok = depth_t[samples.v, samples.u] > 0
    if dyn is not None:
        ok &= ~dyn[t, samples.v, samples.u]
    idx = np.flatnonzero(ok)
    F = np.asarray(state.flow(t, s))
    Fp = F[samples.v[idx], samples.u[idx]].astype(np.float64)
    target = samples.uv[idx] + Fp
    inside = np.isfinite(target).all(1) & (target[:, 0] >= 0) & (target[:, 0] <= W - 1) & (target[:, 1] >= 0) & (target[:, 1] <= H - 1)
    idx, Fp, target = idx[inside], Fp[inside], target[inside]
    if dyn is not None:
        ui, vi = np.rint(target[:, 0]).astype(int), np.rint(target[:, 1]).astype(int)
        keep = ~dyn[s, vi, ui]
        idx, Fp, target = idx[keep], Fp[keep], target[keep]
    B = np.asarray(state.flow(s, t))
    keep = np.linalg.norm(Fp + _bilinear(B, target), axis=1) <= config.fb_threshold_px
    return idx[keep], target[keep]


def _confident(state, config, samples: _Samples, depth_t: np.ndarray, corr_t: np.ndarray, matches, R_rel, t_rel):
    """The ``matches`` of a frame pair (see :func:`_flow_matches`) that carry depth information
    and agree with the flow induced by the current depth: indices and targets (n, 2)."""
    idx, target = matches
    if len(idx) == 0:
        return idx, target
    d = depth_t[samples.v[idx], samples.u[idx]] * np.exp(corr_t[samples.v[idx], samples.u[idx]])
    flow, z2 = induced_flow(samples.uv[idx], d, state.K, R_rel, t_rel)
    # parallax: change of the induced flow per unit of log depth (a 1 % depth change moves the
    # flow by 1 % of this); without parallax the flow says nothing about depth
    flow_far, _ = induced_flow(samples.uv[idx], d * np.exp(0.01), state.K, R_rel, t_rel)
    keep = np.linalg.norm(flow_far - flow, axis=1) * 100 >= config.min_parallax_px
    idx, target, flow, z2 = idx[keep], target[keep], flow[keep], z2[keep]
    if len(idx) == 0:
        return idx, target
    err = np.linalg.norm(samples.uv[idx] + flow - target, axis=1)
    err = np.where(z2 > 0, err, np.inf)
    limit = max(config.agree_threshold_px, config.agree_factor * float(np.median(err)))
    keep = err <= limit
    return idx[keep], target[keep]


def run(state: ReconstructionState, config: FlowRefineConfig, *, device: str = "cpu") -> None:
    """Stage 5: refine ``state.depth`` (T, H, W) outside ``state.dynamic_mask``; cameras,
    K and dynamic pixels unchanged. Input depth: ``state.depth`` (stage 4) or the prior.
    Needs ``state.cam2world`` and ``state.flow``."""
    start = time.perf_counter()
    if state.cam2world is None:
        raise ValueError("flow_refine needs state.cam2world (run the camera stages first)")
    T, H, W = state.depth_prior.shape
    depth_in = (state.depth if state.depth is not None else state.depth_prior).astype(np.float32)
    skip = None
    if T < 2 or state.flow is None:
        skip = "fewer than 2 frames or no flow"
    elif not state.focal_observable:
        # With focal length undetermined the camera translations carry a compensating scale
        # error; the flow they induce is then inconsistent with metric depth.
        skip = "focal length not determined by the data, so cameras and metric depth disagree in scale"
    if skip is not None:
        state.warn(f"flow_refine: {skip}; depth left unchanged")
        state.depth = depth_in.copy()
        state.timings["flow_refine"] = time.perf_counter() - start
        return
    gr, gc = max(int(config.grid[0]), 2), max(int(config.grid[1]), 2)
    nodes = gr * gc
    step = max(int(config.sample_step), 1)
    while (H // step) * (W // step) > config.max_samples_per_frame:
        step += 1
    samples = _Samples(H, W, step, (gr, gc))
    R, tw = world2cam_of(state.cam2world)
    partners = {t: [] for t in range(T)}
    for a, b in pairs_of(T, config.window):
        partners[a].append(b)
    K = state.K
    f, c = np.array([K[0, 0], K[1, 1]]), K[:2, 2].copy()
    G = np.zeros((T * nodes, 1))

    # regulariser blocks (the same every round)
    ii, jj = np.mgrid[0:gr, 0:gc]
    node = ii * gc + jj
    nbr = np.concatenate([np.stack([node[:, :-1].ravel(), node[:, 1:].ravel()], 1), np.stack([node[:-1].ravel(), node[1:].ravel()], 1)])
    nbr_all = (np.arange(T)[:, None, None] * nodes + nbr[None]).reshape(-1, 2)

    def correction(t: int) -> np.ndarray:
        return samples.Ay @ G[t * nodes:(t + 1) * nodes, 0].reshape(gr, gc) @ samples.Ax.T

    matches = {(t, s): _flow_matches(state, config, samples, depth_in[t], t, s) for t in range(T) for s in partners[t]}
    used = 0
    for _ in range(max(int(config.rounds), 1)):
        cols = {k: [] for k in ("nodes", "w", "uv", "d0", "R", "t", "target")}
        for t in range(T):
            corr_t = correction(t)
            for s in partners[t]:
                R_rel = R[s] @ R[t].T
                t_rel = tw[s] - R_rel @ tw[t]
                idx, target = _confident(state, config, samples, depth_in[t], corr_t, matches[t, s], R_rel, t_rel)
                if len(idx) == 0:
                    continue
                n = len(idx)
                cols["nodes"].append(t * nodes + samples.nodes[idx])
                cols["w"].append(samples.weights[idx])
                cols["uv"].append(samples.uv[idx])
                cols["d0"].append(depth_in[t, samples.v[idx], samples.u[idx]].astype(np.float64))
                cols["R"].append(np.broadcast_to(R_rel.reshape(1, 9), (n, 9)))
                cols["t"].append(np.broadcast_to(t_rel, (n, 3)))
                cols["target"].append(target)
        if not cols["nodes"]:
            break
        data = {k: np.concatenate(v) for k, v in cols.items()}
        used = len(data["d0"])
        problem = Problem({"grid": (T * nodes, 1)}, device=device)
        nd = data["nodes"]
        problem.add(
            _flow_residual, [("grid", nd[:, 0]), ("grid", nd[:, 1]), ("grid", nd[:, 2]), ("grid", nd[:, 3])],
            [data["w"], data["uv"], data["d0"], data["R"], data["t"], np.tile(f, (used, 1)), np.tile(c, (used, 1)), data["target"]],
            loss=config.loss, scale=config.loss_scale_px, name="flow", jac=_flow_linearization,
        )
        if config.regularization > 0 and len(nbr_all):
            problem.add(_make_difference(config.regularization), [("grid", nbr_all[:, 0]), ("grid", nbr_all[:, 1])], name="smooth")
        if config.prior_weight > 0:
            problem.add(_make_zero(config.prior_weight), [("grid", np.arange(T * nodes))], name="prior")
        values, _ = solve(problem, {"grid": G}, max_iterations=config.max_iterations)
        G = values["grid"]
    if used == 0:
        state.warn("flow_refine: no confidently static samples; depth left unchanged")
    # Refuse corrections that rescale a frame wholesale: this stage refines, it does not
    # re-estimate (large corrections came from flow noise or camera errors on the suite).
    out = depth_in.copy()
    refused = []
    for t in range(T):
        static = depth_in[t] > 0
        if state.dynamic_mask is not None:
            static &= ~state.dynamic_mask[t]
        corr = correction(t)
        if static.any() and np.median(np.abs(corr[static])) > config.max_frame_correction:
            refused.append(t)
            continue
        out[t] = np.where(static, depth_in[t] * np.exp(corr), depth_in[t])
    if refused:
        state.warn(f"flow_refine: corrections of more than {config.max_frame_correction:.2f} (log depth, median) "
                     f"refused in {len(refused)} frame(s) {refused[:8]}; those frames keep their input depth")
    # Multi-view consistency: a frame whose refined depth moves clearly away from the static
    # points (independent evidence: triangulated by static BA) keeps its input depth.
    if config.max_point_disagreement_growth is not None:
        points = point_disagreement(state, depth_in, out)
        if points is not None:
            before, after = points
            worse = np.flatnonzero(after > config.max_point_disagreement_growth * before)
            out[worse] = depth_in[worse]
    state.depth = out.astype(np.float32)
    state.timings["flow_refine"] = time.perf_counter() - start
