"""TUM RGB-D ground truth: file lists, trajectories, depth PNGs and timestamp association.

Layout of a sequence folder (https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats):

* ``rgb.txt`` / ``depth.txt``: ``timestamp filename`` per line (filename relative to the folder).
* ``groundtruth.txt``: ``timestamp tx ty tz qx qy qz qw`` per line: the pose of the (colour)
  camera's optical centre in the motion-capture world frame, i.e. *camera-to-world*, metres,
  Hamilton quaternion stored scalar-last. The camera axes are the optical (OpenCV) axes.
* ``depth/*.png``: uint16 PNG, ``depth_m = value / 5000``, 0 = no measurement.

Lines starting with ``#`` are comments. Timestamps are seconds (float64). The library keeps
quaternions ``wxyz``; :func:`tum_quaternion_to_wxyz` / :func:`wxyz_to_tum_quaternion` convert at
the file boundary.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dynamicverse.errors import FormatError
from dynamicverse.io.formats._common import PathLike, parse_floats, read_depth_png, read_text_rows, write_depth_png

#: PNG value per metre of TUM RGB-D (and Bonn) depth maps.
TUM_DEPTH_SCALE = 5000.0
#: Default maximum timestamp difference (s) for association, as TUM's ``associate.py``.
TUM_MAX_DIFFERENCE = 0.02


def tum_quaternion_to_wxyz(q_xyzw: np.ndarray) -> np.ndarray:
    """Reorder quaternions from the TUM file order ``qx qy qz qw`` to ``wxyz``: (..., 4) -> (..., 4)."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    return np.concatenate([q[..., 3:4], q[..., 0:3]], axis=-1)


def wxyz_to_tum_quaternion(q_wxyz: np.ndarray) -> np.ndarray:
    """Reorder quaternions from ``wxyz`` to the TUM file order ``qx qy qz qw``: (..., 4) -> (..., 4)."""
    q = np.asarray(q_wxyz, dtype=np.float64)
    return np.concatenate([q[..., 1:4], q[..., 0:1]], axis=-1)


def _quat_wxyz_to_matrix(q_wxyz: np.ndarray) -> np.ndarray:
    import torch

    from dynamicverse.geometry.rotations import quaternion_wxyz_to_matrix

    R = quaternion_wxyz_to_matrix(torch.as_tensor(q_wxyz, dtype=torch.float64))
    return np.asarray(R.detach().cpu().numpy() if isinstance(R, torch.Tensor) else R, dtype=np.float64)


def _matrix_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    import torch

    from dynamicverse.geometry.rotations import matrix_to_quaternion_wxyz

    q = matrix_to_quaternion_wxyz(torch.as_tensor(R, dtype=torch.float64))
    return np.asarray(q.detach().cpu().numpy() if isinstance(q, torch.Tensor) else q, dtype=np.float64)


def poses_from_tum_rows(values: np.ndarray, path: PathLike | None = None) -> np.ndarray:
    """Turn (N, 7) rows ``tx ty tz qx qy qz qw`` into (N, 4, 4) float64 cam2world.

    Quaternions are normalised; a zero-norm quaternion raises :class:`FormatError`.
    """
    values = np.asarray(values, dtype=np.float64)
    q = tum_quaternion_to_wxyz(values[:, 3:7])
    norm = np.linalg.norm(q, axis=-1)
    bad = np.flatnonzero(~(norm > 1e-8))
    if bad.size:
        raise FormatError(
            "zero-norm quaternion", file=None if path is None else str(path), frame=int(bad[0]), field="trajectory"
        )
    T = np.tile(np.eye(4), (len(values), 1, 1))
    if len(values):
        T[:, :3, :3] = _quat_wxyz_to_matrix(q / norm[:, None])
    T[:, :3, 3] = values[:, :3]
    return T


