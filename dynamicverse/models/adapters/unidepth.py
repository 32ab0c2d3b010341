"""UniDepthV2 (Piccinelli et al. 2025): metric depth and camera intrinsics from single images.

Needs the ``unidepth`` package (not on PyPI: ``pip install
git+https://github.com/lpiccinelli-eth/UniDepth``) and its weights (a Hugging Face hub id such
as ``lpiccinelli/unidepth-v2-vitl14``, downloaded by ``UniDepthV2.from_pretrained``, or a local
directory with the saved model). The model's ``infer(rgb)`` takes a (B, 3, H, W) uint8 tensor
(it normalises and resizes itself) and returns a dict with ``"depth"`` (B, 1, H, W) z-depth in
metres, ``"intrinsics"`` (B, 3, 3) in pixels of the input (older releases: ``"K"``) and
``"confidence"`` (B, 1, H, W).
"""

from __future__ import annotations

import numpy as np

from dynamicverse.models.adapters import looks_like_path, local_checkpoint, require, torch_device
from dynamicverse.models.base import DepthPrediction, check_frames

__all__ = ["UniDepthV2"]

INSTALL = "pip install git+https://github.com/lpiccinelli-eth/UniDepth (needs torch; see its README)"


class UniDepthV2:
    """A :class:`~dynamicverse.models.base.DepthModel` running UniDepthV2 frame by frame.

    Args:
        model: hub id (default ``"lpiccinelli/unidepth-v2-vitl14"``) or local directory of a saved
            model, or an already built model object with an ``infer`` method (for tests / reuse).
        device: torch device (default: CUDA if available, else CPU).
        batch_size: frames per ``infer`` call.
        resolution_level: UniDepthV2's ``resolution_level`` (0-9; higher = more pixels), or None
            to keep the model's.

    ``predict`` returns the per-frame depth, the MEDIAN of the per-frame intrinsics (the video
    has one camera) and the confidence.
    """

    def __init__(self, model="lpiccinelli/unidepth-v2-vitl14", device=None, *, batch_size: int = 8, resolution_level=None):
        self.batch_size = int(batch_size)
        self.name = model if isinstance(model, str) else type(model).__name__
        if hasattr(model, "infer"):
            self.model = model
            self.device = None
        else:
            require("torch", "pip install torch", "UniDepthV2")
            models = require("unidepth.models", INSTALL, "UniDepthV2")
            if looks_like_path(model):
                model = str(local_checkpoint(model, "UniDepthV2", "point model= at a directory saved with save_pretrained, or a hub id"))
            self.device = torch_device(device)
            self.model = models.UniDepthV2.from_pretrained(model).to(self.device).eval()
        if resolution_level is not None:
            self.model.resolution_level = int(resolution_level)

    def predict(self, frames: np.ndarray) -> DepthPrediction:
        import torch

        frames = check_frames(frames)
        T, H, W = frames.shape[:3]
        depth = np.zeros((T, H, W), np.float32)
        conf = None
        Ks = []
        for a in range(0, T, self.batch_size):
            rgb = torch.from_numpy(np.ascontiguousarray(frames[a : a + self.batch_size])).permute(0, 3, 1, 2)
            if self.device is not None:
                rgb = rgb.to(self.device)
            with torch.no_grad():
                out = self.model.infer(rgb)
            d = _np(out["depth"]).reshape(-1, H, W)
            depth[a : a + len(d)] = d
            K = out.get("intrinsics", out.get("K"))
            if K is not None:
                Ks.append(_np(K).reshape(-1, 3, 3))
            if out.get("confidence") is not None:
                if conf is None:
                    conf = np.zeros((T, H, W), np.float32)
                conf[a : a + len(d)] = _np(out["confidence"]).reshape(-1, H, W)
        depth[~np.isfinite(depth) | (depth < 0)] = 0.0
        K = np.median(np.concatenate(Ks), axis=0).astype(np.float64) if Ks else None
        return DepthPrediction(depth=depth, K=K, confidence=conf, source=f"unidepth_v2:{self.name}")


def _np(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().float().cpu().numpy()
    return np.asarray(x, dtype=np.float32)
