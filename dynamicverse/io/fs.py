"""Byte access to local files and http(s) URLs: whole files, byte ranges, streams.

Datasets are addressed by a root (a directory or an http(s) URL); members inside are
joined with :func:`join`. Range reads use HTTP ``Range`` requests, so random access to a
remote dataset transfers only the bytes a loader needs.
"""

from __future__ import annotations

import os
import urllib.error
import urllib.request
from typing import BinaryIO

from dynamicverse.errors import ShardError

_TIMEOUT_S = 60


def is_url(path: str) -> bool:
    """True for ``http://`` and ``https://`` addresses."""
    return str(path).startswith(("http://", "https://"))


def join(root: str, name: str) -> str:
    """``root`` + ``/`` + ``name`` for URLs and paths alike."""
    root = str(root)
    return f"{root.rstrip('/')}/{name}" if is_url(root) else os.path.join(root, name)


def _http(url: str, headers: dict | None = None) -> bytes:
    request = urllib.request.Request(url, headers=headers or {})
    try:
        with urllib.request.urlopen(request, timeout=_TIMEOUT_S) as response:
            if headers and "Range" in headers and response.status != 206:
                raise ShardError(f"server ignored the Range request (HTTP {response.status}); random access needs range support", file=url)
            return response.read()
    except urllib.error.HTTPError as err:
        if err.code == 404:
            raise FileNotFoundError(f"{url}: HTTP 404 not found") from None
        raise ShardError(f"HTTP {err.code} {err.reason}", file=url) from None
    except urllib.error.URLError as err:
        raise ShardError(f"cannot reach server: {err.reason}", file=url) from None


def read_bytes(path: str) -> bytes:
    """The whole file at a path or URL; ``FileNotFoundError`` if it does not exist."""
    if is_url(path):
        return _http(path)
    with open(path, "rb") as f:
        return f.read()


def exists(path: str) -> bool:
    """Whether a path or URL exists (a URL is probed with a one-byte range request)."""
    if not is_url(path):
        return os.path.exists(path)
    try:
        _http(path, {"Range": "bytes=0-0"})
        return True
    except (FileNotFoundError, ShardError):
        return False


class RangeReader:
    """Reads byte ranges of many files, keeping local files open (per process).

    Safe across ``fork``: handles opened in a parent are reopened in a child, so one
    reader can live in a Dataset that DataLoader workers copy.
    """

    def __init__(self) -> None:
        self._files: dict[str, BinaryIO] = {}
        self._pid = os.getpid()

    def read(self, path: str, offset: int, size: int) -> bytes:
        """``size`` bytes of ``path`` starting at ``offset``; a short read is a :class:`ShardError`."""
        if is_url(path):
            data = _http(path, {"Range": f"bytes={offset}-{offset + size - 1}"}) if size else b""
        else:
            f = self._handle(path)
            f.seek(offset)
            data = f.read(size)
        if len(data) != size:
            raise ShardError(f"truncated: expected {size} bytes at offset {offset}, got {len(data)}", file=path)
        return data

    def _handle(self, path: str) -> BinaryIO:
        if os.getpid() != self._pid:
            self._files, self._pid = {}, os.getpid()
        f = self._files.get(path)
        if f is None:
            try:
                f = self._files[path] = open(path, "rb")
            except FileNotFoundError:
                raise ShardError("shard file is missing", file=path) from None
        return f

    def close(self) -> None:
        for f in self._files.values():
            f.close()
        self._files = {}

    def __getstate__(self) -> dict:
        return {}

    def __setstate__(self, state: dict) -> None:
        self.__init__()
