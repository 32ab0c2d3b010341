"""The conventions of docs/conventions.md, checked: OpenCV axes, cam2world on columns, z-depth,
integer pixel centres."""

import numpy as np
import torch

from dynamicverse.geometry import depth_to_pointmap, invert_rigid, pixel_grid, pointmap_to_depth, project, transform_points, unproject


def _rotation(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _pose(axis, angle, t):
    T = np.eye(4)
    T[:3, :3] = _rotation(axis, angle)
    T[:3, 3] = t
    return torch.tensor(T)


K = torch.tensor([[500.0, 0, 319.5], [0, 480.0, 239.5], [0, 0, 1]], dtype=torch.float64)


def test_world_point_projects_through_K_and_cam2world_and_back():
    cam2world = _pose([0.3, 1, 0.2], 0.7, [1.0, -2.0, 0.5])
    X_world = torch.tensor([[0.4, -1.1, 4.0], [2.0, 0.3, 6.5]], dtype=torch.float64)
    X_cam = transform_points(invert_rigid(cam2world), X_world)
    # Written out by hand: x_cam = R^T (X - t), u = fx x/z + cx, v = fy y/z + cy.
    R, t = cam2world[:3, :3], cam2world[:3, 3]
    expected_cam = (X_world - t) @ R
    assert torch.allclose(X_cam, expected_cam)
    uv, z = project(X_cam, K)
    assert torch.allclose(uv[:, 0], 500 * X_cam[:, 0] / X_cam[:, 2] + 319.5)
    assert torch.allclose(uv[:, 1], 480 * X_cam[:, 1] / X_cam[:, 2] + 239.5)
    back = transform_points(cam2world, unproject(uv, z, K))
    assert torch.allclose(back, X_world, atol=1e-12)


def test_opencv_axes_x_right_y_down_z_forward():
    uv, z = project(torch.tensor([[1.0, 0, 2], [0, 1.0, 2], [0, 0, 2.0]], dtype=torch.float64), K)
    centre = uv[2]
    assert uv[0, 0] > centre[0] and uv[0, 1] == centre[1]  # +x is to the right
    assert uv[1, 1] > centre[1] and uv[1, 0] == centre[0]  # +y is down
    assert z[2] == 2.0  # +z is forward


def test_pixel_centres_are_at_integer_coordinates():
    grid = pixel_grid(2, 3)
    assert grid[0, 0].tolist() == [0.0, 0.0] and grid[1, 2].tolist() == [2.0, 1.0]
    # With cx = (W - 1) / 2 the optical axis passes through the middle of the image.
    uv, _ = project(torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64), K)
    assert uv[0].tolist() == [(640 - 1) / 2, (480 - 1) / 2]


def test_depth_is_z_depth_not_ray_length():
    depth = torch.full((1, 480, 640), 3.0, dtype=torch.float64)
    points = depth_to_pointmap(depth, K)
    assert torch.allclose(points[..., 2], depth)  # every point of a fronto-parallel plane has z = 3
    corner = points[0, 0, 0]
    assert torch.linalg.norm(corner) > 3.0  # the ray length to a corner is longer than its depth


def test_pointmap_and_depth_round_trip_in_world_frame_with_invalid_pixels():
    rng = np.random.default_rng(0)
    depth = torch.tensor(rng.uniform(0.5, 30, (2, 6, 8)))
    depth[0, 1, 2] = 0
    cam2world = torch.stack([_pose([0, 1, 0], 0.3, [0, 0, 1]), _pose([1, 0, 0], -0.2, [2, 1, 0])])
    K2 = torch.tensor([[10.0, 0, 3.5], [0, 10.0, 2.5], [0, 0, 1]], dtype=torch.float64)
    points = depth_to_pointmap(depth, K2, cam2world)
    assert torch.isnan(points[0, 1, 2]).all() and torch.isfinite(points[1]).all()
    assert torch.allclose(pointmap_to_depth(points, cam2world), depth)
    # Each world point re-projects onto its own pixel centre in its own camera.
    uv, _ = project(transform_points(invert_rigid(cam2world), points.reshape(2, -1, 3)), K2)
    grid = pixel_grid(6, 8, dtype=torch.float64).reshape(-1, 2)
    valid = torch.isfinite(uv[..., 0])
    assert torch.allclose(uv[valid], grid.expand(2, -1, -1)[valid], atol=1e-9)
