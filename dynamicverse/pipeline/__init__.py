"""The DynamicGen pipeline runner: stages, config, cache, executors (docs/pipeline.md).

>>> from dynamicverse.pipeline import build, merge, PipelineConfig           # doctest: +SKIP
>>> report = build("synthetic", "src/", "out/", builder_options={"scenes": 4})  # doctest: +SKIP
>>> print(report.summary())                                                    # doctest: +SKIP

Names are imported on first use, so ``import dynamicverse.pipeline`` stays cheap.
"""

from __future__ import annotations

from dynamicverse._lazy import lazy_getattr

_LAZY = {
    "build": "dynamicverse.pipeline.building",
    "merge": "dynamicverse.pipeline.building",
    "BuildReport": "dynamicverse.pipeline.building",
    "PipelineConfig": "dynamicverse.pipeline.config",
    "ConfigError": "dynamicverse.pipeline.config",
    "default_graph": "dynamicverse.pipeline.graph",
    "validate_graph": "dynamicverse.pipeline.graph",
}

__all__ = list(_LAZY)

__getattr__ = lazy_getattr(__name__, _LAZY)
