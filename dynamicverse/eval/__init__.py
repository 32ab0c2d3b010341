"""Evaluation: depth, pose and intrinsics metrics with the paper's protocols.

* :func:`depth_metrics` -> :class:`DepthMetrics` (AbsRel, SqRel, RMSE, log-RMSE, delta1..3).
* :func:`ate` -> :class:`ATEResult`, :func:`rpe` -> :class:`RPEResult` (evo semantics).
* :func:`focal_errors` -> :class:`FocalErrors` (AFE in pixels, RFE as a fraction).
* :mod:`dynamicverse.eval.protocols`: presets of the published benchmarks (Sintel, KITTI,
  TUM-dynamics, Bonn).

See ``docs/evaluation.md`` for definitions and sources.
"""

from dynamicverse.eval.depth import DepthMetrics, depth_metrics
from dynamicverse.eval.intrinsics import FocalErrors, focal_errors
from dynamicverse.eval.pose import ATEResult, ErrorStats, RPEResult, ate, rpe

__all__ = [
    "ATEResult",
    "DepthMetrics",
    "ErrorStats",
    "FocalErrors",
    "RPEResult",
    "ate",
    "depth_metrics",
    "focal_errors",
    "rpe",
]
