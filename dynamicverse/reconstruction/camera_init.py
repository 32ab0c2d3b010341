"""Stage 2: coarse camera initialisation (paper eq. 2).

Static tracks are lifted to 3D with the depth prior at frame t and reprojected into every
other frame t' of a sliding window (all ordered pairs within ``window`` frames, at most
:data:`MAX_PAIR_RESIDUALS` of them); poses and the shared focal lengths minimise that
reprojection error plus the camera smoothness prior and the prior on log focal length.
The solve starts from poses chained by PnP between consecutive frames.
"""

from __future__ import annotations

import time
import warnings

import cv2
import numpy as np
import torch

from dynamicverse.reconstruction import cameras
from dynamicverse.reconstruction.config import CameraInitConfig
from dynamicverse.reconstruction.solver import Problem, marginal_std, solve, to_camera, to_world
from dynamicverse.reconstruction.state import STATIC, ReconstructionState
from dynamicverse.reconstruction.tracks_util import sample_nearest

#: Fewest shared tracks between consecutive frames for a PnP step.
MIN_PNP_POINTS = 8
#: At most this many pair residuals per solve (random subsample beyond it, seeded).
MAX_PAIR_RESIDUALS = 40_000


def _static_tracks(state: ReconstructionState) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """uv (N,T,2), visibility with valid depth (N,T), depth at the track (N,T) of static tracks."""
    keep = np.ones(len(state.tracks), bool) if state.track_labels is None else state.track_labels == STATIC
    uv = state.tracks.uv[keep].astype(np.float64)
    vis = state.tracks.visible[keep]
    N, T = vis.shape
    depth = np.zeros((N, T))
    for t in range(T):
        rows = np.flatnonzero(vis[:, t])
        depth[rows, t] = sample_nearest(state.depth_prior, uv[rows, t], np.full(len(rows), t))
    return uv, vis, depth


def chain_pnp(uv, vis, depth, K, warn) -> np.ndarray:
    """(T, 4, 4) cam2world from PnP between consecutive frames (first camera = world)."""
    T = vis.shape[1]
    R, t = np.eye(3), np.zeros(3)
    w2c = [(R, t)]
    for i in range(1, T):
        both = np.flatnonzero(vis[:, i - 1] & vis[:, i] & (depth[:, i - 1] > 0))
        rel_R, rel_t = np.eye(3), np.zeros(3)
        if len(both) >= MIN_PNP_POINTS:
            d = depth[both, i - 1]
            obj = np.stack([(uv[both, i - 1, 0] - K[0, 2]) / K[0, 0] * d, (uv[both, i - 1, 1] - K[1, 2]) / K[1, 1] * d, d], 1)
            ok, rvec, tvec, inliers = cv2.solvePnPRansac(
                obj, uv[both, i], K, None, flags=cv2.SOLVEPNP_SQPNP, reprojectionError=2.0, iterationsCount=200
            )
            if ok and inliers is not None and len(inliers) >= MIN_PNP_POINTS:
                rel_R, rel_t = cv2.Rodrigues(rvec)[0], tvec.ravel()
            else:
                warn(f"camera_init: PnP failed between frames {i - 1} and {i}; assuming no motion there")
        else:
            warn(f"camera_init: only {len(both)} static tracks shared by frames {i - 1} and {i}; assuming no motion there")
        R, t = rel_R @ R, rel_R @ t + rel_t
        w2c.append((R, t))
    return cameras.cam2world_of(np.stack([r for r, _ in w2c]), np.stack([tt for _, tt in w2c]))


def _pair_observations(uv, vis, depth, window: int, rng) -> tuple[np.ndarray, ...]:
    """All (track, t, t') with the track visible at both, valid depth at t, 0 < |t - t'| < window."""
    ks, ts, t2s = [], [], []
    T = vis.shape[1]
    for dt in range(1, window):
        for sign in (1, -1):
            t = np.arange(T - dt) if sign == 1 else np.arange(dt, T)
            t2 = t + sign * dt
            k, j = np.nonzero(vis[:, t] & vis[:, t2] & (depth[:, t] > 0))
            ks.append(k), ts.append(t[j]), t2s.append(t2[j])
    k, t, t2 = (np.concatenate(a) for a in (ks, ts, t2s))
    if len(k) > MAX_PAIR_RESIDUALS:
        pick = np.sort(rng.choice(len(k), MAX_PAIR_RESIDUALS, replace=False))
        k, t, t2 = k[pick], t[pick], t2[pick]
    return k, t, t2


def _pair_residual(ref_a, pose_a, ref_b, pose_b, log_f, uv_a, d_a, uv_b, c):
    """Track lifted at frame a with the depth prior, reprojected into frame b, minus its pixel (2,)."""
    X_world = to_world(ref_a, pose_a, cameras.unproject(uv_a, d_a, log_f, c))
    return cameras.project(to_camera(ref_b, pose_b, X_world), log_f, c) - uv_b


