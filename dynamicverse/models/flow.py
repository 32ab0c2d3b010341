"""Offline optical flow: OpenCV's DIS (dense inverse search, Kroeger et al. 2016).

:class:`DISFlow` needs nothing but ``opencv-python-headless`` and runs anywhere; it is the
flow backend of tests, CI and the demo. Learned flow (UniMatch, as in the paper) is in
:mod:`dynamicverse.models.adapters.unimatch`. Accuracy and speed: ``docs/models.md``.
"""

from __future__ import annotations

import numpy as np

from dynamicverse.errors import SchemaError

__all__ = ["DISFlow", "DIS_PRESETS"]

#: ``preset`` name -> OpenCV constant name.
DIS_PRESETS = {
    "ultrafast": "DISOPTICAL_FLOW_PRESET_ULTRAFAST",
    "fast": "DISOPTICAL_FLOW_PRESET_FAST",
    "medium": "DISOPTICAL_FLOW_PRESET_MEDIUM",
}


def _grey(frame: np.ndarray, name: str) -> np.ndarray:
    import cv2

    arr = np.asarray(frame)
    if arr.ndim == 2 and arr.dtype == np.uint8:
        return np.ascontiguousarray(arr)
    if arr.ndim != 3 or arr.shape[2] != 3 or arr.dtype != np.uint8:
        raise SchemaError(f"expected an (H, W, 3) uint8 RGB frame, got {arr.dtype} array of shape {arr.shape}", field=name)
    return cv2.cvtColor(np.ascontiguousarray(arr), cv2.COLOR_RGB2GRAY)


class DISFlow:
    """Dense forward optical flow by ``cv2.DISOpticalFlow`` on grey frames.

    Args:
        preset: ``"ultrafast"``, ``"fast"`` or ``"medium"`` (default): OpenCV's parameter presets
            (patch size, stride, gradient-descent iterations, variational refinement). ``"medium"``
            is the slowest and most accurate of the three.
        variational_refinement_iterations: override the preset's number of variational
            refinement iterations (None: keep the preset's).

    ``flow(frame_a, frame_b)`` returns (H, W, 2) float32 with ``uv_b = uv_a + flow[v, u]``.
    Deterministic. Measured end-point error on static, non-occluded pixels of synthetic
    scenes: see ``docs/models.md``.
    """

    def __init__(self, preset: str = "medium", *, variational_refinement_iterations: int | None = None):
        if preset not in DIS_PRESETS:
            raise ValueError(f"unknown DIS preset {preset!r}; expected one of {sorted(DIS_PRESETS)}")
        self.preset = preset
        self.variational_refinement_iterations = variational_refinement_iterations
        self._dis = None

    def _engine(self):
        if self._dis is None:
            import cv2

            dis = cv2.DISOpticalFlow_create(getattr(cv2, DIS_PRESETS[self.preset]))
            if self.variational_refinement_iterations is not None:
                dis.setVariationalRefinementIterations(int(self.variational_refinement_iterations))
            self._dis = dis
        return self._dis

    def flow(self, frame_a: np.ndarray, frame_b: np.ndarray) -> np.ndarray:
        a, b = _grey(frame_a, "frame_a"), _grey(frame_b, "frame_b")
        if a.shape != b.shape:
            raise SchemaError(f"frames differ in size: {a.shape} vs {b.shape}", field="frame_b")
        out = self._engine().calc(a, b, None)
        return np.asarray(out, dtype=np.float32)

    __call__ = flow

    def __repr__(self) -> str:
        return f"DISFlow(preset={self.preset!r})"
