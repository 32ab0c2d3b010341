"""Backends for dynamic bundle adjustment: depth priors, point trackers, optical flow."""

from dynamicverse.models.base import DepthModel, DepthPrediction, FlowCache, FlowModel, PointTracker
from dynamicverse.models.flow import DISFlow

__all__ = ["DISFlow", "DepthModel", "DepthPrediction", "FlowCache", "FlowModel", "PointTracker"]
