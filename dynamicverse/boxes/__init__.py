"""Physical 3D boxes of objects (paper section 3.3): oriented boxes from instance masks and metric depth.

* :mod:`~dynamicverse.boxes.fit`: an oriented box from an object's points (gravity-aligned,
  along the dominant surface normal, or along principal axes) and boxes made consistent over
  time (the steps, with the settings of :class:`BoxesConfig`, are in its docstring);
* :mod:`~dynamicverse.boxes.stage`: a scene's boxes from its masks, depth and cameras
  (:func:`measure_boxes`) and the ``boxes`` pipeline stage (:class:`BoxesStage`, :class:`BoxesConfig`);
* :mod:`~dynamicverse.boxes.evaluate`: :func:`box_iou_3d` (exact IoU of oriented boxes by
  half-space intersection) and :func:`box_errors` against the truth.

Boxes follow docs/conventions.md: world frame, metres, full sizes along the box's own axes,
rotation as a unit ``wxyz`` quaternion mapping box axes into the world. Importing this package
loads neither the pipeline runner nor OpenCV (which the fitting imports when it runs).
See docs/annotations.md ("Physical 3D boxes").
"""

from __future__ import annotations

from dynamicverse.boxes.evaluate import box_errors, box_iou_3d
from dynamicverse.boxes.fit import (
    ORIENTATIONS,
    OrientedBox,
    depth_edges,
    dominant_direction,
    fit_box,
    object_pixels,
    pad_across_view,
    robust_inliers,
    smooth_track,
    surface_normals,
)
from dynamicverse.boxes.stage import NONRIGID_CATEGORIES, PRODUCER, BoxesConfig, BoxesStage, frame_box, measure_boxes, world_up

__all__ = [
    "NONRIGID_CATEGORIES",
    "ORIENTATIONS",
    "PRODUCER",
    "BoxesConfig",
    "BoxesStage",
    "OrientedBox",
    "box_errors",
    "box_iou_3d",
    "depth_edges",
    "dominant_direction",
    "fit_box",
    "frame_box",
    "measure_boxes",
    "object_pixels",
    "pad_across_view",
    "robust_inliers",
    "smooth_track",
    "surface_normals",
    "world_up",
]
