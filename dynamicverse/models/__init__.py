"""Backends for dynamic bundle adjustment: depth priors, point trackers, optical flow.

Protocols (:mod:`dynamicverse.models.base`): :class:`DepthModel`, :class:`PointTracker`,
:class:`FlowModel`, plus :class:`FlowCache` (a cached ``FlowProvider`` over any flow model).

Offline defaults that run anywhere (tests, CI, the demo): :class:`DISFlow`,
:class:`LucasKanadeTracker`, :class:`GivenDepth`, :class:`ConstantDepth` (no depth prior).
Adapters for the paper's learned models live in :mod:`dynamicverse.models.adapters` and import
their packages only when built. Pick any by name with :func:`get_depth_model`,
:func:`get_tracker` and :func:`get_flow_model`. See ``docs/models.md``.
"""

from __future__ import annotations

from dynamicverse.models.base import DepthModel, DepthPrediction, FlowCache, FlowModel, PointTracker
from dynamicverse.models.depth import ConstantDepth, GivenDepth, corrupt_depth_prior
from dynamicverse.models.flow import DISFlow
from dynamicverse.models.tracker import LucasKanadeTracker

__all__ = [
    "DEPTH_MODELS",
    "FLOW_MODELS",
    "TRACKERS",
    "ConstantDepth",
    "DISFlow",
    "DepthModel",
    "DepthPrediction",
    "FlowCache",
    "FlowModel",
    "GivenDepth",
    "LucasKanadeTracker",
    "PointTracker",
    "corrupt_depth_prior",
    "get_depth_model",
    "get_flow_model",
    "get_tracker",
]

#: Registry names -> ``"module:Class"`` (modules imported only when the name is asked for).
DEPTH_MODELS = {
    "given": "dynamicverse.models.depth:GivenDepth",
    "constant": "dynamicverse.models.depth:ConstantDepth",
    "unidepth_v2": "dynamicverse.models.adapters.unidepth:UniDepthV2",
    "transformers": "dynamicverse.models.adapters.hf_depth:TransformersDepth",
}
TRACKERS = {
    "lucas_kanade": "dynamicverse.models.tracker:LucasKanadeTracker",
    "cotracker3": "dynamicverse.models.adapters.cotracker:CoTracker3",
}
FLOW_MODELS = {
    "dis": "dynamicverse.models.flow:DISFlow",
    "unimatch": "dynamicverse.models.adapters.unimatch:UniMatchFlow",
}


def _build(registry: dict[str, str], kind: str, name: str, kwargs: dict):
    import importlib

    if name not in registry:
        raise ValueError(f"unknown {kind} {name!r}; expected one of {sorted(registry)}")
    module, _, cls = registry[name].partition(":")
    return getattr(importlib.import_module(module), cls)(**kwargs)


def get_depth_model(name: str, **kwargs) -> DepthModel:
    """A depth backend by name: ``"given"`` (needs ``depth=``), ``"constant"``, ``"unidepth_v2"``,
    ``"transformers"`` (needs ``model_id_or_path=``); ``kwargs`` go to its constructor."""
    return _build(DEPTH_MODELS, "depth model", name, kwargs)


def get_tracker(name: str, **kwargs) -> PointTracker:
    """A point tracker by name: ``"lucas_kanade"`` or ``"cotracker3"``."""
    return _build(TRACKERS, "tracker", name, kwargs)


def get_flow_model(name: str, **kwargs) -> FlowModel:
    """An optical-flow backend by name: ``"dis"`` or ``"unimatch"``."""
    return _build(FLOW_MODELS, "flow model", name, kwargs)
