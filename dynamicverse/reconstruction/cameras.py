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
