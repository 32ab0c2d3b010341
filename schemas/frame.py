"""One frame of a scene: image, geometry and masks, validated on construction."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dynamicverse.errors import SchemaError
from dynamicverse.schemas.checks import as_array, check_intrinsics, check_rigid

#: Per-frame fields that a source or the pipeline may not produce. A scene lists the ones it
#: has in :attr:`SceneInfo.modalities`; every frame of the scene then has exactly those.
OPTIONAL_FRAME_FIELDS = ("depth", "depth_confidence", "instance_mask", "dynamic_mask")


@dataclass(eq=False)
class Frame:
    """One video frame with its camera, depth and masks.

    All fields are validated on construction: shapes agree with ``rgb``'s ``(H, W)``,
    values are finite, ``cam2world`` is rigid, ``K`` is a pinhole matrix. Optional fields
    are ``None`` when absent, never zero-filled.
    """

    index: int
    """Frame index within the scene: 0-based and consecutive."""
    timestamp: float
    """Time of the frame in seconds since the scene's first frame."""
    rgb: np.ndarray
    """(H, W, 3) uint8, RGB channel order."""
    K: np.ndarray
    """(3, 3) float64 pinhole intrinsics in pixels, pixel centres at integer coordinates."""
    cam2world: np.ndarray
    """(4, 4) float64 camera-to-world transform (OpenCV camera axes, column vectors, metres)."""
    depth: np.ndarray | None = None
    """(H, W) float32 metric z-depth in metres; 0 = invalid. ``None`` if the scene has no depth."""
    depth_confidence: np.ndarray | None = None
    """(H, W) float32 confidence of ``depth`` in [0, 1]; ``None`` if not produced."""
    instance_mask: np.ndarray | None = None
    """(H, W) uint16 object ids (see :class:`SceneObject`), 0 = background; ``None`` if absent."""
    dynamic_mask: np.ndarray | None = None
    """(H, W) bool, True where the pixel belongs to something moving in the world; ``None`` if absent."""

    def __post_init__(self) -> None:
        try:
            self._validate()
        except SchemaError as err:
            raise err.with_context(frame=self.index)

    def _validate(self) -> None:
        if not isinstance(self.index, (int, np.integer)) or self.index < 0:
            raise SchemaError(f"expected a non-negative int, got {self.index!r}", field="index")
        self.index = int(self.index)
        self.timestamp = float(self.timestamp)
        if not np.isfinite(self.timestamp):
            raise SchemaError(f"expected a finite timestamp, got {self.timestamp}", field="timestamp")
        self.rgb = as_array(self.rgb, "rgb", (-1, -1, 3), np.uint8)
        H, W = self.rgb.shape[:2]
        self.K = as_array(self.K, "K", (3, 3), np.float64)
        check_intrinsics(self.K)
        self.cam2world = as_array(self.cam2world, "cam2world", (4, 4), np.float64)
        check_rigid(self.cam2world)
        if self.depth is not None:
            self.depth = as_array(self.depth, "depth", (H, W), np.float32)
            if self.depth.size and self.depth.min() < 0:
                raise SchemaError(f"expected depth >= 0 (0 = invalid), got min {self.depth.min()}", field="depth")
        if self.depth_confidence is not None:
            self.depth_confidence = as_array(self.depth_confidence, "depth_confidence", (H, W), np.float32)
            if self.depth_confidence.size and (self.depth_confidence.min() < 0 or self.depth_confidence.max() > 1):
                raise SchemaError("expected confidence in [0, 1]", field="depth_confidence")
        if self.instance_mask is not None:
            self.instance_mask = as_array(self.instance_mask, "instance_mask", (H, W), np.uint16)
        if self.dynamic_mask is not None:
            self.dynamic_mask = as_array(self.dynamic_mask, "dynamic_mask", (H, W), np.bool_)

    @property
    def size(self) -> tuple[int, int]:
        """``(H, W)`` in pixels."""
        return int(self.rgb.shape[0]), int(self.rgb.shape[1])

    def modalities(self) -> tuple[str, ...]:
        """The optional fields this frame carries, in :data:`OPTIONAL_FRAME_FIELDS` order."""
        return tuple(name for name in OPTIONAL_FRAME_FIELDS if getattr(self, name) is not None)
