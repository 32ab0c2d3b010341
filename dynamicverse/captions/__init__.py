"""Hierarchical captions (paper section 3.5): object, scene and camera captions and a summary.

* :func:`describe_camera_motion`: a deterministic camera caption from the trajectory, with
  the motion segments (pan, tilt, roll, dolly, truck, pedestal, zoom, static).
* :mod:`dynamicverse.captions.template`: offline object and scene captions from the
  measured 3D boxes, cameras and depth (provenance ``template:<name>:v1``).
* :mod:`dynamicverse.captions.model`: the model-based captioners (DAM-style objects,
  Qwen2.5-VL-style hierarchical scene prompt, camera, rephrasing) over one
  :class:`~dynamicverse.models.chat.ChatModel`.
* :mod:`dynamicverse.captions.stage`: the ``captions`` pipeline stage (:class:`CaptionsStage`,
  :class:`CaptionsConfig`).
"""

from __future__ import annotations

from dynamicverse.captions.camera import CameraMotionConfig, Motion, MotionSegment, camera_velocities, describe_camera_motion
from dynamicverse.captions.stage import CAPTION_LEVELS, CaptionsConfig, CaptionsStage

__all__ = [
    "CAPTION_LEVELS",
    "CameraMotionConfig",
    "CaptionsConfig",
    "CaptionsStage",
    "Motion",
    "MotionSegment",
    "camera_velocities",
    "describe_camera_motion",
]
