"""Camera parameterisation shared by the solver stages (appendix A.2: so(3) rotation vectors).

Inside a solve each frame's pose is a solver ``"se3"`` variable: a world-to-camera reference
``[R, t]`` with a 6-vector perturbation ``(omega, tau)`` (see
:func:`~dynamicverse.reconstruction.solver.perturbed_pose`). Focal lengths are
``log fx, log fy`` (so they stay positive); the principal point is fixed. Residual functions
here act on ONE element (see :mod:`dynamicverse.reconstruction.solver`).
"""

from __future__ import annotations

import numpy as np
import torch

from dynamicverse.geometry.lie import so3_log
from dynamicverse.reconstruction.solver import perturbed_pose


def world2cam_of(cam2world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T, 4, 4) cam2world -> world-to-camera ``R`` (T, 3, 3) and ``t`` (T, 3)."""
    R = np.swapaxes(cam2world[:, :3, :3], 1, 2)
    t = -np.einsum("tij,tj->ti", R, cam2world[:, :3, 3])
    return R, t


def cam2world_of(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """World-to-camera ``R`` (T, 3, 3), ``t`` (T, 3) -> (T, 4, 4) cam2world."""
    out = np.tile(np.eye(4), (len(R), 1, 1))
    out[:, :3, :3] = np.swapaxes(R, 1, 2)
    out[:, :3, 3] = -np.einsum("tji,tj->ti", R, t)
    return out


def pose_references(cam2world: np.ndarray) -> np.ndarray:
    """(T, 4, 4) cam2world -> (T, 12) world-to-camera references ``[R (row-major), t]`` for the solver."""
    R, t = world2cam_of(cam2world)
    return np.concatenate([R.reshape(-1, 9), t], axis=1)


def cam2world_of_references(ref: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pose_references`."""
    return cam2world_of(ref[:, :9].reshape(-1, 3, 3), ref[:, 9:])


def project(p_cam: torch.Tensor, log_focal: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """Camera-frame point (3,) -> pixel (2,) with focal ``exp(log_focal)`` and principal point ``c``."""
    return torch.exp(log_focal) * p_cam[:2] / p_cam[2] + c


def unproject(uv: torch.Tensor, depth: torch.Tensor, log_focal: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """Pixel (2,) with z-depth () -> camera-frame point (3,)."""
    xy = (uv - c) / torch.exp(log_focal) * depth
    return torch.cat([xy, depth.reshape(1)])


def relative_motion(Ra: torch.Tensor, ta: torch.Tensor, Rb: torch.Tensor, tb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotation vector (3,) and translation (3,) of the motion from camera a to camera b
    (world-to-camera poses): ``X_b = R_ab X_a + t_ab``."""
    R_ab = Rb @ Ra.T
    return so3_log(R_ab), tb - R_ab @ ta


def smoothness_residual(ref_a, pose_a, ref_b, pose_b, ref_c, pose_c, eps) -> torch.Tensor:
    """Adaptive camera smoothness prior of appendix A.2 for frames t-1, t, t+1 (6,).

    ``2 (m_{t,t+1} - m_{t-1,t}) / (|m_{t-1,t}| + |m_{t,t+1}| + eps)`` for the rotation vector
    and the translation of the relative motions: a change in motion is penalised less when the
    camera moves a lot and more when it barely moves. Squared, its norm is the paper's term
    squared; ``eps = (radians, metres)`` keeps a static camera well-defined.
    """
    Ra, ta = perturbed_pose(ref_a, pose_a)
    Rb, tb = perturbed_pose(ref_b, pose_b)
    Rc, tc = perturbed_pose(ref_c, pose_c)
    w1, v1 = relative_motion(Ra, ta, Rb, tb)
    w2, v2 = relative_motion(Rb, tb, Rc, tc)
    rot = 2 * (w2 - w1) / (w1.norm() + w2.norm() + eps[0])
    trans = 2 * (v2 - v1) / (v1.norm() + v2.norm() + eps[1])
    return torch.cat([rot, trans])


def add_smoothness(problem, num_frames: int, weight: float, *, eps_rot: float = 1e-3, eps_trans: float = 1e-3) -> None:
    """Add the smoothness prior over all frame triples to ``problem`` (variable ``"pose"``)."""
    if num_frames < 3 or weight <= 0:
        return
    a, b, c = np.arange(num_frames - 2), np.arange(1, num_frames - 1), np.arange(2, num_frames)
    eps = np.tile([eps_rot, eps_trans], (num_frames - 2, 1))

    def fn(ra, pa, rb, pb, rc, pc, e):
        return weight * smoothness_residual(ra, pa, rb, pb, rc, pc, e)

    problem.add(fn, [("pose", a), ("pose", b), ("pose", c)], [eps], loss="linear", name="smoothness")


def add_focal_prior(problem, log_focal_prior: np.ndarray, sigma_log: float) -> None:
    """Anchor ``log fx, log fy`` to the prior with standard deviation ``sigma_log`` (log units).

    Needed because focal length is unobservable from tracks and a depth prior when the camera
    only translates (the flow ``f t / z`` trades focal against translation); when rotation
    makes it observable, the data terms outweigh this single residual.
    """
    if sigma_log <= 0:
        return
    prior = np.asarray(log_focal_prior, dtype=np.float64).reshape(1, 2)
    problem.add(lambda f, f0: (f - f0) / sigma_log, [("focal", np.zeros(1, np.int64))], [prior], name="focal_prior")


def settle_focal(log_f: np.ndarray, log_f_prior: np.ndarray, std: np.ndarray, max_std: float) -> tuple[np.ndarray, str | None]:
    """Keep estimated focal lengths only where the data determine them.

    Args:
        log_f: (2,) estimated log fx, log fy. log_f_prior: (2,) the input guess.
        std: (2,) data-only marginal standard deviations of the estimates (log units).
        max_std: largest standard deviation accepted.

    Returns:
        ``(log_f (2,), note)``: both estimates if both are determined; if one is, the other
        follows it with the prior's aspect ratio; if neither, the prior. ``note`` says what
        was done, or is None.
    """
    ok = np.asarray(std) <= max_std
    if ok.all():
        return np.asarray(log_f), None
    if ok.any():
        good = int(np.flatnonzero(ok)[0])
        out = log_f_prior + (log_f[good] - log_f_prior[good])
        return out, f"focal length: {'fy' if good == 0 else 'fx'} is not determined by the data; it follows {'fx' if good == 0 else 'fy'} with the prior aspect ratio"
    return np.asarray(log_f_prior), "focal length is not determined by the data (the camera barely rotates); kept the input guess"
