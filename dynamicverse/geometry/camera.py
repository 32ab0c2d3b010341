"""Pinhole camera in the OpenCV convention (x right, y down, z forward; see docs/conventions.md).

Pixel ``(u, v)`` has its centre at integer coordinates: the top-left pixel's centre is
``(0, 0)`` and the image spans ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``. ``u`` is the column,
``v`` the row. Depth is z-depth in metres (the camera-frame ``z``, not the ray length);
depth 0 marks an invalid pixel.
"""

from __future__ import annotations

import torch

from dynamicverse.geometry.checks import check_shape
from dynamicverse.geometry.transforms import invert_rigid, transform_points


def pixel_grid(height: int, width: int, *, dtype=torch.float32, device=None) -> torch.Tensor:
    """Pixel-centre coordinates of an image.

    Returns:
        (H, W, 2) tensor with ``[..., 0] = u`` (column) and ``[..., 1] = v`` (row), integers as floats.
    """
    v, u = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=device),
        torch.arange(width, dtype=dtype, device=device),
        indexing="ij",
    )
    return torch.stack([u, v], dim=-1)


def project(points_cam: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Project camera-frame points to pixels.

    Args:
        points_cam: (..., N, 3) points in the camera frame, metres.
        K: (..., 3, 3) intrinsics in pixels; batch dims broadcast against ``points_cam``'s.

    Returns:
        ``(uv, z)``: (..., N, 2) pixel coordinates and (..., N) z-depth in metres. Points with
        ``z <= 0`` are behind the camera; their ``uv`` is not meaningful (check ``z``).

    >>> K = torch.tensor([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]])
    >>> uv, z = project(torch.tensor([[0.0, 0.0, 2.0]]), K)
    >>> uv.tolist(), z.tolist()
    ([[50.0, 40.0]], [2.0])
    """
    check_shape(points_cam, ["...", "N", 3], "points_cam")
    check_shape(K, ["...", 3, 3], "K")
    z = points_cam[..., 2]
    safe_z = torch.where(z.abs() > 1e-12, z, torch.full_like(z, 1e-12))
    xy = points_cam[..., :2] / safe_z.unsqueeze(-1)
    f = torch.stack([K[..., 0, 0], K[..., 1, 1]], dim=-1).unsqueeze(-2)
    c = torch.stack([K[..., 0, 2], K[..., 1, 2]], dim=-1).unsqueeze(-2)
    skew = K[..., 0, 1].unsqueeze(-1)
    u = f[..., 0] * xy[..., 0] + skew * xy[..., 1] + c[..., 0]
    v = f[..., 1] * xy[..., 1] + c[..., 1]
    return torch.stack([u, v], dim=-1), z


def unproject(uv: torch.Tensor, depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Lift pixels with z-depth to camera-frame points (the inverse of :func:`project`).

    Args:
        uv: (..., N, 2) pixel coordinates (integer = pixel centre).
        depth: (..., N) z-depth in metres.
        K: (..., 3, 3) intrinsics in pixels.

    Returns:
        (..., N, 3) camera-frame points in metres.
    """
    check_shape(uv, ["...", "N", 2], "uv")
    check_shape(K, ["...", 3, 3], "K")
    fx, fy = K[..., 0, 0].unsqueeze(-1), K[..., 1, 1].unsqueeze(-1)
    cx, cy = K[..., 0, 2].unsqueeze(-1), K[..., 1, 2].unsqueeze(-1)
    skew = K[..., 0, 1].unsqueeze(-1)
    y = (uv[..., 1] - cy) / fy
    x = (uv[..., 0] - cx - skew * y) / fx
    return torch.stack([x * depth, y * depth, depth], dim=-1)


def depth_to_pointmap(
    depth: torch.Tensor, K: torch.Tensor, cam2world: torch.Tensor | None = None
) -> torch.Tensor:
    """Turn z-depth maps into point maps.

    Args:
        depth: (..., H, W) z-depth in metres; 0 (or non-finite) = invalid.
        K: (..., 3, 3) intrinsics in pixels.
        cam2world: optional (..., 4, 4) camera-to-world transforms. Without it the points
            are in the camera frame; with it, in the world frame.

    Returns:
        (..., H, W, 3) points in metres, NaN where the depth is invalid.
    """
    check_shape(depth, ["...", "H", "W"], "depth")
    check_shape(K, ["...", 3, 3], "K")
    H, W = depth.shape[-2:]
    uv = pixel_grid(H, W, dtype=depth.dtype, device=depth.device).reshape(-1, 2)
    flat = depth.reshape(*depth.shape[:-2], H * W)
    points = unproject(uv.expand(*flat.shape, 2), flat, K)
    if cam2world is not None:
        check_shape(cam2world, ["...", 4, 4], "cam2world")
        points = transform_points(cam2world.to(points.dtype), points)
    valid = torch.isfinite(flat) & (flat > 0)
    points = torch.where(valid.unsqueeze(-1), points, torch.full_like(points, float("nan")))
    return points.reshape(*depth.shape[:-2], H, W, 3)


def pointmap_to_depth(points: torch.Tensor, cam2world: torch.Tensor | None = None) -> torch.Tensor:
    """Recover z-depth from a point map (the inverse of :func:`depth_to_pointmap`).

    Args:
        points: (..., H, W, 3) points in metres: world frame if ``cam2world`` is given,
            else camera frame. NaN points give depth 0 (invalid).
        cam2world: optional (..., 4, 4) camera-to-world transforms.

    Returns:
        (..., H, W) z-depth in metres, 0 where invalid.
    """
    check_shape(points, ["...", "H", "W", 3], "points")
    H, W = points.shape[-3:-1]
    flat = points.reshape(*points.shape[:-3], H * W, 3)
    if cam2world is not None:
        check_shape(cam2world, ["...", 4, 4], "cam2world")
        flat = transform_points(invert_rigid(cam2world.to(flat.dtype)), flat)
    z = flat[..., 2]
    z = torch.where(torch.isfinite(z) & (z > 0), z, torch.zeros_like(z))
    return z.reshape(*points.shape[:-3], H, W)
