"""MPI-Sintel ground truth: ``.dpt`` depth, ``.cam`` cameras and ``.flo`` optical flow.

All three are little-endian binary files that start with the float32 tag ``202021.25``
(the bytes ``PIEH``), as written by the Sintel SDK (``sintel_io.py``):

* ``.dpt``: tag, int32 width, int32 height, then ``width * height`` float32 depths, row-major.
  Depth is z-depth (distance along the optical axis) in Sintel's scene units (treated as metres).
* ``.cam``: tag, then 9 float64 (the 3x3 intrinsics ``M``, row-major), then 12 float64 (the 3x4
  extrinsics ``N = [R | t]``, row-major) mapping *world to camera* (``x = M N X``), 172 bytes in all.
  Sintel cameras follow the OpenCV axes (x right, y down, z forward).
* ``.flo``: tag, int32 width, int32 height, then ``width * height * 2`` float32, interleaved
  ``(u, v)`` per pixel, row-major, in pixels (``u`` along columns, ``v`` along rows).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dynamicverse.errors import FormatError
from dynamicverse.io.formats._common import PathLike, read_bytes

#: The float32 magic number at the start of every Sintel binary file.
SINTEL_TAG = 202021.25
_HEADER = np.dtype([("tag", "<f4"), ("width", "<i4"), ("height", "<i4")])
_MAX_SIDE = 1 << 16
_CAM_BYTES = 4 + 9 * 8 + 12 * 8


def _check_tag(raw: bytes, path: PathLike, field: str) -> None:
    if len(raw) < 4:
        raise FormatError(f"file truncated: {len(raw)} bytes, no header", file=str(path), field=field)
    tag = float(np.frombuffer(raw[:4], dtype="<f4")[0])
    if tag != SINTEL_TAG:
        raise FormatError(
            f"wrong magic number {tag!r} (expected {SINTEL_TAG}; big-endian file or not a Sintel file?)",
            file=str(path),
            field=field,
        )


def _read_grid(path: PathLike, channels: int, field: str) -> np.ndarray:
    raw = read_bytes(path)
    _check_tag(raw, path, field)
    if len(raw) < _HEADER.itemsize:
        raise FormatError(f"file truncated: {len(raw)} bytes, header needs 12", file=str(path), field=field)
    header = np.frombuffer(raw[: _HEADER.itemsize], dtype=_HEADER)[0]
    width, height = int(header["width"]), int(header["height"])
    if not (0 < width < _MAX_SIDE and 0 < height < _MAX_SIDE):
        raise FormatError(f"implausible image size {width}x{height} in header", file=str(path), field=field)
    expected = _HEADER.itemsize + 4 * width * height * channels
    if len(raw) != expected:
        kind = "truncated" if len(raw) < expected else "has trailing bytes"
        raise FormatError(
            f"size mismatch: file {kind}: {len(raw)} bytes, header {width}x{height}x{channels} needs {expected}",
            file=str(path),
            field=field,
        )
    data = np.frombuffer(raw, dtype="<f4", offset=_HEADER.itemsize).astype(np.float32)
    shape = (height, width) if channels == 1 else (height, width, channels)
    return data.reshape(shape)


def _write_grid(path: PathLike, data: np.ndarray) -> None:
    height, width = data.shape[:2]
    header = np.array([(SINTEL_TAG, width, height)], dtype=_HEADER)
    with open(path, "wb") as f:
        f.write(header.tobytes())
        f.write(np.ascontiguousarray(data, dtype="<f4").tobytes())


def read_dpt(path: PathLike) -> np.ndarray:
    """Read a Sintel ``.dpt`` depth map.

    Returns:
        (H, W) float32 z-depth in metres (Sintel units), as stored.

    Raises:
        FormatError: wrong magic, implausible size, or byte count not matching the header.
    """
    return _read_grid(path, 1, "depth")


def write_dpt(path: PathLike, depth: np.ndarray) -> None:
    """Write an (H, W) depth map (metres) as a Sintel ``.dpt`` file."""
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise FormatError(f"expected an (H, W) depth map, got shape {depth.shape}", file=str(path), field="depth")
    _write_grid(path, depth)


def read_flo(path: PathLike) -> np.ndarray:
    """Read a Middlebury/Sintel ``.flo`` optical-flow file.

    Returns:
        (H, W, 2) float32 flow in pixels: ``[..., 0]`` = horizontal (``u``), ``[..., 1]`` = vertical (``v``).

    Raises:
        FormatError: wrong magic, implausible size, or byte count not matching the header.
    """
    return _read_grid(path, 2, "flow")


def write_flo(path: PathLike, flow: np.ndarray) -> None:
    """Write an (H, W, 2) flow field (pixels) as a ``.flo`` file."""
    flow = np.asarray(flow)
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise FormatError(f"expected an (H, W, 2) flow field, got shape {flow.shape}", file=str(path), field="flow")
    _write_grid(path, flow)


def read_cam(path: PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a Sintel ``.cam`` file as stored.

    Returns:
        ``(K, world2cam)``: (3, 3) float64 intrinsics in pixels and (3, 4) float64 ``[R | t]``
        mapping world points to camera points (metres). Use :func:`read_sintel_camera` for
        ``cam2world``.

    Raises:
        FormatError: wrong magic or a file size other than 172 bytes.
    """
    raw = read_bytes(path)
    _check_tag(raw, path, "camera")
    if len(raw) != _CAM_BYTES:
        kind = "truncated" if len(raw) < _CAM_BYTES else "has trailing bytes"
        raise FormatError(
            f"size mismatch: file {kind}: {len(raw)} bytes, a .cam file has {_CAM_BYTES}",
            file=str(path),
            field="camera",
        )
    values = np.frombuffer(raw, dtype="<f8", offset=4).astype(np.float64)
    K = values[:9].reshape(3, 3).copy()
    world2cam = values[9:].reshape(3, 4).copy()
    if not np.isfinite(values).all():
        raise FormatError("non-finite camera values", file=str(path), field="camera")
    return K, world2cam


