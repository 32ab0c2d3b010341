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
from dynamicverse.geometry.conventions import (
    blender_to_opencv_cam2world,
    cam2world_to_world2cam,
    ned_to_opencv_cam2world,
    normalized_intrinsics_to_pixels,
    opencv_to_opengl_cam2world,
    opencv_to_pytorch3d,
    opengl_to_opencv_cam2world,
    pixel_intrinsics_to_normalized,
    pytorch3d_to_opencv,
    world2cam_to_cam2world,
)
from dynamicverse.geometry.lie import (
    compose,
    invert,
    se3_exp,
    se3_log,
    sim3_exp,
    sim3_log,
    so3_exp,
    so3_hat,
    so3_log,
    so3_vee,
)
from dynamicverse.geometry.rotations import (
    matrix_to_quaternion_wxyz,
    quaternion_multiply_wxyz,
    quaternion_wxyz_to_matrix,
    standardize_quaternion_wxyz,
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
    # conventions
    "blender_to_opencv_cam2world",
    "cam2world_to_world2cam",
    "ned_to_opencv_cam2world",
    "normalized_intrinsics_to_pixels",
    "opencv_to_opengl_cam2world",
    "opencv_to_pytorch3d",
    "opengl_to_opencv_cam2world",
    "pixel_intrinsics_to_normalized",
    "pytorch3d_to_opencv",
    "world2cam_to_cam2world",
    # Lie groups
    "compose",
    "invert",
    "se3_exp",
    "se3_log",
    "sim3_exp",
    "sim3_log",
    "so3_exp",
    "so3_hat",
    "so3_log",
    "so3_vee",
    # rotations
    "matrix_to_quaternion_wxyz",
    "quaternion_multiply_wxyz",
    "quaternion_wxyz_to_matrix",
    "standardize_quaternion_wxyz",
]
