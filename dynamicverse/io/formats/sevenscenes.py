"""Microsoft 7-Scenes (RGB-D relocalisation dataset).

A sequence folder (``<scene>/seq-XX/``) holds, per frame ``XXXXXX`` (zero-padded to 6 digits):

* ``frame-XXXXXX.color.png`` (some redistributions ``.jpg``): 640x480 8-bit colour image.
* ``frame-XXXXXX.depth.png``: 640x480 uint16 depth in millimetres; 65535 (and 0) = invalid.
  The depth is from the Kinect depth camera and is not registered to the colour image.
* ``frame-XXXXXX.pose.txt``: a 4x4 camera-to-world matrix as text (4 rows of 4 numbers), metres.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from dynamicverse.errors import FormatError
from dynamicverse.io.formats._common import PathLike, check_rigid, parse_floats, read_depth_png, read_text_rows

#: PNG value per metre of 7-Scenes depth maps.
SEVENSCENES_DEPTH_SCALE = 1000.0
#: Stored value marking a pixel without depth.
SEVENSCENES_INVALID_DEPTH = 65535

_FRAME = re.compile(r"^frame-(\d+)\.pose\.txt$")


def read_7scenes_depth(path: PathLike) -> np.ndarray:
    """Read a ``frame-XXXXXX.depth.png``: (H, W) float32 metres, 0 where invalid (stored 0 or 65535)."""
    return read_depth_png(path, SEVENSCENES_DEPTH_SCALE, invalid=SEVENSCENES_INVALID_DEPTH)


def read_7scenes_pose(path: PathLike) -> np.ndarray:
    """Read a ``frame-XXXXXX.pose.txt``: (4, 4) float64 cam2world, metres.

    Raises:
        FormatError: not 4 rows of 4 numbers, or not a rigid transform.
    """
    rows = read_text_rows(path, 4, field="pose")
    if len(rows) != 4:
        raise FormatError(f"expected 4 rows of 4 numbers, got {len(rows)} rows", file=str(path), field="pose")
    T = parse_floats(rows, path, field="pose").reshape(1, 4, 4)
    # 7-Scenes poses come from KinectFusion and are orthonormal to about 1e-3 only.
    check_rigid(T, path, field="pose", tol=1e-2)
    return T[0]


def read_7scenes_color(path: PathLike) -> np.ndarray:
    """Read a colour frame: (H, W, 3) uint8 RGB."""
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        if not Path(path).is_file():
            raise FileNotFoundError(f"{path}: no such file")
        raise FormatError("file does not decode as an image", file=str(path), field="color")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def list_7scenes_frames(folder: PathLike) -> list[int]:
    """Frame numbers of a sequence folder (those with a ``.pose.txt``), sorted."""
    frames = [int(m.group(1)) for p in Path(folder).iterdir() if (m := _FRAME.match(p.name))]
    if not frames:
        raise FileNotFoundError(f"{folder}: no frame-XXXXXX.pose.txt files")
    return sorted(frames)


def sevenscenes_frame_paths(folder: PathLike, frame: int) -> dict[str, Path]:
    """Paths of frame ``frame``: keys ``color`` (``.png``, else ``.jpg``), ``depth`` and ``pose``."""
    stem = Path(folder) / f"frame-{frame:06d}"
    color = stem.with_name(stem.name + ".color.png")
    if not color.exists():
        color = stem.with_name(stem.name + ".color.jpg")
    return {
        "color": color,
        "depth": stem.with_name(stem.name + ".depth.png"),
        "pose": stem.with_name(stem.name + ".pose.txt"),
    }


def read_7scenes_sequence(folder: PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read all poses and depth maps of a sequence folder.

    Returns:
        ``(depth, cam2world)``: (T, H, W) float32 metres (0 = invalid) and (T, 4, 4) float64.
    """
    frames = list_7scenes_frames(folder)
    paths = [sevenscenes_frame_paths(folder, i) for i in frames]
    poses = np.stack([read_7scenes_pose(p["pose"]) for p in paths])
    depth = np.stack([read_7scenes_depth(p["depth"]) for p in paths])
    return depth, poses
