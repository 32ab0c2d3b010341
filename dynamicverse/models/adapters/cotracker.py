"""CoTracker3 (Karaev et al. 2024) long-term point tracks, bidirectional on a dense grid.

Needs the ``cotracker`` package (not on PyPI: ``pip install
git+https://github.com/facebookresearch/co-tracker``) and the offline checkpoint
(``scaled_offline.pth`` from https://huggingface.co/facebook/cotracker3). The predictor
``CoTrackerPredictor(checkpoint=..., offline=True, window_len=60)`` is called as
``model(video, queries=queries, backward_tracking=True)`` with ``video`` (B, T, 3, H, W)
float 0-255 and ``queries`` (B, N, 3) rows ``(t, x, y)`` in input pixels; it returns tracks
(B, T, N, 2) in input pixels and visibility (B, T, N) (bool, or scores thresholded at 0.9).
"""

from __future__ import annotations

import numpy as np

from dynamicverse.models.adapters import local_checkpoint, require, torch_device
from dynamicverse.models.base import check_frames
from dynamicverse.reconstruction.state import Tracks

__all__ = ["CoTracker3", "grid_queries"]

INSTALL = "pip install git+https://github.com/facebookresearch/co-tracker (needs torch)"


def grid_queries(num_frames: int, height: int, width: int, grid_size: int, seed_every: int) -> np.ndarray:
    """(N, 3) float32 queries ``(t, x, y)``: a ``grid_size`` x ``grid_size`` grid of pixel centres
    (inset by half a cell) at frames 0, seed_every, 2 * seed_every, ..."""
    xs = (np.arange(grid_size) + 0.5) * (width / grid_size) - 0.5
    ys = (np.arange(grid_size) + 0.5) * (height / grid_size) - 0.5
    gx, gy = np.meshgrid(xs, ys)
    pts = np.stack([gx.ravel(), gy.ravel()], 1)
    out = [np.concatenate([np.full((len(pts), 1), t), pts], 1) for t in range(0, num_frames, seed_every)]
    return np.concatenate(out).astype(np.float32)


class CoTracker3:
    """A :class:`~dynamicverse.models.base.PointTracker` running CoTracker3 (offline).

    As in the paper, queries form a dense ``grid_size`` x ``grid_size`` grid re-seeded every
    ``seed_every`` frames and each is tracked forward and backward through the whole video.

    Args:
        checkpoint: path to ``scaled_offline.pth``; None loads ``cotracker3_offline`` via
            ``torch.hub`` (needs internet the first time).
        grid_size: grid points per side.
        seed_every: frames between seed frames.
        device: torch device (default CUDA if available).
        max_queries: queries per model call (memory bound).
        model: an already built predictor (callable as above), e.g. for tests.
    """

    def __init__(self, checkpoint=None, grid_size: int = 50, device=None, *, seed_every: int = 10, max_queries: int = 2500, model=None):
        self.grid_size = int(grid_size)
        self.seed_every = int(seed_every)
        self.max_queries = int(max_queries)
        if model is not None:
            self.model, self.device = model, None
            return
        torch = require("torch", "pip install torch", "CoTracker3")
        self.device = torch_device(device)
        if checkpoint is None:
            self.model = torch.hub.load("facebookresearch/co-tracker", "cotracker3_offline")
        else:
            path = local_checkpoint(
                checkpoint, "CoTracker3", "download scaled_offline.pth from https://huggingface.co/facebook/cotracker3"
            )
            predictor = require("cotracker.predictor", INSTALL, "CoTracker3")
            self.model = predictor.CoTrackerPredictor(checkpoint=str(path), offline=True, window_len=60)
        self.model = self.model.to(self.device).eval()

    def track(self, frames: np.ndarray) -> Tracks:
        import torch

        frames = check_frames(frames)
        T, H, W = frames.shape[:3]
        queries = grid_queries(T, H, W, self.grid_size, self.seed_every)
        video = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2)[None].float()
        if self.device is not None:
            video = video.to(self.device)
        uv_parts, vis_parts = [], []
        for a in range(0, len(queries), self.max_queries):
            q = torch.from_numpy(queries[a : a + self.max_queries])[None]
            if self.device is not None:
                q = q.to(self.device)
            with torch.no_grad():
                tracks, vis = self.model(video, queries=q, backward_tracking=True)
            uv, visible = to_tracks(tracks, vis, T)
            uv_parts.append(uv)
            vis_parts.append(visible)
        uv = np.concatenate(uv_parts) if uv_parts else np.zeros((0, T, 2), np.float32)
        visible = np.concatenate(vis_parts) if vis_parts else np.zeros((0, T), bool)
        inside = (uv[..., 0] >= 0) & (uv[..., 0] <= W - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= H - 1)
        visible &= inside & np.isfinite(uv).all(-1)
        # the query point itself is an observation at its frame
        n = np.arange(len(queries))
        t0 = queries[:, 0].astype(np.int64)
        uv[n, t0] = queries[:, 1:]
        visible[n, t0] = True
        uv[~visible] = 0.0
        return Tracks(uv, visible)


def to_tracks(tracks, visibility, num_frames: int, threshold: float = 0.9) -> tuple[np.ndarray, np.ndarray]:
    """CoTracker's (B=1, T, N, 2) tracks and (B=1, T, N[, 1]) visibility -> (N, T, 2) float32, (N, T) bool."""
    tr = tracks.detach().float().cpu().numpy() if hasattr(tracks, "detach") else np.asarray(tracks, np.float32)
    vi = visibility.detach().cpu().numpy() if hasattr(visibility, "detach") else np.asarray(visibility)
    if tr.ndim != 4 or tr.shape[0] != 1 or tr.shape[1] != num_frames or tr.shape[3] != 2:
        raise ValueError(f"expected CoTracker tracks (1, {num_frames}, N, 2), got {tr.shape}")
    vi = vi.reshape(tr.shape[:3])
    if vi.dtype != bool:
        vi = vi > threshold
    return np.ascontiguousarray(tr[0].transpose(1, 0, 2)).astype(np.float32), np.ascontiguousarray(vi[0].T)
