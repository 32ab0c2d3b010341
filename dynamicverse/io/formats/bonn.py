"""Bonn RGB-D Dynamic dataset (https://www.ipb.uni-bonn.de/data/rgbd-dynamic-dataset/).

The sequences (``rgbd_bonn_<name>/``) use the TUM RGB-D layout: ``rgb.txt``, ``depth.txt``,
``groundtruth.txt`` (``timestamp tx ty tz qx qy qz qw``, camera-to-world, metres, quaternion
scalar-last) and uint16 depth PNGs with ``depth_m = value / 5000`` (0 = invalid). The readers
are those of :mod:`dynamicverse.io.formats.tum` under Bonn names.

Note: the Bonn ground-truth poses come from a motion-capture system; the dataset page
documents a fixed transform between the tracked marker frame and the camera. Trajectory
metrics after Sim(3)/SE(3) alignment of positions do not remove that offset exactly; the
published video-pose evaluations use ``groundtruth.txt`` as is, and so does this module.
"""

from __future__ import annotations

import numpy as np

from dynamicverse.io.formats._common import PathLike
from dynamicverse.io.formats.tum import (
    TUM_DEPTH_SCALE,
    TUM_MAX_DIFFERENCE,
    TumSequence,
    read_tum_depth,
    read_tum_sequence,
    read_tum_trajectory,
)

#: PNG value per metre of Bonn depth maps (as TUM).
BONN_DEPTH_SCALE = TUM_DEPTH_SCALE


def read_bonn_depth(path: PathLike) -> np.ndarray:
    """Read a Bonn depth PNG: (H, W) float32 metres (``value / 5000``), 0 = invalid."""
    return read_tum_depth(path)


def read_bonn_trajectory(path: PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a Bonn ``groundtruth.txt``: ``(timestamps (N,) s, cam2world (N, 4, 4))``."""
    return read_tum_trajectory(path)


def read_bonn_sequence(
    root: PathLike, *, max_difference: float = TUM_MAX_DIFFERENCE, with_depth: bool = True
) -> TumSequence:
    """Read a Bonn sequence folder; see :func:`dynamicverse.io.formats.tum.read_tum_sequence`."""
    return read_tum_sequence(root, max_difference=max_difference, with_depth=with_depth)
