"""What every part of a synthetic scene shares: its random streams and one argument check."""

from __future__ import annotations

import numpy as np

from dynamicverse.errors import GeometryError

# Random streams: one independent generator per part, so e.g. the camera path does not
# change when the number of objects does.
STREAM_CAMERA, STREAM_LAYOUT, STREAM_OBJECTS, STREAM_TEXTURE = 1, 2, 3, 4


def random_stream(seed: int, stream: int) -> np.random.Generator:
    """The generator of part ``stream`` of the scene of ``seed`` (``seed`` taken modulo 2**32)."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, stream])


def check_positive_int(value, name: str) -> None:
    """Raise :class:`GeometryError` (naming ``name``) unless ``value`` is a positive int (not a bool)."""
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value <= 0:
        raise GeometryError(f"expected a positive int, got {value!r}", field=name)
