"""One helper to validate tensor shapes, used by every geometry function."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from dynamicverse.errors import GeometryError


def check_shape(x: torch.Tensor, spec: Sequence[str | int], name: str) -> None:
    """Raise :class:`GeometryError` unless ``x.shape`` ends with ``spec``.

    ``spec`` lists the trailing dimensions: an int must match exactly, a string is a free
    size (repeated names must agree). A leading ``"..."`` admits any batch dimensions.

    >>> check_shape(torch.zeros(2, 4, 4), ["...", 4, 4], "cam2world")
    >>> check_shape(torch.zeros(3, 3), ["...", 4, 4], "cam2world")
    Traceback (most recent call last):
    ...
    dynamicverse.errors.GeometryError: field=cam2world: expected shape (..., 4, 4), got (3, 3)
    """
    if not isinstance(x, torch.Tensor):
        raise GeometryError(f"expected a torch.Tensor, got {type(x).__name__}", field=name)
    batched = len(spec) > 0 and spec[0] == "..."
    dims = list(spec[1:] if batched else spec)
    shape = tuple(x.shape)
    expected = "(" + ", ".join(str(d) for d in spec) + ")"
    ok = len(shape) >= len(dims) if batched else len(shape) == len(dims)
    named: dict[str, int] = {}
    if ok:
        for want, got in zip(dims, shape[len(shape) - len(dims):]):
            if isinstance(want, int):
                ok = ok and want == got
            else:
                ok = ok and named.setdefault(want, got) == got
    if not ok:
        raise GeometryError(f"expected shape {expected}, got {shape}", field=name)
