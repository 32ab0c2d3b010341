"""Depth videos, camera trajectories and intrinsics from whatever a user names on the command
line (``dynamicverse eval --pred/--gt``, ``dynamicverse reconstruct --depth``): a file, a folder
of per-frame files, or a dynamicverse dataset.

The reader of a file is picked by its suffix from a table (:data:`DEPTH_READERS`,
:data:`DEPTH_FRAME_READERS`, :data:`INTRINSICS_READERS`); a text trajectory's by its number of
columns (:data:`POSE_READERS`). Supporting another file type is one entry in a table:

* depth: ``.npz`` holding one (T, H, W) or (T, 1, H, W) array (or several, one named
  ``depth``/``disparity``/``pred``), ``.npy``, or one frame as ``.npy`` / ``.png`` (uint16,
  ``value / png_scale``) / Sintel ``.dpt``; a folder of per-frame files of one type, sorted
  by name.
* poses: a text trajectory of 8 columns (TUM ``timestamp tx ty tz qx qy qz qw``,
  camera-to-world) or 12 (KITTI 3x4 camera-to-world), or a folder of Sintel ``.cam`` files.
* intrinsics: ``.npy`` / ``.npz`` / text (any other suffix) with (T, 3, 3) or (3, 3)
  matrices, rows of 9 (flattened K), 4 (``fx fy cx cy``) or 2 (``fx fy``) numbers; or a folder
  of Sintel ``.cam`` files.
* any of them: a dataset (a folder with ``manifest.json``); ``scene_id`` picks the scene when
  it holds several.

A malformed file raises :class:`~dynamicverse.errors.FormatError` naming it; an input of the
wrong kind (no depth in a dataset, an unsupported suffix, frames of different sizes)
:class:`~dynamicverse.errors.EvaluationError`; a missing path ``FileNotFoundError``.
``field`` names the input in messages (e.g. ``"pred"``, ``"gt"``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dynamicverse.errors import EvaluationError, FormatError
from dynamicverse.io.formats._common import PathLike, read_png, read_text_rows


def _depth_npy(path: Path, png_scale: float, field: str) -> np.ndarray:
    arr = np.load(path, allow_pickle=False)
    if arr.ndim == 3 and arr.shape[0] == 1:
        arr = arr[0]
    return np.asarray(arr, dtype=np.float64)


def _depth_png(path: Path, png_scale: float, field: str) -> np.ndarray:
    return read_png(path, dtype=np.uint16, field=field).astype(np.float64) / png_scale


def _depth_dpt(path: Path, png_scale: float, field: str) -> np.ndarray:
    from dynamicverse.io.formats.sintel import read_dpt

    return read_dpt(path).astype(np.float64)


def _depth_npz(path: Path, png_scale: float, field: str) -> np.ndarray:
    with np.load(path, allow_pickle=False) as z:
        keys = list(z.files)
        key = keys[0] if len(keys) == 1 else next((k for k in ("depth", "disparity", "pred") if k in keys), None)
        if key is None:
            raise FormatError(f"several arrays {keys}; expected one, or one named depth/disparity", file=str(path))
        return np.asarray(z[key], dtype=np.float64)


#: Suffix -> reader of one depth frame (or, for ``.npy``, possibly a whole video): ``(path, png_scale, field) -> array``, metres.
DEPTH_FRAME_READERS = {".npy": _depth_npy, ".png": _depth_png, ".dpt": _depth_dpt}
#: Suffix -> reader of a depth file given on its own: the frame readers and ``.npz`` videos.
DEPTH_READERS = {".npz": _depth_npz, **DEPTH_FRAME_READERS}


def read_depth_video(path: PathLike, png_scale: float, field: str, scene_id: str | None = None) -> np.ndarray:
    """(T, H, W) float64 depth in metres from a dataset, a depth file or a folder of per-frame
    files (see the module docstring); PNG values are divided by ``png_scale``."""
    scene = dataset_scene(path, scene_id, field)
    if scene is not None:
        if "depth" not in scene.info.modalities:
            raise EvaluationError("the dataset's scene has no depth", file=str(path), scene=scene.info.id, field=field)
        return np.stack([scene.frame(i, ["depth"]).depth for i in range(len(scene))])
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such file or folder")
    if p.is_dir():
        return _depth_folder(p, png_scale, field)
    reader = DEPTH_READERS.get(p.suffix.lower())
    if reader is None:
        raise EvaluationError(f"unsupported depth input {p.suffix.lower()!r} (expected .npz, .npy, .png, .dpt or a folder)", file=str(p))
    arr = reader(p, png_scale, field)
    if arr.ndim == 4 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3:
        raise EvaluationError(f"expected a (T, H, W) depth array, got shape {arr.shape}", file=str(p), field=field)
    return arr


def _depth_folder(p: Path, png_scale: float, field: str) -> np.ndarray:
    """A folder of per-frame depth files of one type, sorted by name."""
    files = sorted(f for f in p.iterdir() if f.suffix.lower() in DEPTH_FRAME_READERS)
    if not files:
        raise EvaluationError("folder holds no .npy, .png or .dpt depth files", file=str(p), field=field)
    kinds = {f.suffix.lower() for f in files}
    if len(kinds) > 1:
        raise EvaluationError(f"folder mixes depth file types {sorted(kinds)}", file=str(p), field=field)
    frames = [DEPTH_FRAME_READERS[f.suffix.lower()](f, png_scale, field) for f in files]
    bad = next((f for f, fr in zip(files, frames) if fr.ndim != 2), None)
    if bad is not None:
        raise FormatError("expected one (H, W) depth frame per file", file=str(bad), field=field)
    shapes = {fr.shape for fr in frames}
    if len(shapes) > 1:
        raise EvaluationError(f"frames differ in size: {sorted(shapes)}", file=str(p), field=field)
    return np.stack(frames)


def _tum_poses(path: Path):
    from dynamicverse.io.formats.tum import read_tum_trajectory

    timestamps, cam2world = read_tum_trajectory(path)
    return cam2world, timestamps


def _kitti_poses(path: Path):
    from dynamicverse.io.formats.kitti import read_kitti_poses

    return read_kitti_poses(path), None


#: Columns of a text trajectory -> its reader: ``path -> (cam2world (N, 4, 4), timestamps (N,) or None)``.
POSE_READERS = {8: _tum_poses, 12: _kitti_poses}


def read_poses(path: PathLike, field: str, scene_id: str | None = None):
    """``(cam2world (N, 4, 4), timestamps (N,) or None)`` from a TUM/KITTI file, a ``.cam`` folder or a dataset."""
    from dynamicverse.io.formats.sintel import read_sintel_sequence_cameras

    scene = dataset_scene(path, scene_id, field)
    if scene is not None:
        _, cam2world, timestamps = scene.cameras()
        return cam2world, timestamps
    p = Path(path)
    if p.is_dir():
        return read_sintel_sequence_cameras(p)[1], None
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such file or folder")
    rows = read_text_rows(p, tuple(POSE_READERS), field="poses")
    if not rows:
        raise FormatError("no poses in file", file=str(p), field="poses")
    return POSE_READERS[len(rows[0])](p)


def _intrinsics_npy(path: Path) -> np.ndarray:
    return np.load(path, allow_pickle=False)


def _intrinsics_npz(path: Path) -> np.ndarray:
    with np.load(path, allow_pickle=False) as z:
        keys = list(z.files)
        key = keys[0] if len(keys) == 1 else next((k for k in ("K", "intrinsics") if k in keys), None)
        if key is None:
            raise FormatError(f"several arrays {keys}; expected one, or one named K/intrinsics", file=str(path))
        return z[key]


def _intrinsics_text(path: Path) -> np.ndarray:
    try:
        return np.loadtxt(path, ndmin=2)
    except ValueError as err:
        raise FormatError(f"not a numeric table: {err}", file=str(path)) from None


#: Suffix -> reader of an intrinsics file's array, as stored (any other suffix is read as text).
INTRINSICS_READERS = {".npy": _intrinsics_npy, ".npz": _intrinsics_npz, ".txt": _intrinsics_text}


def read_intrinsics(path: PathLike, field: str, scene_id: str | None = None) -> np.ndarray:
    """Intrinsics from a file, a ``.cam`` folder or a dataset: (T, 3, 3) or (3, 3) matrices,
    or (T, 2) / (2,) focal lengths ``fx fy`` (see the module docstring)."""
    from dynamicverse.io.formats.sintel import read_sintel_sequence_cameras

    scene = dataset_scene(path, scene_id, field)
    if scene is not None:
        return scene.cameras()[0]
    p = Path(path)
    if p.is_dir():
        return read_sintel_sequence_cameras(p)[0]
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such file or folder")
    suffix = p.suffix.lower()
    arr = np.asarray(INTRINSICS_READERS.get(suffix, _intrinsics_text)(p), dtype=np.float64)
    binary = suffix in (".npy", ".npz")
    if arr.ndim == 2 and arr.shape == (3, 3) and not binary and arr[2, 2] == 1 and arr[2, 0] == 0:
        return arr  # one 3x3 matrix written as three text rows
    if arr.ndim == 2 and arr.shape[1] == 9:
        return arr.reshape(-1, 3, 3)
    if arr.ndim == 2 and arr.shape[1] == 4:
        return arr[:, :2]
    if (arr.ndim in (1, 2) and arr.shape[-1] == 2) or (arr.ndim in (2, 3) and arr.shape[-2:] == (3, 3)):
        return arr
    raise FormatError(f"cannot read intrinsics of shape {arr.shape}", file=str(p))


def dataset_scene(path: PathLike, scene_id: str | None, field: str):
    """The scene's :class:`~dynamicverse.io.reader.SceneHandle` when ``path`` is a dynamicverse
    dataset (a folder with ``manifest.json``), else ``None``."""
    from dynamicverse.io.reader import open_dataset

    if not (Path(path) / "manifest.json").is_file():
        return None
    ds = open_dataset(path)
    if scene_id is None:
        if len(ds) != 1:
            raise EvaluationError(f"dataset holds {len(ds)} scenes; pick one with --scene", file=str(path), field=field)
        scene_id = ds.scene_ids[0]
    if scene_id not in ds.scene_ids:
        raise EvaluationError(f"no scene {scene_id!r} in the dataset", file=str(path), field=field)
    return ds.scene(scene_id)
