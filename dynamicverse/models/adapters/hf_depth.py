"""Metric depth with Hugging Face ``transformers`` (Depth Anything V2 Metric, Depth Pro, ...).

Needs ``transformers`` (``pip install "dynamicverse[models]"``) and a METRIC depth checkpoint:
a hub id such as ``depth-anything/Depth-Anything-V2-Metric-Indoor-Large-hf`` (indoor) or
``...-Metric-Outdoor-Large-hf``, ``apple/DepthPro-hf``, or a local directory saved with
``save_pretrained`` (model + image processor). Frames go through ``AutoImageProcessor``;
the model's ``predicted_depth`` is resized back to the input size with the processor's
``post_process_depth_estimation`` (bilinear resize otherwise). Depth Anything V2 Metric and
Depth Pro predict z-depth in metres; Depth Pro also predicts the field of view, from which
the focal length (pixels of the input) gives intrinsics with the principal point at the
image centre. Models that predict relative (affine-invariant) depth are refused.
"""

from __future__ import annotations

import numpy as np

from dynamicverse.models.adapters import MODELS_EXTRA, looks_like_path, local_checkpoint, require, torch_device
from dynamicverse.models.base import DepthPrediction, check_frames

__all__ = ["TransformersDepth"]


class TransformersDepth:
    """A :class:`~dynamicverse.models.base.DepthModel` over ``transformers`` depth estimators.

    Args:
        model_id_or_path: hub id or local directory (model and image processor).
        device: torch device (default CUDA if available).
        batch_size: frames per forward pass.
        model, processor: already built model / image processor (skip loading), e.g. for tests.
    """

    def __init__(self, model_id_or_path=None, device=None, *, batch_size: int = 4, model=None, processor=None):
        self.batch_size = int(batch_size)
        self.name = str(model_id_or_path) if model_id_or_path is not None else type(model).__name__
        require("torch", "pip install torch", "TransformersDepth")
        tf = require("transformers", MODELS_EXTRA + " (or pip install transformers)", "TransformersDepth")
        self.device = torch_device(device)
        if model is None or processor is None:
            if model_id_or_path is None:
                raise ValueError("TransformersDepth needs model_id_or_path (a hub id or a local directory)")
            src = model_id_or_path
            if looks_like_path(src):
                src = str(local_checkpoint(src, "transformers depth model", "point model_id_or_path at a directory saved with save_pretrained, or a hub id"))
            processor = processor or tf.AutoImageProcessor.from_pretrained(src)
            model = model or tf.AutoModelForDepthEstimation.from_pretrained(src)
        kind = getattr(getattr(model, "config", None), "depth_estimation_type", None)
        if kind == "relative":
            raise ValueError(
                f"{self.name} predicts relative depth (depth_estimation_type='relative'); use a metric "
                "checkpoint such as depth-anything/Depth-Anything-V2-Metric-Indoor-Large-hf or apple/DepthPro-hf"
            )
        self.model = model.to(self.device).eval()
        self.processor = processor

    def predict(self, frames: np.ndarray) -> DepthPrediction:
        import torch
        import torch.nn.functional as F

        frames = check_frames(frames)
        T, H, W = frames.shape[:3]
        depth = np.zeros((T, H, W), np.float32)
        focals = []
        post = getattr(self.processor, "post_process_depth_estimation", None)
        for a in range(0, T, self.batch_size):
            batch = list(frames[a : a + self.batch_size])
            inputs = self.processor(images=batch, return_tensors="pt")
            inputs = {k: v.to(self.device) if hasattr(v, "to") else v for k, v in inputs.items()}
            with torch.no_grad():
                out = self.model(**inputs)
            if post is not None:
                results = post(out, target_sizes=[(H, W)] * len(batch))
                for k, r in enumerate(results):
                    depth[a + k] = r["predicted_depth"].detach().float().cpu().numpy().reshape(H, W)
                    f = r.get("focal_length")
                    if f is not None:
                        focals.append(float(f.detach().cpu().reshape(-1)[0]) if hasattr(f, "detach") else float(f))
            else:
                pred = out.predicted_depth
                if pred.ndim == 3:
                    pred = pred[:, None]
                pred = F.interpolate(pred.float(), size=(H, W), mode="bilinear", align_corners=False)
                depth[a : a + len(batch)] = pred[:, 0].cpu().numpy()
                fov = getattr(out, "field_of_view", None)
                if fov is not None:
                    # Depth Pro: horizontal field of view in degrees
                    for v in fov.detach().float().cpu().reshape(-1).numpy():
                        focals.append(0.5 * W / np.tan(np.deg2rad(float(v)) / 2))
        depth[~np.isfinite(depth) | (depth < 0)] = 0.0
        K = None
        if focals:
            f = float(np.median(focals))
            K = np.array([[f, 0.0, (W - 1) / 2.0], [0.0, f, (H - 1) / 2.0], [0.0, 0.0, 1.0]])
        return DepthPrediction(depth=depth, K=K, confidence=None, source=f"transformers:{self.name}")
