"""Pinhole camera in the OpenCV convention (x right, y down, z forward; see docs/conventions.md).

Pixel ``(u, v)`` has its centre at integer coordinates: the top-left pixel's centre is
``(0, 0)`` and the image spans ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``. ``u`` is the column,
``v`` the row. Depth is z-depth in metres (the camera-frame ``z``, not the ray length);
depth 0 marks an invalid pixel.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from dynamicverse.errors import GeometryError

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


#: Values per band of rows in :func:`depth_to_pointmap_fast` (3 x rows x W; 96k floats = 384 kB).
_BAND_VALUES = 96 * 1024


def depth_to_pointmap_fast(
    depth: torch.Tensor, K: torch.Tensor, cam2world: torch.Tensor | None = None, *, out: torch.Tensor | None = None
) -> torch.Tensor:
    """:func:`depth_to_pointmap` for loaders: the same points, computed in ``depth``'s dtype
    in a few passes over memory (no autograd through it).

    The ray through pixel ``(u, v)`` is affine in ``u`` and ``v``: with the unprojection of
    :func:`unproject` (``y = (v - cy) / fy``, ``x = (u - cx - s y) / fx``, ``z = 1``) and
    ``cam2world = [R | t]``, the world point of z-depth ``d`` is

    ``X = d (u a + v b + c) + t``, with ``a = R e``, ``b = R f``, ``c = R g`` and
    ``e = (1/fx, 0, 0)``, ``f = (-s/(fx fy), 1/fy, 0)``, ``g = (s cy/(fx fy) - cx/fx, -cy/fy, 1)``.

    So the world ray grid ``R K^-1 [u, v, 1]`` of a frame is one broadcast sum of a row
    ``u a`` (W values per axis) and a column ``v b + c`` (H values), formed per frame from
    ``K`` and ``R`` (computed in float64, then cast), with no per-pixel matrix product and no
    grid to cache. Each band of rows is computed in a small planar (3, rows, W) buffer that
    stays in cache (``d (u a + v b + c) + t`` with ``d`` NaN where invalid, so NaN reaches all
    three coordinates), then written interleaved into the output once.

    Args:
        depth: (..., H, W) floating z-depth in metres; 0 (or non-finite) = invalid.
        K: (..., 3, 3) intrinsics in pixels; batch dims broadcast against ``depth``'s.
        cam2world: optional (..., 4, 4) camera-to-world transforms (column vectors, OpenCV
            camera); without it the points are in the camera frame.
        out: optional contiguous tensor of the result's shape, dtype and device to write into
            (the loaders pass one allocated on huge pages).

    Returns:
        (..., H, W, 3) points in metres in ``depth``'s dtype and device, NaN where the depth
        is invalid. Equal to :func:`depth_to_pointmap` up to rounding in that dtype.

    >>> K = torch.tensor([[2.0, 0, 0], [0, 2.0, 0], [0, 0, 1]])
    >>> depth_to_pointmap_fast(torch.tensor([[2.0, 0.0, 4.0]]), K).tolist()
    [[[0.0, 0.0, 2.0], [nan, nan, nan], [4.0, 0.0, 4.0]]]
    """
    check_shape(depth, ["...", "H", "W"], "depth")
    check_shape(K, ["...", 3, 3], "K")
    if cam2world is not None:
        check_shape(cam2world, ["...", 4, 4], "cam2world")
    if not depth.is_floating_point():
        raise GeometryError(f"expected a floating depth map, got dtype {depth.dtype}", field="depth")
    H, W = depth.shape[-2:]
    shapes = [depth.shape[:-2], K.shape[:-2]] + ([cam2world.shape[:-2]] if cam2world is not None else [])
    batch = np.broadcast_shapes(*(tuple(s) for s in shapes))  # not torch.broadcast_shapes: it imports torch.fx (~1 s)
    n = math.prod(batch)
    shape = (*batch, H, W, 3)
    if out is None:
        out = torch.empty(shape, dtype=depth.dtype, device=depth.device)
    elif tuple(out.shape) != shape or out.dtype != depth.dtype or out.device != depth.device or not out.is_contiguous():
        raise GeometryError(
            f"expected a contiguous {depth.dtype} tensor of shape {shape} on {depth.device}, got "
            f"{out.dtype} {tuple(out.shape)} on {out.device} (contiguous: {out.is_contiguous()})",
            field="out",
        )
    if n == 0 or H * W == 0:
        return out
    flat_depth = depth.expand(*batch, H, W).reshape(n, H, W)
    K64 = K.to(torch.float64).expand(*batch, 3, 3).reshape(n, 3, 3)
    fx, fy, s, cx, cy = K64[:, 0, 0], K64[:, 1, 1], K64[:, 0, 1], K64[:, 0, 2], K64[:, 1, 2]
    zero, one = torch.zeros_like(fx), torch.ones_like(fx)
    e = torch.stack([1 / fx, zero, zero], dim=-1)
    f = torch.stack([-s / (fx * fy), 1 / fy, zero], dim=-1)
    g = torch.stack([s * cy / (fx * fy) - cx / fx, -cy / fy, one], dim=-1)
    rays = torch.stack([e, f, g], dim=-1)  # (n, 3, 3): columns e, f, g
    t = None
    if cam2world is not None:
        C64 = cam2world.to(torch.float64).expand(*batch, 4, 4).reshape(n, 4, 4)
        rays = C64[:, :3, :3] @ rays
        t = C64[:, :3, 3].to(depth.dtype)
    rays = rays.to(depth.dtype)
    u = torch.arange(W, dtype=depth.dtype, device=depth.device)
    v = torch.arange(H, dtype=depth.dtype, device=depth.device)
    rows = rays[:, :, 0, None] * u  # (n, 3, W): u a
    cols = rays[:, :, 1, None] * v + rays[:, :, 2, None]  # (n, 3, H): v b + c
    flat_out = out.reshape(n, H, W, 3)
    # Bands of rows small enough that the planar buffer stays in the core's cache: only the
    # depth is read from memory and only the output written to it.
    band = max(1, min(H, _BAND_VALUES // (3 * W)))
    planar = torch.empty(3, band, W, dtype=depth.dtype, device=depth.device)
    # Invalid depth (<= 0, NaN, -inf) becomes NaN in one thresholding pass; +inf passes it,
    # so a depth holding +inf (or NaN, which hides it from max) takes the masked path.
    masked = not bool(torch.isfinite(flat_depth.max()))
    for i in range(n):
        frame = flat_depth[i]
        if masked:
            d = torch.where(torch.isfinite(frame) & (frame > 0), frame, torch.full_like(frame, math.nan))
        else:
            d = F.threshold(frame, 0.0, math.nan)
        for top in range(0, H, band):
            rows_here = min(band, H - top)
            p = planar[:, :rows_here]
            torch.add(rows[i, :, None, :], cols[i, :, top : top + rows_here, None], out=p)
            if t is None:
                p.mul_(d[top : top + rows_here])
            else:
                torch.addcmul(t[i, :, None, None], p, d[top : top + rows_here], out=p)
            flat_out[i, top : top + rows_here].copy_(p.permute(1, 2, 0))
    return out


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
