"""Rigid transforms as 4x4 matrices acting on column vectors (see docs/conventions.md)."""

from __future__ import annotations

import torch

from dynamicverse.geometry.checks import check_shape


def transform_points(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply homogeneous transforms to 3D points: ``p' = R p + t``.

    Args:
        T: (..., 4, 4) transform from frame A to frame B (e.g. ``cam2world``).
        points: (..., N, 3) points in frame A; the batch dims broadcast against ``T``'s.

    Returns:
        (..., N, 3) points in frame B, same units as the input.
    """
    check_shape(T, ["...", 4, 4], "T")
    check_shape(points, ["...", 3], "points")
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    return points @ R.transpose(-1, -2) + t.unsqueeze(-2)


def invert_rigid(T: torch.Tensor) -> torch.Tensor:
    """Invert rigid transforms exactly via ``[R^T, -R^T t]`` (no general matrix inverse).

    Args:
        T: (..., 4, 4) rigid transforms (orthonormal rotation block).

    Returns:
        (..., 4, 4) inverses, e.g. ``world2cam`` from ``cam2world``.
    """
    check_shape(T, ["...", 4, 4], "T")
    R_t = T[..., :3, :3].transpose(-1, -2)
    out = torch.zeros_like(T)
    out[..., :3, :3] = R_t
    out[..., :3, 3] = -(R_t @ T[..., :3, 3:4]).squeeze(-1)
    out[..., 3, 3] = 1
    return out
