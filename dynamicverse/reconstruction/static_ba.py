"""Stage 3: static-area bundle adjustment (paper eq. 3, appendix A.2).

Poses, static 3D points and the shared focal lengths are solved jointly: reprojection error
of every visible observation of the static tracks, under a robust loss, plus the adaptive
camera smoothness prior, the prior on log focal length and (when the depth prior is
informative) a log-depth anchor of each point to the prior (``depth_prior_sigma``, an addition
to the paper). The points are eliminated by the Schur complement in each step
(:class:`~dynamicverse.reconstruction.solver.SchurEquations`). Points start from the depth
prior lifted with the stage-2 cameras (median over the track's observations). After the solve, observations reprojecting worse
than ``outlier_threshold_px`` are removed (and tracks left with fewer than two) and the rest
re-solved; tracks too short for the joint solve are then triangulated with the cameras fixed.
Finally the solution is put back on the prior's metric scale (:func:`prior_scale_ratio`).

Points are solved in *focal-scaled first-camera coordinates* ``Y = (fx X, fy Y, Z)`` of the
point ``(X, Y, Z)`` in the first camera's frame (:func:`scaled_points`): a change of focal
length then leaves every point's projection into the first camera where it was. Focal length
and scene depth are nearly interchangeable in a video (a dolly-zoom valley of the cost); in
world coordinates that valley is curved and Levenberg-Marquardt crawls along it (45 iterations
on the benchmark clip, still short of the optimum), in these coordinates it is nearly straight
(6 iterations to a lower cost; docs/performance.md).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from dynamicverse.reconstruction import cameras
from dynamicverse.reconstruction.config import StaticBAConfig
from dynamicverse.reconstruction.solver import Problem, marginal_std, solve, to_camera
from dynamicverse.reconstruction.state import STATIC, ReconstructionState
from dynamicverse.reconstruction.tracks_util import lift_observations, observations, sample_nearest, select_tracks


def metric_point(point: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
    """Focal-scaled point(s) ``(fx X, fy Y, Z)`` (..., 3) -> ``(X, Y, Z)`` with focal lengths ``f`` (..., 2), pixels."""
    return torch.cat([point[..., :2] / f, point[..., 2:]], -1)


def _reprojection(ref, pose, point, log_f, uv, c):
    """Pixel of a focal-scaled point ``(fx X, fy Y, Z)`` (3,) in a frame minus the observed pixel (2,)."""
    f = torch.exp(log_f)
    return cameras.project(to_camera(ref, pose, metric_point(point, f)), log_f, c) - uv


def reprojection_linearization(ref, pose, point, log_f, uv, c):
    """Batched residuals of :func:`_reprojection` and their Jacobians at zero pose perturbation:
    w.r.t. the pose (B, 2, 6) ``[d/domega, d/dtau]``, the scaled point (B, 2, 3) and log focal (B, 2, 2).

    With ``X = D Y`` (``D = diag(1/fx, 1/fy, 1)``), ``q = R_ref X`` and ``p = q + t_ref``:
    ``dp/domega = -[q]x``, ``dp/dtau = I``, ``dp/dY = R_ref D``, ``dX/dlog f = -diag(X_x, X_y)``
    on the first two axes, ``d(uv)/dp = [[fx/z, 0, -fx x/z^2], [0, fy/z, -fy y/z^2]]``, and
    ``d(uv)/dlog f`` adds the direct term ``diag(fx x/z, fy y/z)``.
    """
    R = ref[:, :9].reshape(-1, 3, 3)
    f = torch.exp(log_f)
    X = metric_point(point, f)
    q = torch.einsum("bij,bj->bi", R, X)
    p = q + ref[:, 9:]
    x, y, z = p.unbind(-1)
    xn, yn = x / z, y / z
    r = torch.stack([f[:, 0] * xn, f[:, 1] * yn], -1) + c - uv
    zero = torch.zeros_like(z)
    d_uv_dp = torch.stack(
        [torch.stack([f[:, 0] / z, zero, -f[:, 0] * xn / z], -1), torch.stack([zero, f[:, 1] / z, -f[:, 1] * yn / z], -1)], 1
    )
    qx, qy, qz = q.unbind(-1)
    neg_hat_q = torch.stack(
        [torch.stack([zero, qz, -qy], -1), torch.stack([-qz, zero, qx], -1), torch.stack([qy, -qx, zero], -1)], 1
    )
    J_pose = torch.cat([d_uv_dp @ neg_hat_q, d_uv_dp], dim=2)
    d_uv_dX = d_uv_dp @ R
    J_point = d_uv_dX * torch.cat([1 / f, torch.ones_like(f[:, :1])], -1)[:, None, :]
    J_focal = torch.diag_embed(torch.stack([f[:, 0] * xn, f[:, 1] * yn], -1)) - d_uv_dX[:, :, :2] * X[:, None, :2]
    return r, (J_pose, J_point, J_focal)


def _depth_anchor(ref, pose, point, log_f, log_d, inv_sigma):
    """``(log z - log d_prior) / sigma`` (1,): the point's depth in the frame against the prior there."""
    f = torch.exp(log_f)
    z = to_camera(ref, pose, metric_point(point, f))[2]
    return ((torch.log(z.clamp_min(1e-6)) - log_d) * inv_sigma).reshape(1)


