"""Write files so that readers see either the old content or the new, never a part."""

from __future__ import annotations

import os

TMP_SUFFIX = ".tmp"


def tmp_name(path: str) -> str:
    """The temporary name a file is written under before :func:`publish`."""
    head, tail = os.path.split(path)
    return os.path.join(head, f".{tail}{TMP_SUFFIX}")


def publish(tmp_path: str, path: str) -> None:
    """Flush ``tmp_path`` to disk and rename it to ``path`` atomically."""
    with open(tmp_path, "rb+") as f:
        os.fsync(f.fileno())
    os.replace(tmp_path, path)


def write_bytes_atomic(path: str, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file and an atomic rename."""
    tmp = tmp_name(path)
    with open(tmp, "wb") as f:
        f.write(data)
    publish(tmp, path)


def write_parquet_atomic(table, path: str) -> None:
    """Write a pyarrow table as Parquet via a temporary file and an atomic rename."""
    import pyarrow.parquet as pq

    tmp = tmp_name(path)
    pq.write_table(table, tmp, compression="zstd")
    publish(tmp, path)