def write_cam(path: PathLike, K: np.ndarray, world2cam: np.ndarray) -> None:
    """Write a Sintel ``.cam`` file from (3, 3) intrinsics and (3, 4) or (4, 4) world-to-camera extrinsics."""
    K = np.asarray(K, dtype=np.float64)
    world2cam = np.asarray(world2cam, dtype=np.float64)[:3, :4]
    with open(path, "wb") as f:
        f.write(np.array([SINTEL_TAG], dtype="<f4").tobytes())
        f.write(K.astype("<f8").tobytes())
        f.write(np.ascontiguousarray(world2cam).astype("<f8").tobytes())


def sintel_world2cam_to_cam2world(world2cam: np.ndarray) -> np.ndarray:
    """Convert Sintel's (3, 4) world-to-camera ``[R | t]`` into a (4, 4) ``cam2world``.

    Both are in the OpenCV axes, so this is the rigid inverse ``[R^T | -R^T t]``.
    Accepts (..., 3, 4) or (..., 4, 4); returns (..., 4, 4) float64.
    """
    E = np.asarray(world2cam, dtype=np.float64)
    R = E[..., :3, :3]
    t = E[..., :3, 3]
    out = np.zeros(E.shape[:-2] + (4, 4))
    out[..., :3, :3] = np.swapaxes(R, -1, -2)
    out[..., :3, 3] = -np.einsum("...ji,...j->...i", R, t)
    out[..., 3, 3] = 1.0
    return out


def read_sintel_camera(path: PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a ``.cam`` file into the library's conventions.

    Returns:
        ``(K, cam2world)``: (3, 3) intrinsics in pixels and (4, 4) float64 camera-to-world (metres).
    """
    K, world2cam = read_cam(path)
    return K, sintel_world2cam_to_cam2world(world2cam)


def read_sintel_sequence_cameras(folder: PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read every ``frame_XXXX.cam`` of one sequence folder (e.g. ``camdata_left/alley_2``), sorted by name.

    Returns:
        ``(K, cam2world)``: (T, 3, 3) intrinsics and (T, 4, 4) cam2world.
    """
    files = sorted(Path(folder).glob("*.cam"))
    if not files:
        raise FileNotFoundError(f"{folder}: no .cam files")
    pairs = [read_sintel_camera(f) for f in files]
    return np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])