def depth_anchor_linearization(ref, pose, point, log_f, log_d, inv_sigma):
    """Batched residuals of :func:`_depth_anchor` and their Jacobians (B, 1, 6), (B, 1, 3), (B, 1, 2)
    at zero pose perturbation: with ``q = R_ref X`` and ``z = q_z + t_z``, ``dz/domega = (q_y, -q_x, 0)``,
    ``dz/dtau = (0, 0, 1)``, ``dz/dY = R_ref[2] D`` and ``dz/dlog f = -R_ref[2, :2] X[:2]``."""
    R = ref[:, :9].reshape(-1, 3, 3)
    f = torch.exp(log_f)
    X = metric_point(point, f)
    q = torch.einsum("bij,bj->bi", R, X)
    z = (q[:, 2] + ref[:, 11]).clamp_min(1e-6)
    scale = (inv_sigma / z)[:, None]
    zero = torch.zeros_like(z)
    J_pose = torch.stack([q[:, 1], -q[:, 0], zero, zero, zero, torch.ones_like(z)], -1) * scale
    J_point = R[:, 2] * torch.cat([1 / f, torch.ones_like(f[:, :1])], -1) * scale
    J_focal = -R[:, 2, :2] * X[:, :2] * scale
    r = (torch.log(z) - log_d) * inv_sigma
    return r[:, None], (J_pose[:, None], J_point[:, None], J_focal[:, None])


def scaled_points(points: np.ndarray, first_cam2world: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N, 3) world points, metres -> focal-scaled first-camera coordinates ``(fx X, fy Y, Z)``
    of the points ``(X, Y, Z)`` in the frame of the camera ``first_cam2world`` (4, 4), with the
    focal lengths of ``K`` (3, 3) in pixels."""
    R, t = first_cam2world[:3, :3], first_cam2world[:3, 3]
    return ((points - t) @ R) * np.array([K[0, 0], K[1, 1], 1.0])


def world_points(scaled: np.ndarray, first_cam2world: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Inverse of :func:`scaled_points`: (N, 3) world points, metres."""
    local = scaled / np.array([K[0, 0], K[1, 1], 1.0])
    return local @ first_cam2world[:3, :3].T + first_cam2world[:3, 3]


def initial_points(state: ReconstructionState, keep: np.ndarray, K: np.ndarray, cam2world: np.ndarray) -> np.ndarray:
    """(N, 3) world points of the selected tracks: median of their lifted observations (NaN if none)."""
    k, t, uv = observations(state.tracks, keep)
    lifted = lift_observations(state, k, t, uv, K, cam2world)
    points = np.full((len(state.tracks), 3), np.nan)
    order = np.argsort(k, kind="stable")
    k, lifted = k[order], lifted[order]
    bounds = np.flatnonzero(np.r_[True, k[1:] != k[:-1], True])
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        good = lifted[lo:hi][np.isfinite(lifted[lo:hi, 0])]
        if len(good):
            points[k[lo]] = np.median(good, axis=0)
    return points