def read_tum_trajectory(path: PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory (``groundtruth.txt`` or an estimate in the same format).

    Returns:
        ``(timestamps, cam2world)``: (N,) float64 seconds and (N, 4, 4) float64 camera-to-world, metres.

    Raises:
        FormatError: a line without 8 numbers, a non-number, or a zero quaternion.
    """
    rows = read_text_rows(path, 8, field="trajectory")
    if not rows:
        raise FormatError("no poses in trajectory file", file=str(path), field="trajectory")
    values = parse_floats(rows, path, field="trajectory")
    return values[:, 0].copy(), poses_from_tum_rows(values[:, 1:], path)


def write_tum_trajectory(path: PathLike, timestamps: np.ndarray, cam2world: np.ndarray) -> None:
    """Write (N,) timestamps (s) and (N, 4, 4) cam2world as ``timestamp tx ty tz qx qy qz qw`` lines."""
    ts = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    T = np.asarray(cam2world, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) != len(ts):
        raise FormatError(
            f"expected (N,) timestamps and (N, 4, 4) poses, got {ts.shape} and {T.shape}", file=str(path)
        )
    q = wxyz_to_tum_quaternion(_matrix_to_quat_wxyz(T[:, :3, :3])) if len(T) else np.zeros((0, 4))
    with open(path, "w", encoding="utf-8") as f:
        f.write("# timestamp tx ty tz qx qy qz qw\n")
        for t, pose, quat in zip(ts, T, q):
            numbers = [*pose[:3, 3], *quat]
            f.write(f"{t:.6f} " + " ".join(f"{v:.12g}" for v in numbers) + "\n")


def read_tum_file_list(path: PathLike) -> tuple[np.ndarray, list[str]]:
    """Read ``rgb.txt`` / ``depth.txt``.

    Returns:
        ``(timestamps, files)``: (N,) float64 seconds and the N file names as written (relative paths).
    """
    rows = read_text_rows(path, 2, field="file list")
    stamps = parse_floats([[r[0]] for r in rows], path, field="file list").reshape(-1)
    return stamps, [r[1] for r in rows]


def associate_timestamps(
    first: np.ndarray, second: np.ndarray, max_difference: float = TUM_MAX_DIFFERENCE, offset: float = 0.0
) -> np.ndarray:
    """Match two timestamp lists one-to-one, closest pairs first (the rule of TUM's ``associate.py``).

    All pairs with ``|a - (b + offset)| < max_difference`` are candidates; they are taken in
    order of increasing difference, skipping any whose ``a`` or ``b`` is already matched.

    Args:
        first: (N,) timestamps in seconds.
        second: (M,) timestamps in seconds.
        max_difference: strict upper bound on the time difference, seconds.
        offset: added to ``second`` before comparing, seconds.

    Returns:
        (K, 2) int64 index pairs ``(i, j)`` into ``first`` and ``second``, sorted by ``first[i]``.
    """
    a = np.asarray(first, dtype=np.float64).reshape(-1)
    b = np.asarray(second, dtype=np.float64).reshape(-1) + offset
    order_b = np.argsort(b, kind="stable")
    b_sorted = b[order_b]
    lo = np.searchsorted(b_sorted, a - max_difference, side="left")
    hi = np.searchsorted(b_sorted, a + max_difference, side="right")
    counts = hi - lo
    ii = np.repeat(np.arange(len(a)), counts)
    jj_sorted = np.concatenate([np.arange(l, h) for l, h in zip(lo, hi)]) if len(a) else np.zeros(0, dtype=np.int64)
    jj = order_b[jj_sorted.astype(np.int64)]
    diff = np.abs(a[ii] - b[jj])
    keep = diff < max_difference
    ii, jj, diff = ii[keep], jj[keep], diff[keep]
    order = np.lexsort((b[jj], a[ii], diff))
    used_a = np.zeros(len(a), dtype=bool)
    used_b = np.zeros(len(b), dtype=bool)
    pairs = []
    for k in order:
        i, j = ii[k], jj[k]
        if not used_a[i] and not used_b[j]:
            used_a[i] = used_b[j] = True
            pairs.append((i, j))
    out = np.array(pairs, dtype=np.int64).reshape(-1, 2)
    return out[np.argsort(a[out[:, 0]], kind="stable")]


def read_tum_depth(path: PathLike) -> np.ndarray:
    """Read a TUM/Bonn depth PNG: (H, W) float32 metres (``value / 5000``), 0 = invalid."""
    return read_depth_png(path, TUM_DEPTH_SCALE)


def write_tum_depth(path: PathLike, depth: np.ndarray) -> None:
    """Write (H, W) depth in metres as a TUM uint16 PNG (``round(d * 5000)``, 0 = invalid)."""
    write_depth_png(path, depth, TUM_DEPTH_SCALE)


@dataclass(frozen=True)
class TumSequence:
    """One TUM-layout sequence, frames associated by timestamp.

    Attributes:
        root: the sequence folder.
        timestamps: (T,) float64 colour-image timestamps, seconds.
        rgb_files: T colour image paths.
        depth_files: T depth PNG paths (associated to each colour image), or ``None`` without depth.
        cam2world: (T, 4, 4) float64 ground-truth camera-to-world of each frame, metres.
        gt_timestamps: (T,) float64 timestamps of the ground-truth poses used.
    """

    root: Path
    timestamps: np.ndarray
    rgb_files: list[Path]
    depth_files: list[Path] | None
    cam2world: np.ndarray
    gt_timestamps: np.ndarray


def read_tum_sequence(
    root: PathLike, *, max_difference: float = TUM_MAX_DIFFERENCE, with_depth: bool = True
) -> TumSequence:
    """Read ``rgb.txt``, ``groundtruth.txt`` (and ``depth.txt``) of a TUM-layout folder.

    Colour frames are associated to ground-truth poses (and depth images) with
    :func:`associate_timestamps`; frames without a match are dropped.
    """
    root = Path(root)
    rgb_t, rgb_files = read_tum_file_list(root / "rgb.txt")
    gt_t, gt_T = read_tum_trajectory(root / "groundtruth.txt")
    pairs = associate_timestamps(rgb_t, gt_t, max_difference)
    keep_rgb, keep_gt = pairs[:, 0], pairs[:, 1]
    depth_files = None
    if with_depth:
        d_t, d_files = read_tum_file_list(root / "depth.txt")
        d_pairs = associate_timestamps(rgb_t, d_t, max_difference)
        depth_of = dict(zip(d_pairs[:, 0].tolist(), d_pairs[:, 1].tolist()))
        mask = np.array([i in depth_of for i in keep_rgb.tolist()], dtype=bool)
        keep_rgb, keep_gt = keep_rgb[mask], keep_gt[mask]
        depth_files = [root / d_files[depth_of[i]] for i in keep_rgb.tolist()]
    return TumSequence(
        root=root,
        timestamps=rgb_t[keep_rgb],
        rgb_files=[root / rgb_files[i] for i in keep_rgb.tolist()],
        depth_files=depth_files,
        cam2world=gt_T[keep_gt],
        gt_timestamps=gt_t[keep_gt],
    )
