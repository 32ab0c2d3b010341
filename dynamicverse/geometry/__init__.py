"""Geometry core: cameras, rigid transforms, Lie groups and alignment (OpenCV convention, metres)."""

from dynamicverse.geometry.camera import depth_to_pointmap, pixel_grid, pointmap_to_depth, project, unproject
from dynamicverse.geometry.transforms import invert_rigid, transform_points
from dynamicverse.geometry.alignment import (
    Alignment,
    DegenerateAlignmentWarning,
    DepthAlignment,
    align_depth,
    umeyama_alignment,
)

__all__ = [
    "depth_to_pointmap",
    "invert_rigid",
    "pixel_grid",
    "pointmap_to_depth",
    "project",
    "transform_points",
    "unproject",
    # alignment
    "Alignment",
    "DegenerateAlignmentWarning",
    "DepthAlignment",
    "align_depth",
    "umeyama_alignment",
]