def _hat(v: torch.Tensor) -> torch.Tensor:
    """(B, 3) -> (B, 3, 3) skew matrices."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([torch.stack([o, -z, y], -1), torch.stack([z, o, -x], -1), torch.stack([-y, x, o], -1)], 1)


def pair_linearization(ref_a, pose_a, ref_b, pose_b, log_f, uv_a, d_a, uv_b, c):
    """Batched :func:`_pair_residual` and its Jacobians at zero pose perturbation: w.r.t. pose a
    (B, 2, 6), pose b (B, 2, 6) and log focal (B, 2, 2).

    With the lifted point ``X_c``, ``a = X_c - t_a``, ``X_w = R_a^T a``, ``q = R_b X_w`` and
    ``p = q + t_b``: ``dX_w/domega_a = R_a^T [a]x``, ``dX_w/dtau_a = -R_a^T``,
    ``dp/domega_b = -[q]x``, ``dp/dtau_b = I``; focal enters both the lift and the projection.
    """
    Ra, ta = ref_a[:, :9].reshape(-1, 3, 3), ref_a[:, 9:]
    Rb, tb = ref_b[:, :9].reshape(-1, 3, 3), ref_b[:, 9:]
    f = torch.exp(log_f)
    xy = (uv_a - c) / f * d_a[:, None]
    Xc = torch.cat([xy, d_a[:, None]], 1)
    a = Xc - ta
    RaT = Ra.transpose(1, 2)
    Xw = torch.einsum("bij,bj->bi", RaT, a)
    q = torch.einsum("bij,bj->bi", Rb, Xw)
    p = q + tb
    x, y, z = p.unbind(-1)
    r = torch.stack([f[:, 0] * x / z, f[:, 1] * y / z], -1) + c - uv_b
    zero = torch.zeros_like(z)
    D = torch.stack([torch.stack([f[:, 0] / z, zero, -f[:, 0] * x / z**2], -1),
                     torch.stack([zero, f[:, 1] / z, -f[:, 1] * y / z**2], -1)], 1)  # (B, 2, 3)
    DRb = D @ Rb
    J_a = torch.cat([DRb @ RaT @ _hat(a), -(DRb @ RaT)], 2)
    J_b = torch.cat([-(D @ _hat(q)), D], 2)
    dXc_dlogf = torch.zeros(len(z), 3, 2, dtype=z.dtype)
    dXc_dlogf[:, 0, 0], dXc_dlogf[:, 1, 1] = -xy[:, 0], -xy[:, 1]
    J_f = torch.diag_embed(torch.stack([f[:, 0] * x / z, f[:, 1] * y / z], -1)) + DRb @ RaT @ dXc_dlogf
    return r, (J_a, J_b, J_f)


def max_rotation_deg(cam2world: np.ndarray) -> float:
    """Largest rotation angle between any camera and the first, degrees."""
    R0 = cam2world[0, :3, :3]
    cos = (np.einsum("ij,tij->t", R0, cam2world[:, :3, :3]) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(cos, -1, 1))).max())


def build_problem(state: ReconstructionState, config: CameraInitConfig, *, seed: int = 0, device: str = "cpu", warn=None):
    """The camera-initialisation problem and its start (PnP-chained poses, the focal guess)."""
    warn = warn or (lambda message: None)
    uv, vis, depth = _static_tracks(state)
    K = state.K
    init = chain_pnp(uv, vis, depth, K, warn)
    T = state.num_frames
    k, ta, tb = _pair_observations(uv, vis, depth, config.window, np.random.default_rng(seed))
    problem = Problem({"pose": (T, "se3"), "focal": (1, 2)}, device=device)
    problem.fix("pose", [0])
    if not (config.optimize_focal and state.depth_prior_informative):
        problem.fix("focal", [0])
    c = np.tile(K[:2, 2], (len(k), 1))
    problem.add(
        _pair_residual,
        [("pose", ta), ("pose", tb), ("focal", np.zeros(len(k), np.int64))],
        [uv[k, ta], depth[k, ta], uv[k, tb], c],
        loss=config.loss, scale=config.loss_scale_px, name="pair_reprojection", jac=pair_linearization,
    )
    cameras.add_smoothness(problem, T, config.smoothness_weight)
    cameras.add_focal_prior(problem, np.log([K[0, 0], K[1, 1]]), config.focal_prior_sigma)
    start_values = {"pose": cameras.pose_references(init), "focal": np.log([[K[0, 0], K[1, 1]]])}
    return problem, start_values


def run(state: ReconstructionState, config: CameraInitConfig, *, seed: int = 0, device: str = "cpu") -> None:
    """Fill ``state.cam2world`` and refine ``state.K`` (fx, fy)."""
    start = time.perf_counter()

    def warn(message: str) -> None:
        state.warnings.append(message)
        warnings.warn(message, stacklevel=3)

    problem, start_values = build_problem(state, config, seed=seed, device=device, warn=warn)
    K = state.K.copy()
    values, _ = solve(problem, start_values, max_iterations=config.max_iterations)
    if config.optimize_focal and state.depth_prior_informative:
        std = marginal_std(problem, values, "focal", exclude=("focal_prior",))
        turn = max_rotation_deg(cameras.cam2world_of_references(values["pose"]))
        if turn < config.focal_min_rotation_deg:
            std = np.full(2, np.inf)
        log_f, note = cameras.settle_focal(values["focal"][0], start_values["focal"][0], std, config.focal_observability_std)
        if note is not None:
            warn(f"camera_init: {note} (camera turns {turn:.2f} deg; data-only std of log focal: {std[0]:.3f}, {std[1]:.3f})")
            state.focal_observable = False
            problem.fix("focal", [0])
            values, _ = solve(problem, {**values, "focal": log_f[None]}, max_iterations=config.max_iterations)
    state.cam2world = cameras.cam2world_of_references(values["pose"])
    state.K = K
    state.K[0, 0], state.K[1, 1] = np.exp(values["focal"][0])
    state.timings["camera_init"] = time.perf_counter() - start
