"""The DynamicGen pipeline runner: stages, config, cache, executors (docs/pipeline.md).

>>> from dynamicverse.pipeline import build, merge, PipelineConfig           # doctest: +SKIP
>>> report = build("synthetic", "src/", "out/", builder_options={"scenes": 4})  # doctest: +SKIP
>>> print(report.summary())                                                    # doctest: +SKIP

Names are imported on first use, so ``import dynamicverse.pipeline`` stays cheap.
"""

from __future__ import annotations

import importlib
from typing import Any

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


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'dynamicverse.pipeline' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value
