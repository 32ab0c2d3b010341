"""Small helpers on tracks shared by the stages: depth lookup and observation lists."""

from __future__ import annotations

import numpy as np

from dynamicverse.reconstruction.state import Tracks


def sample_nearest(images: np.ndarray, uv: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """Values of ``images`` (T, H, W) at the pixels nearest to ``uv`` (N, 2) in ``frames`` (N,).

    Nearest (not bilinear) so that depth is never blended across an occlusion edge.
    Pixels outside the image give 0.
    """
    T, H, W = images.shape
    u = np.rint(uv[:, 0]).astype(np.int64)
    v = np.rint(uv[:, 1]).astype(np.int64)
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    out = np.zeros(len(uv), dtype=images.dtype)
    out[inside] = images[frames[inside], v[inside], u[inside]]
    return out


def observations(tracks: Tracks, keep: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All visible observations of the selected tracks: ``(track k (O,), frame t (O,), uv (O, 2))``."""
    visible = tracks.visible if keep is None else tracks.visible & keep[:, None]
    k, t = np.nonzero(visible)
    return k, t, tracks.uv[k, t].astype(np.float64)


def lift_observations(state, k: np.ndarray, t: np.ndarray, uv: np.ndarray, K: np.ndarray, cam2world: np.ndarray) -> np.ndarray:
    """World points (O, 3) of observations lifted with the depth prior (NaN where depth is invalid)."""
    d = sample_nearest(state.depth_prior, uv, t).astype(np.float64)
    x = (uv[:, 0] - K[0, 2]) / K[0, 0] * d
    y = (uv[:, 1] - K[1, 2]) / K[1, 1] * d
    cam = np.stack([x, y, d], axis=1)
    world = np.einsum("oij,oj->oi", cam2world[t, :3, :3], cam) + cam2world[t, :3, 3]
    world[d <= 0] = np.nan
    return world


def select_tracks(ids: np.ndarray, lengths: np.ndarray, limit: int) -> np.ndarray:
    """At most ``limit`` of the tracks ``ids``: the ``2 limit`` longest, thinned evenly in track
    order (trackers seed on grids, so this keeps spatial coverage); all of them if ``limit`` <= 0.

    Bounds the cost of the joint solves, which grows faster than linearly in the number of
    points (through the Schur complement, or the ARAP coupling of the non-rigid stage).
    """
    if limit <= 0 or len(ids) <= limit:
        return ids
    longest = np.sort(ids[np.argsort(-lengths[ids], kind="stable")[: 2 * limit]])
    return longest[np.linspace(0, len(longest) - 1, limit).round().astype(int)]