@dataclass
class StaticProblem:
    """A static BA problem set up in the first camera's frame, and how to read its solution."""

    problem: Problem
    """The least-squares problem: variables ``pose`` (relative to the first camera), ``point``
    (focal-scaled, see :func:`scaled_points`) and ``focal`` (log fx, log fy)."""
    start: dict
    """Start values of the variables."""
    k: np.ndarray
    """(O,) track of each observation, in the order of the reprojection residuals."""
    t: np.ndarray
    """(O,) frame of each observation."""
    first_cam2world: np.ndarray
    """(4, 4) world pose of the first camera (the problem's frame)."""

    def solution(self, values: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(cam2world (T, 4, 4), fx fy (2,), world points (P, 3))`` of solved ``values``."""
        focal = np.exp(values["focal"][0])
        cam2world = self.first_cam2world @ cameras.cam2world_of_references(values["pose"])
        K = np.diag([focal[0], focal[1], 1.0])
        return cam2world, focal, world_points(values["point"], self.first_cam2world, K)


def build_problem(state, config, K, cam2world, visible, point_ids, points0, *, optimize_cameras: bool,
                  fix_focal: bool = False, device: str = "cpu") -> StaticProblem:
    """The static BA problem over the observations ``visible`` (N, T) of the tracks ``point_ids``
    with world points ``points0`` (P, 3) as the start; ``fix_focal`` holds the focal lengths of ``K``."""
    T = state.num_frames
    P = len(point_ids)
    keep = np.zeros(len(state.tracks), bool)
    keep[point_ids] = True
    k, t = np.nonzero(visible & keep[:, None])
    uv = state.tracks.uv[k, t].astype(np.float64)
    row_of = np.full(len(state.tracks), -1)
    row_of[point_ids] = np.arange(P)
    p = row_of[k]
    problem = Problem({"pose": (T, "se3"), "point": (P, 3), "focal": (1, 2)}, device=device)
    problem.fix("pose", [0] if optimize_cameras else slice(None))
    if fix_focal or not (optimize_cameras and config.optimize_focal and state.focal_observable):
        problem.fix("focal", [0])
    problem.add(
        _reprojection, [("pose", t), ("point", p), ("focal", np.zeros(len(k), np.int64))],
        [uv, np.tile(K[:2, 2], (len(k), 1))], loss=config.loss, scale=config.loss_scale_px, name="reprojection",
        jac=reprojection_linearization,
    )
    if optimize_cameras and config.depth_prior_sigma > 0 and state.depth_prior_informative:
        _add_depth_anchor(problem, state, k, t, p, uv, config.depth_prior_sigma)
    if optimize_cameras:
        cameras.add_smoothness(problem, T, config.smoothness_weight)
        cameras.add_focal_prior(problem, np.log([K[0, 0], K[1, 1]]), config.focal_prior_sigma)
    first = cam2world[0]
    start = {
        "pose": cameras.pose_references(np.linalg.inv(first) @ cam2world),
        "point": scaled_points(points0, first, K),
        "focal": np.log([[K[0, 0], K[1, 1]]]),
    }
    return StaticProblem(problem, start, k, t, first)


def _add_depth_anchor(problem: Problem, state, k, t, p, uv, sigma: float) -> None:
    """Anchor each point's depth to the depth prior at its observations, with standard deviation
    ``sigma`` (log depth) for the point as a whole (``sigma sqrt(n)`` per observation of a point
    seen ``n`` times). Where the views determine depth (parallax) the reprojection terms
    outweigh it; where they do not (a rotating camera) it keeps points, and with them the focal
    length, where the prior puts them instead of letting them drift along their rays."""
    d = sample_nearest(state.depth_prior, uv, t).astype(np.float64)
    ok = d > 0
    n = np.bincount(k[ok], minlength=len(state.tracks))[k[ok]]
    problem.add(
        _depth_anchor, [("pose", t[ok]), ("point", p[ok]), ("focal", np.zeros(int(ok.sum()), np.int64))],
        [np.log(d[ok]), 1 / (sigma * np.sqrt(n))], loss="linear", name="depth_anchor", jac=depth_anchor_linearization,
    )


def _solve_points(state, config, K, cam2world, visible, point_ids, points0, *, optimize_cameras: bool, device: str,
                  fix_focal: bool = False):
    """Solve :func:`build_problem`; returns ``(setup, values, err)`` with each observation's
    reprojection error in pixels (in the order of ``setup.k``, ``setup.t``)."""
    setup = build_problem(state, config, K, cam2world, visible, point_ids, points0,
                          optimize_cameras=optimize_cameras, fix_focal=fix_focal, device=device)
    values, _ = solve(setup.problem, setup.start, max_iterations=config.max_iterations, eliminate="point")
    err = np.linalg.norm(setup.problem.residuals(values)[0].cpu().numpy(), axis=1)
    return setup, values, err


def _settled_focal(state, config, setup: StaticProblem, values: dict, K_in: np.ndarray) -> np.ndarray | None:
    """The focal lengths (fx, fy) to keep when the data leave them (partly) undetermined, else None.

    The data-only marginal standard deviation of log focal (focal prior left out, points
    marginalised) decides, as in camera initialisation (:func:`cameras.settle_focal`): an axis
    above ``focal_observability_std`` follows the other with the input aspect ratio, or both keep
    the input when neither is determined (``state.focal_observable`` is then cleared).
    """
    if not setup.problem.free[setup.problem.offsets["focal"]]:
        return None
    std = marginal_std(setup.problem, values, "focal", exclude=("focal_prior",), eliminate="point")
    log_in = np.log([K_in[0, 0], K_in[1, 1]])
    log_f, note = cameras.settle_focal(values["focal"][0], log_in, std, config.focal_observability_std)
    if note is None:
        return None
    state.warn(f"static_ba: {note} (data-only std of log focal {std[0]:.3f}, {std[1]:.3f})")
    if np.all(std > config.focal_observability_std):
        state.focal_observable = False
    return np.exp(log_f)


def _inliers(visible: np.ndarray, k: np.ndarray, t: np.ndarray, err: np.ndarray, threshold: float) -> np.ndarray:
    """``visible`` with the observations whose reprojection error exceeds ``threshold`` removed."""
    out = visible.copy()
    bad = err > threshold
    out[k[bad], t[bad]] = False
    return out


def _energy(ids: np.ndarray, k: np.ndarray, err: np.ndarray, inlier: np.ndarray) -> np.ndarray:
    """Mean inlier reprojection error of each track in ``ids`` (pixels)."""
    n = len(ids)
    row = np.searchsorted(ids, k)
    sums = np.bincount(row[inlier], weights=err[inlier], minlength=n)
    return sums / np.maximum(np.bincount(row[inlier], minlength=n), 1)


def prior_scale_ratio(state, cam2world: np.ndarray, K: np.ndarray, ids: np.ndarray, points: np.ndarray) -> float:
    """Median over all observations of the static points of (point depth / prior depth).

    Bundle adjustment leaves the global scale free (a gauge direction along which the solve
    drifts); dividing translations and points by this ratio puts the solution back on the depth
    prior's metric scale, averaged over the video. 1 when nothing can be measured.
    """
    k, t = np.nonzero(state.tracks.visible[ids])
    if len(k) == 0:
        return 1.0
    R, tw = cameras.world2cam_of(cam2world)
    z = np.einsum("oj,oj->o", R[t, 2], points[k]) + tw[t, 2]
    d = sample_nearest(state.depth_prior, state.tracks.uv[ids[k], t].astype(np.float64), t).astype(np.float64)
    good = (z > 0) & (d > 0)
    return float(np.median(z[good] / d[good])) if good.any() else 1.0


def _joint_solve(state, config, K, cam2world, visible, long_ids, points, device):
    """Poses, focal lengths (into ``K``, in place) and the points of ``long_ids`` (into ``points``,
    in place) jointly; observations reprojecting worse than the outlier threshold are removed,
    and tracks left with fewer than two, and the rest solved again. Without an informative depth
    prior, a focal length the data leave undetermined is settled (:func:`_settled_focal`) and
    the solve repeated with it fixed.

    Returns ``(cam2world, visible without the outliers, kept track ids, their energies)``.
    """
    K_in = K.copy()
    for attempt in range(2):
        setup, values, err = _solve_points(state, config, K, cam2world, visible, long_ids, points[long_ids],
                                           optimize_cameras=True, device=device)
        cam2world, (K[0, 0], K[1, 1]), points[long_ids] = setup.solution(values)
        visible = _inliers(visible, setup.k, setup.t, err, config.outlier_threshold_px)
        still = visible[long_ids].sum(axis=1) >= 2
        if attempt == 0:
            long_ids = long_ids[still]
    # With an informative depth prior, camera initialisation has tested the focal length's
    # observability and the depth anchor keeps it determined; without one this stage is the first
    # to estimate it, and tests it itself.
    settled = None if state.depth_prior_informative else _settled_focal(state, config, setup, values, K_in)
    if settled is not None:
        K[0, 0], K[1, 1] = settled
        setup, values, err = _solve_points(state, config, K, cam2world, visible, long_ids, points[long_ids],
                                           optimize_cameras=True, fix_focal=True, device=device)
        cam2world, _, points[long_ids] = setup.solution(values)
    inlier = err <= config.outlier_threshold_px
    energy = _energy(long_ids, setup.k, err, inlier) if len(setup.k) else np.zeros(len(long_ids))
    keep = still & (energy <= config.outlier_threshold_px)
    return cam2world, visible, long_ids[keep], energy[keep]


def run(state: ReconstructionState, config: StaticBAConfig, *, device: str = "cpu") -> None:
    """Refine ``state.cam2world`` and ``state.K``; fill the static point fields."""
    start = time.perf_counter()
    static = np.ones(len(state.tracks), bool) if state.track_labels is None else state.track_labels == STATIC
    length = state.tracks.visible.sum(axis=1)
    points = initial_points(state, static, state.K, state.cam2world)
    usable = static & np.isfinite(points[:, 0])
    min_length = min(config.min_track_length, state.num_frames)  # a short video's tracks are short too
    candidates = np.flatnonzero(usable & (length >= min_length))
    long_ids = select_tracks(candidates, length, config.max_points)
    # Short tracks, and long ones beyond ``max_points``, are triangulated with the cameras fixed.
    rest = np.setdiff1d(candidates, long_ids)
    short_ids = np.union1d(np.flatnonzero(usable & (length >= 2) & (length < min_length)), rest)
    K, cam2world = state.K.copy(), state.cam2world
    visible = state.tracks.visible
    if len(long_ids):
        cam2world, visible, kept, energy = _joint_solve(state, config, K, cam2world, visible, long_ids, points, device)
        ids, pts, energies = [kept], [points[kept]], [energy]
    else:
        state.warn(f"static_ba: no static track seen in {min_length} or more frames; cameras from stage 2 kept")
        ids, pts, energies = [np.zeros(0, np.int64)], [np.zeros((0, 3))], [np.zeros(0)]
    if len(short_ids):
        setup, values, err = _solve_points(state, config, K, cam2world, visible, short_ids, points[short_ids],
                                           optimize_cameras=False, device=device)
        _, _, short_points = setup.solution(values)
        k = setup.k
        inlier = err <= config.outlier_threshold_px
        short_energy = _energy(short_ids, k, err, inlier)
        good = (np.bincount(np.searchsorted(short_ids, k[inlier]), minlength=len(short_ids)) >= 2) & (
            short_energy <= config.outlier_threshold_px
        )
        ids.append(short_ids[good]), pts.append(short_points[good]), energies.append(short_energy[good])
    ids, pts = np.concatenate(ids), np.concatenate(pts)
    scale = prior_scale_ratio(state, cam2world, K, ids, pts)
    cam2world = cam2world.copy()
    cam2world[:, :3, 3] /= scale
    state.cam2world, state.K = cam2world, K
    state.static_track_index = ids
    state.static_points = pts / scale
    state.static_energy = np.concatenate(energies)
    state.timings["static_ba"] = time.perf_counter() - start
