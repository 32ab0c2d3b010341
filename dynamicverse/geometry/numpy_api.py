"""The geometry core's torch functions called on numpy arrays (the one numpy wrapper).

The geometry core (:mod:`dynamicverse.geometry`) works on torch tensors so that the same
code runs batched, on the GPU and under autograd. Code that holds numpy arrays (builders,
box fitting, visualisation) calls it through :func:`call_numpy` instead of converting by hand:

>>> from dynamicverse.geometry.numpy_api import call_numpy
>>> from dynamicverse.geometry import quaternion_wxyz_to_matrix
>>> call_numpy(quaternion_wxyz_to_matrix, [1.0, 0.0, 0.0, 0.0]).shape
(3, 3)

This module imports neither torch nor the geometry core until it is called, so a module that
imports it at the top stays cheap to import.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

__all__ = ["call_numpy"]


def call_numpy(function: Callable, *arrays, **options) -> np.ndarray:
    """``function(*tensors, **options)`` with every positional argument as a float64 tensor.

    Args:
        function: a geometry function taking and returning torch tensors (shapes, frames and
            units are the function's own; see its docstring).
        arrays: array-likes, converted with ``np.asarray(..., dtype=float64)``.
        options: keyword arguments passed through unchanged.

    Returns:
        The function's result as a float64 numpy array.
    """
    import torch

    tensors = [torch.as_tensor(np.asarray(a, dtype=np.float64)) for a in arrays]
    return np.asarray(function(*tensors, **options).numpy(), dtype=np.float64)
