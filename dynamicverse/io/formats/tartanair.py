"""TartanAir (https://theairlab.org/tartanair-dataset/) ground truth.

* ``pose_left.txt``: one line per frame, ``tx ty tz qx qy qz qw`` (7 numbers, no timestamp),
  the camera-to-world pose in NED axes: the camera body frame is x forward, y right, z down,
  and so is the world frame. :func:`tartanair_ned_to_opencv` re-expresses both frames in the
  OpenCV axes (x right, y down, z forward), as the TartanAir tools' ``ned2cam`` does.
* ``depth_left/XXXXXX_left_depth.npy``: (480, 640) float32 z-depth in metres.
* Intrinsics are fixed: fx = fy = 320, cx = 320, cy = 240 (640x480 images).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dynamicverse.errors import FormatError
from dynamicverse.geometry.numpy_api import call_numpy
from dynamicverse.io.formats._common import PathLike, parse_floats, read_text_rows
from dynamicverse.io.formats.tum import poses_from_tum_rows

#: TartanAir pinhole intrinsics (pixels) of its 640x480 images.
TARTANAIR_K = np.array([[320.0, 0.0, 320.0], [0.0, 320.0, 240.0], [0.0, 0.0, 1.0]])

def tartanair_ned_to_opencv(cam2world_ned: np.ndarray) -> np.ndarray:
    """Convert TartanAir NED camera-to-world poses (camera and world frames NED) to OpenCV.

    :func:`dynamicverse.geometry.conventions.ned_to_opencv_cam2world` (``world="opencv"``)
    called on numpy arrays (:func:`~dynamicverse.geometry.numpy_api.call_numpy`): with ``M`` the matrix whose columns are the OpenCV axes in NED
    coordinates, the result is ``diag(M^T, 1) @ T_ned @ diag(M, 1)``; the camera frame becomes
    x right / y down / z forward and the world is re-expressed the same way (x east, y down,
    z north), as TartanAir's own ``ned2cam``.

    Args:
        cam2world_ned: (..., 4, 4) rigid transforms, metres.

    Returns:
        (..., 4, 4) float64 cam2world in OpenCV axes, metres.
    """
    from dynamicverse.geometry.conventions import ned_to_opencv_cam2world

    return call_numpy(ned_to_opencv_cam2world, cam2world_ned, world="opencv")


def read_tartanair_poses(path: PathLike) -> np.ndarray:
    """Read ``pose_left.txt`` / ``pose_right.txt``.

    Returns:
        (N, 4, 4) float64 cam2world in the OpenCV convention (see :func:`tartanair_ned_to_opencv`).

    Raises:
        FormatError: a line without 7 numbers, a non-number, or a zero quaternion.
    """
    rows = read_text_rows(path, 7, field="poses")
    if not rows:
        raise FormatError("no poses in file", file=str(path), field="poses")
    return tartanair_ned_to_opencv(poses_from_tum_rows(parse_floats(rows, path, field="poses"), path))


def read_tartanair_depth(path: PathLike) -> np.ndarray:
    """Read a ``*_depth.npy``: (H, W) float32 z-depth in metres; non-finite or negative values become 0.

    Raises:
        FormatError: the file is not a 2-D float ``.npy`` array.
    """
    try:
        depth = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise
    except (ValueError, OSError, EOFError) as err:
        raise FormatError(f"not a readable .npy array: {err}", file=str(path), field="depth") from None
    if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.floating):
        raise FormatError(
            f"expected an (H, W) float array, got {depth.dtype} {depth.shape}", file=str(path), field="depth"
        )
    depth = depth.astype(np.float32)
    depth[~np.isfinite(depth) | (depth < 0)] = 0.0
    return depth


def read_tartanair_sequence(folder: PathLike, camera: str = "left") -> tuple[np.ndarray, np.ndarray]:
    """Read ``pose_<camera>.txt`` and ``depth_<camera>/*.npy`` of a trajectory folder (e.g. ``P000``).

    Returns:
        ``(depth, cam2world)``: (T, H, W) float32 metres and (T, 4, 4) float64 OpenCV cam2world.
    """
    folder = Path(folder)
    poses = read_tartanair_poses(folder / f"pose_{camera}.txt")
    files = sorted((folder / f"depth_{camera}").glob("*.npy"))
    if len(files) != len(poses):
        raise FormatError(
            f"{len(files)} depth files but {len(poses)} poses", file=str(folder / f"pose_{camera}.txt")
        )
    return np.stack([read_tartanair_depth(f) for f in files]), poses
