"""Shared input handling of the metric modules.

Importing it (and the metric modules) does not import torch; tensors are recognised only
when torch is already loaded, which it must be for a tensor to exist.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

from dynamicverse.errors import EvaluationError


def to_numpy(x: Any, dtype: Any = np.float64) -> np.ndarray:
    """``x`` as a numpy array of ``dtype`` (``None``: keep its dtype).

    Args:
        x: a numpy array, a torch tensor (any device; detached and copied to the CPU) or
            anything ``np.asarray`` accepts. Shape and units are kept.

    Returns:
        numpy array of ``x``'s shape.
    """
    torch = sys.modules.get("torch")
    if torch is not None and isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=dtype)


def as_video(x: Any, name: str, dtype: Any = np.float64) -> np.ndarray:
    """A depth (or disparity) map or video as a (T, H, W) numpy array of ``dtype``.

    Args:
        x: (H, W) one frame (becomes T = 1) or (T, H, W) frames, numpy or torch.
        name: the argument's name for the error (``field``).
        dtype: see :func:`to_numpy`.

    Raises:
        EvaluationError: ``x`` is neither 2-D nor 3-D.
    """
    arr = to_numpy(x, dtype)
    if arr.ndim not in (2, 3):
        raise EvaluationError(f"expected an (H, W) or (T, H, W) array, got shape {arr.shape}", field=name)
    return arr if arr.ndim == 3 else arr[None]
