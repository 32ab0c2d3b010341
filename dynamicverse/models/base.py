"""Backend protocols for dynamic bundle adjustment: depth, point tracks and optical flow.

Each backend is a small :class:`typing.Protocol`, so any object with the right method works
(an offline default from this package, an adapter for a learned model, or a test stand-in).
Conventions as everywhere (docs/conventions.md): OpenCV camera axes, metres, z-depth with
0 = invalid, pixel centres at integer coordinates (u = column, v = row), intrinsics in pixels.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from dynamicverse.errors import SchemaError
from dynamicverse.reconstruction.state import Tracks

__all__ = ["DepthModel", "DepthPrediction", "FlowCache", "FlowModel", "PointTracker", "check_frames"]


@dataclass
class DepthPrediction:
    """Output of a :class:`DepthModel`."""

    depth: np.ndarray
    """(T, H, W) float32 metric z-depth in metres, 0 = invalid."""
    K: np.ndarray | None = None
    """(3, 3) float64 pinhole intrinsics guess in pixels (shared by all frames), or None."""
    confidence: np.ndarray | None = None
    """(T, H, W) float32 per-pixel confidence (higher = more reliable, model-specific scale), or None."""
    source: str = "unknown"
    """Where the depth came from, e.g. ``"ground_truth"``, ``"unidepth_v2:lpiccinelli/unidepth-v2-vitl14"``."""

    def __post_init__(self) -> None:
        self.depth = np.asarray(self.depth, dtype=np.float32)
        if self.depth.ndim != 3:
            raise SchemaError(f"expected depth (T, H, W), got shape {self.depth.shape}", field="depth")
        if self.K is not None:
            self.K = np.asarray(self.K, dtype=np.float64)
            if self.K.shape != (3, 3):
                raise SchemaError(f"expected K (3, 3), got shape {self.K.shape}", field="K")
        if self.confidence is not None:
            self.confidence = np.asarray(self.confidence, dtype=np.float32)
            if self.confidence.shape != self.depth.shape:
                raise SchemaError(
                    f"expected confidence of shape {self.depth.shape}, got {self.confidence.shape}", field="confidence"
                )


@runtime_checkable
class DepthModel(Protocol):
    """Monocular (video) depth: ``predict(frames (T, H, W, 3) uint8) -> DepthPrediction``."""

    def predict(self, frames: np.ndarray) -> DepthPrediction: ...


@runtime_checkable
class PointTracker(Protocol):
    """Long-term 2D point tracking: ``track(frames (T, H, W, 3) uint8) -> Tracks``."""

    def track(self, frames: np.ndarray) -> Tracks: ...


@runtime_checkable
class FlowModel(Protocol):
    """Two-frame optical flow: ``flow(frame_a, frame_b)`` with (H, W, 3) uint8 frames returns the
    (H, W, 2) float32 forward flow in pixels: pixel ``(u, v)`` of ``frame_a`` moves to
    ``(u, v) + flow[v, u]`` in ``frame_b``."""

    def flow(self, frame_a: np.ndarray, frame_b: np.ndarray) -> np.ndarray: ...


def check_frames(frames, *, name: str = "frames") -> np.ndarray:
    """``frames`` as a (T, H, W, 3) uint8 array, or a :class:`SchemaError` saying what came."""
    arr = np.asarray(frames)
    if arr.ndim != 4 or arr.shape[-1] != 3 or arr.dtype != np.uint8:
        raise SchemaError(f"expected (T, H, W, 3) uint8 RGB frames, got {arr.dtype} array of shape {arr.shape}", field=name)
    return arr


class FlowCache:
    """A :data:`~dynamicverse.reconstruction.state.FlowProvider` over a :class:`FlowModel`.

    ``cache(t, t2)`` returns the (H, W, 2) float32 forward flow from frame ``t`` to frame ``t2``,
    computed on first request and kept in a least-recently-used cache of at most ``max_entries``
    pairs (``None``: unbounded). ``(t, t)`` is zero flow and is not cached. Returned arrays are
    read-only views of the cached ones (copy before modifying).

    Attributes:
        hits, misses: counts of requests served from the cache / computed.
    """

    def __init__(self, model: FlowModel, frames: Sequence[np.ndarray] | np.ndarray, *, max_entries: int | None = 64):
        if max_entries is not None and (not isinstance(max_entries, (int, np.integer)) or max_entries < 1):
            raise ValueError(f"max_entries must be a positive int or None, got {max_entries!r}")
        self.model = model
        self.frames = frames
        self.max_entries = None if max_entries is None else int(max_entries)
        self._cache: OrderedDict[tuple[int, int], np.ndarray] = OrderedDict()
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        return len(self._cache)

    def __contains__(self, pair) -> bool:
        return tuple(pair) in self._cache

    def clear(self) -> None:
        self._cache.clear()

    def _index(self, t) -> int:
        n = len(self.frames)
        if not isinstance(t, (int, np.integer)) or isinstance(t, bool) or not 0 <= t < n:
            raise IndexError(f"frame index {t!r} out of range for {n} frames")
        return int(t)

    def __call__(self, t: int, t2: int) -> np.ndarray:
        key = (self._index(t), self._index(t2))
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            self.hits += 1
            return hit
        a = np.asarray(self.frames[key[0]])
        if key[0] == key[1]:
            out = np.zeros(a.shape[:2] + (2,), np.float32)
            out.setflags(write=False)
            return out
        self.misses += 1
        flow = np.array(self.model.flow(a, np.asarray(self.frames[key[1]])), dtype=np.float32)
        if flow.shape != a.shape[:2] + (2,):
            raise SchemaError(f"flow model returned shape {flow.shape}, expected {a.shape[:2] + (2,)}", field="flow")
        flow.setflags(write=False)
        self._cache[key] = flow
        if self.max_entries is not None:
            while len(self._cache) > self.max_entries:
                self._cache.popitem(last=False)
        return flow
