"""KITTI ground truth: depth PNGs (depth benchmark) and odometry pose files.

* Depth (``proj_depth/groundtruth/image_02/XXXXXXXXXX.png``, KITTI depth devkit): single-channel
  uint16 PNG, ``depth_m = value / 256``, value 0 = no measurement.
* Poses (odometry ``poses/XX.txt``): one line per frame, 12 numbers, the row-major 3x4 ``[R | t]``
  of the left camera in the coordinate frame of the first camera, i.e. *camera-to-world*
  with the first camera as world, OpenCV axes, metres.
"""

from __future__ import annotations

import numpy as np

from dynamicverse.errors import FormatError
from dynamicverse.io.formats._common import (
    PathLike,
    parse_floats,
    read_depth_png,
    read_text_rows,
    rigid_from_rows,
    write_depth_png,
)

#: PNG value per metre of KITTI depth maps.
KITTI_DEPTH_SCALE = 256.0


def read_kitti_depth(path: PathLike) -> np.ndarray:
    """Read a KITTI depth PNG.

    Returns:
        (H, W) float32 z-depth in metres, 0 where there is no measurement.

    Raises:
        FormatError: not a single-channel 16-bit PNG.
    """
    return read_depth_png(path, KITTI_DEPTH_SCALE)


def write_kitti_depth(path: PathLike, depth: np.ndarray) -> None:
    """Write (H, W) depth in metres as a KITTI uint16 PNG (rounded to 1/256 m, 0 = invalid, max 255.99 m)."""
    write_depth_png(path, depth, KITTI_DEPTH_SCALE)


def read_kitti_poses(path: PathLike) -> np.ndarray:
    """Read a KITTI odometry pose file.

    Returns:
        (N, 4, 4) float64 cam2world (world = first camera frame), metres.

    Raises:
        FormatError: a line without 12 numbers, a non-number, or a non-rigid pose.
    """
    rows = read_text_rows(path, 12, field="poses")
    if not rows:
        raise FormatError("no poses in file", file=str(path), field="poses")
    return rigid_from_rows(parse_floats(rows, path, field="poses"), path, field="poses")


def write_kitti_poses(path: PathLike, cam2world: np.ndarray) -> None:
    """Write (N, 4, 4) cam2world poses as a KITTI pose file (12 numbers per line)."""
    T = np.asarray(cam2world, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise FormatError(f"expected (N, 4, 4) poses, got shape {T.shape}", file=str(path), field="poses")
    with open(path, "w", encoding="utf-8") as f:
        for pose in T:
            f.write(" ".join(f"{v:.12e}" for v in pose[:3, :4].reshape(-1)) + "\n")
