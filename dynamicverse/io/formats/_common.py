"""Shared helpers of the native-format readers: binary headers, 16-bit (depth) PNGs, text tables.

Every problem with a file's content raises :class:`~dynamicverse.errors.FormatError`
naming the file; a missing file raises the usual :class:`FileNotFoundError`.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from dynamicverse.errors import FormatError

PathLike = str | os.PathLike


def read_bytes(path: PathLike) -> bytes:
    """The whole file as bytes (``FileNotFoundError`` if it does not exist)."""
    with open(path, "rb") as f:
        return f.read()


def read_png(path: PathLike, *, dtype: type = np.uint16, field: str | None = None) -> np.ndarray:
    """Decode a single-channel PNG without any conversion.

    Args:
        path: the PNG file.
        dtype: the sample type the format prescribes (``np.uint16`` for depth PNGs).
        field: name used in error messages (e.g. ``"depth"``).

    Returns:
        (H, W) array of ``dtype``, the stored values as they are.

    Raises:
        FormatError: the file does not decode, has several channels or another bit depth.
    """
    import cv2

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    buf = np.frombuffer(read_bytes(path), dtype=np.uint8)
    image = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None
    if image is None:
        raise FormatError("file does not decode as an image (expected a PNG)", file=str(path), field=field)
    if image.ndim != 2:
        raise FormatError(
            f"expected a single-channel image, got shape {image.shape}", file=str(path), field=field
        )
    if image.dtype != dtype:
        raise FormatError(
            f"expected {np.dtype(dtype).name} samples, got {image.dtype.name}", file=str(path), field=field
        )
    return image


def write_png(path: PathLike, image: np.ndarray) -> None:
    """Write a single-channel ``uint8``/``uint16`` array losslessly as PNG."""
    import cv2

    image = np.asarray(image)
    if image.ndim != 2 or image.dtype not in (np.uint8, np.uint16):
        raise FormatError(
            f"expected an (H, W) uint8 or uint16 array, got {image.dtype.name} {image.shape}", file=str(path)
        )
    if not cv2.imwrite(str(path), image):
        raise FormatError("could not write PNG", file=str(path))


def read_depth_png(path: PathLike, scale: float, *, invalid: int | None = None) -> np.ndarray:
    """Read a uint16 depth PNG storing ``round(depth_m * scale)`` (0 = no measurement).

    Args:
        path: the PNG file.
        scale: stored value per metre (e.g. 256 for KITTI, 5000 for TUM, 1000 for 7-Scenes).
        invalid: a further stored value that marks a pixel without depth (e.g. 65535), or ``None``.

    Returns:
        (H, W) float32 z-depth in metres (``value / scale``), 0 where there is no measurement.

    Raises:
        FormatError: not a single-channel 16-bit PNG (``field="depth"``).
    """
    raw = read_png(path, dtype=np.uint16, field="depth")
    depth = (raw.astype(np.float32) / np.float32(scale)).astype(np.float32)
    if invalid is not None:
        depth[raw == invalid] = 0.0
    return depth


def write_depth_png(path: PathLike, depth: np.ndarray, scale: float) -> None:
    """Write (H, W) z-depth in metres as a uint16 PNG of ``round(depth * scale)``.

    Non-finite and non-positive depths are stored as 0 (invalid); depths beyond
    ``65535 / scale`` metres are clipped to 65535.
    """
    depth = np.asarray(depth, dtype=np.float64)
    valid = np.isfinite(depth) & (depth > 0)
    raw = np.where(valid, np.round(np.clip(np.nan_to_num(depth), 0, 65535 / scale) * scale), 0)
    write_png(path, raw.astype(np.uint16))


def read_text_rows(
    path: PathLike, ncols: int | tuple[int, ...], *, comment: str = "#", field: str | None = None
) -> list[list[str]]:
    """Split a whitespace-separated text table into rows of tokens.

    Blank lines and lines starting with ``comment`` are skipped; commas count as whitespace.

    Args:
        path: the text file.
        ncols: the number of columns every row must have, or the allowed counts.
        comment: comment prefix.
        field: name used in error messages.

    Returns:
        One list of string tokens per data row, in file order.

    Raises:
        FormatError: a row has another number of columns (the message gives the line number).
    """
    allowed = (ncols,) if isinstance(ncols, int) else tuple(ncols)
    rows: list[list[str]] = []
    with open(path, encoding="utf-8") as f:
        for lineno, line in enumerate(f, start=1):
            text = line.strip()
            if not text or text.startswith(comment):
                continue
            tokens = text.replace(",", " ").split()
            if len(tokens) not in allowed:
                want = " or ".join(str(n) for n in allowed)
                raise FormatError(
                    f"line {lineno}: expected {want} columns, got {len(tokens)}", file=str(path), field=field
                )
            rows.append(tokens)
    return rows


def parse_floats(rows: list[list[str]], path: PathLike, *, field: str | None = None) -> np.ndarray:
    """Convert token rows (all of equal length) to an (N, C) float64 array.

    Raises:
        FormatError: a token is not a number, or a value is not finite.
    """
    try:
        values = np.array([[float(tok) for tok in row] for row in rows], dtype=np.float64)
    except ValueError as err:
        raise FormatError(f"non-numeric value: {err}", file=str(path), field=field) from None
    if values.size and not np.isfinite(values).all():
        raise FormatError("non-finite value in table", file=str(path), field=field)
    return values


def rigid_from_rows(values: np.ndarray, path: PathLike, *, field: str | None = None, tol: float = 1e-4) -> np.ndarray:
    """Turn (N, 12) row-major 3x4 or (N, 16) 4x4 matrices into (N, 4, 4) float64 rigid transforms.

    Raises:
        FormatError: a rotation block is not orthonormal with determinant +1 (within ``tol``).
    """
    n, c = values.shape
    T = np.tile(np.eye(4), (n, 1, 1))
    if c == 12:
        T[:, :3, :] = values.reshape(n, 3, 4)
    elif c == 16:
        T[:] = values.reshape(n, 4, 4)
    else:  # pragma: no cover - callers pass 12 or 16 columns
        raise FormatError(f"expected 12 or 16 numbers per pose, got {c}", file=str(path), field=field)
    check_rigid(T, path, field=field, tol=tol)
    return T


def check_rigid(T: np.ndarray, path: PathLike, *, field: str | None = None, tol: float = 1e-4) -> None:
    """Raise :class:`FormatError` unless every (4, 4) in ``T`` is a rigid transform."""
    R = T[..., :3, :3]
    err = np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).reshape(len(T), -1).max(axis=-1) if len(T) else np.zeros(0)
    det = np.linalg.det(R) if len(T) else np.zeros(0)
    bad = np.flatnonzero((err > tol) | (np.abs(det - 1) > tol))
    if bad.size:
        raise FormatError(
            f"pose {int(bad[0])} is not a rigid transform (rotation not orthonormal with det +1)",
            file=str(path),
            frame=int(bad[0]),
            field=field,
        )
    bottom = T[..., 3, :]
    if len(T) and not np.allclose(bottom, [0, 0, 0, 1], atol=tol):
        raise FormatError("bottom row of a 4x4 pose is not [0 0 0 1]", file=str(path), field=field)
