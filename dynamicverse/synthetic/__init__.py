"""Procedural 4D scenes with exact ground truth (see :mod:`dynamicverse.synthetic.scene`)."""

from dynamicverse.synthetic.scene import (
    CAMERA_MOTIONS,
    FLOOR_CODE,
    FURNITURE_CODE,
    OBJECT_CODE,
    ROOM_HI,
    ROOM_LO,
    SyntheticFrames,
    SyntheticWorld,
    build_world,
    camera_trajectory,
    intrinsics,
    make_scene,
)

__all__ = [
    "CAMERA_MOTIONS",
    "FLOOR_CODE",
    "FURNITURE_CODE",
    "OBJECT_CODE",
    "ROOM_HI",
    "ROOM_LO",
    "SyntheticFrames",
    "SyntheticWorld",
    "build_world",
    "camera_trajectory",
    "intrinsics",
    "make_scene",
]
