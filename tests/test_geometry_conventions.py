"""Camera-convention converters: each checked by projecting known points or by construction."""

from __future__ import annotations

import math

import pytest
import torch
from scipy.spatial.transform import Rotation

from dynamicverse.errors import GeometryError
from dynamicverse.geometry.camera import project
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
from dynamicverse.geometry.transforms import invert_rigid, transform_points

D = torch.float64


def _to_cam(cam2world: torch.Tensor, p_world: torch.Tensor) -> torch.Tensor:
    """World points (N, 3) into the camera frame of a (4, 4) cam2world, independently of the code."""
    R, t = cam2world[:3, :3], cam2world[:3, 3]
    return (p_world - t) @ R  # R^T (p - t) for row vectors


def _gl_look_at(eye, target, up) -> torch.Tensor:
    """An OpenGL camera (x right, y up, looking down -z) at ``eye`` looking at ``target``."""
    eye, target, up = (torch.tensor(v, dtype=D) for v in (eye, target, up))
    z = eye - target
    z = z / z.norm()  # backward
    x = torch.linalg.cross(up, z)
    x = x / x.norm()
    y = torch.linalg.cross(z, x)
    T = torch.eye(4, dtype=D)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


# --------------------------------------------------------------------------- OpenGL / Blender


def test_opengl_to_opencv_looks_at_the_target():
    eye, target, up = [1.0, 2.0, 5.0], [0.0, 0.5, 0.0], [0.0, 1.0, 0.0]
    T_gl = _gl_look_at(eye, target, up)
    T_cv = opengl_to_opencv_cam2world(T_gl)
    dist = math.dist(eye, target)
    # The target is straight ahead at depth = distance.
    p = _to_cam(T_cv, torch.tensor([target], dtype=D))[0]
    torch.testing.assert_close(p, torch.tensor([0.0, 0.0, dist], dtype=D))
    # A point above the target (world up) appears in the upper half of the image: y_cv < 0.
    above = _to_cam(T_cv, torch.tensor([[0.0, 1.5, 0.0]], dtype=D))[0]
    assert above[1] < 0 and above[2] > 0
    # The camera centre and the world frame are unchanged; the rotation stays proper.
    torch.testing.assert_close(T_cv[:3, 3], T_gl[:3, 3])
    assert torch.linalg.det(T_cv[:3, :3]).item() == pytest.approx(1.0)


def test_opengl_opencv_round_trip_and_blender_alias():
    T = torch.eye(4, dtype=D).repeat(3, 1, 1)
    T[:, :3, :3] = torch.from_numpy(Rotation.random(3, random_state=0).as_matrix())
    T[:, :3, 3] = torch.randn(3, 3, dtype=D)
    torch.testing.assert_close(opencv_to_opengl_cam2world(opengl_to_opencv_cam2world(T)), T)
    assert blender_to_opencv_cam2world is opengl_to_opencv_cam2world


# --------------------------------------------------------------------------- world2cam


def test_world2cam_cam2world_inverse():
    R = torch.from_numpy(Rotation.random(random_state=1).as_matrix())
    t = torch.tensor([0.3, -1.0, 2.0], dtype=D)
    w2c = torch.eye(4, dtype=D)
    w2c[:3, :3], w2c[:3, 3] = R, t
    c2w = world2cam_to_cam2world(w2c)
    torch.testing.assert_close(c2w @ w2c, torch.eye(4, dtype=D))
    torch.testing.assert_close(c2w[:3, 3], -R.T @ t)  # camera centre
    torch.testing.assert_close(cam2world_to_world2cam(c2w), w2c)


# --------------------------------------------------------------------------- PyTorch3D


def _pytorch3d_project(R, T, f, p, H, W, X):
    """PyTorch3D's documented NDC camera model, written out independently.

    X_view = X_world @ R + T (+X left, +Y up); x_ndc = f_x X/Z + p_x; the shorter image
    side spans NDC [-1, 1], NDC (+1, +1) is the top-left corner; screen space has (0, 0)
    at the top-left corner of the top-left pixel, so our pixel centre u = screen_x - 1/2.
    """
    Xv = X @ R + T
    x_ndc = f[0] * Xv[:, 0] / Xv[:, 2] + p[0]
    y_ndc = f[1] * Xv[:, 1] / Xv[:, 2] + p[1]
    s = min(H, W) / 2.0
    screen_x = W / 2.0 - x_ndc * s
    screen_y = H / 2.0 - y_ndc * s
    return torch.stack([screen_x - 0.5, screen_y - 0.5], dim=-1), Xv[:, 2]


@pytest.mark.parametrize("H,W", [(240, 320), (400, 300), (64, 64)])
def test_pytorch3d_to_opencv_projects_to_the_same_pixel(H, W):
    R = torch.from_numpy(Rotation.random(random_state=H).as_matrix())
    T = torch.tensor([0.2, -0.1, 4.0], dtype=D)
    f = torch.tensor([1.8, 2.1], dtype=D)
    p = torch.tensor([0.05, -0.1], dtype=D)
    # World points in front of the PyTorch3D camera: pick view-space points and map back.
    g = torch.Generator().manual_seed(0)
    Xv = torch.randn(20, 3, dtype=D, generator=g) * 0.5
    Xv[:, 2] = 2.0 + torch.rand(20, dtype=D, generator=g) * 3
    X = (Xv - T) @ R.T
    uv_ref, z_ref = _pytorch3d_project(R, T, f, p, H, W, X)

    K, c2w = pytorch3d_to_opencv(R, T, f, p, (H, W))
    assert K.shape == (3, 3) and c2w.shape == (4, 4)
    uv, z = project(transform_points(invert_rigid(c2w), X), K)
    torch.testing.assert_close(uv, uv_ref)
    torch.testing.assert_close(z, z_ref)
    assert torch.linalg.det(c2w[:3, :3]).item() == pytest.approx(1.0)
    # The image centre (p = 0) lands on (W - 1)/2, (H - 1)/2 in our convention.
    K0, _ = pytorch3d_to_opencv(R, T, f, torch.zeros(2, dtype=D), (H, W))
    assert (K0[0, 2].item(), K0[1, 2].item()) == ((W - 1) / 2, (H - 1) / 2)


def test_pytorch3d_half_pixel_flag_matches_pytorch3d_own_conversion():
    # PyTorch3D's opencv_from_cameras_projection: principal_point = -p * s + (W/2, H/2).
    H, W = 200, 300
    p = torch.tensor([0.1, 0.2], dtype=D)
    K, _ = pytorch3d_to_opencv(torch.eye(3, dtype=D), torch.zeros(3, dtype=D), 1.5, p, (H, W), half_pixel=False)
    s = min(H, W) / 2
    assert K[0, 2].item() == pytest.approx(W / 2 - 0.1 * s)
    assert K[1, 2].item() == pytest.approx(H / 2 - 0.2 * s)
    assert K[0, 0].item() == pytest.approx(1.5 * s) and K[1, 1].item() == pytest.approx(1.5 * s)
    K_hp, _ = pytorch3d_to_opencv(torch.eye(3, dtype=D), torch.zeros(3, dtype=D), 1.5, p, (H, W))
    torch.testing.assert_close(K - K_hp, torch.tensor([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]], dtype=D))


def test_pytorch3d_round_trip_batched():
    n = 4
    R = torch.from_numpy(Rotation.random(n, random_state=3).as_matrix())
    T = torch.randn(n, 3, dtype=D)
    f = torch.rand(n, 2, dtype=D) + 1
    p = torch.randn(n, 2, dtype=D) * 0.1
    size = torch.tensor([[120, 160]] * n)
    K, c2w = pytorch3d_to_opencv(R, T, f, p, size)
    assert K.shape == (n, 3, 3) and c2w.shape == (n, 4, 4)
    R2, T2, f2, p2 = opencv_to_pytorch3d(K, c2w, size)
    for a, b in [(R2, R), (T2, T), (f2, f), (p2, p)]:
        torch.testing.assert_close(a, b)


def test_pytorch3d_input_errors():
    with pytest.raises(GeometryError):
        pytorch3d_to_opencv(torch.eye(3), torch.zeros(4), 1.0, torch.zeros(2), (10, 10))
    with pytest.raises(GeometryError) as e:
        pytorch3d_to_opencv(torch.eye(3), torch.zeros(3), 1.0, torch.zeros(2), (0, 10))
    assert e.value.field == "image_size"
    K = torch.eye(3)
    K[0, 1] = 0.1
    with pytest.raises(GeometryError):
        opencv_to_pytorch3d(K, torch.eye(4), (10, 10))


# --------------------------------------------------------------------------- normalised intrinsics


def test_normalized_intrinsics_map_image_edges_and_centre():
    H, W = 48, 64
    K_norm = torch.tensor([[0.9, 0.0, 0.5], [0.0, 1.2, 0.5], [0.0, 0.0, 1.0]], dtype=D)
    K = normalized_intrinsics_to_pixels(K_norm, H, W)
    # The optical axis hits the image centre, (W - 1)/2, (H - 1)/2 with pixel centres at integers.
    uv, _ = project(torch.tensor([[0.0, 0.0, 1.0]], dtype=D), K)
    torch.testing.assert_close(uv[0], torch.tensor([(W - 1) / 2, (H - 1) / 2], dtype=D))
    # A ray through normalised x = 0 (left image edge) lands on u = -0.5, x = 1 on u = W - 0.5.
    for x_norm, u_expected in [(0.0, -0.5), (1.0, W - 0.5)]:
        X = (x_norm - 0.5) / 0.9
        uv, _ = project(torch.tensor([[X, 0.0, 1.0]], dtype=D), K)
        assert uv[0, 0].item() == pytest.approx(u_expected)
    torch.testing.assert_close(pixel_intrinsics_to_normalized(K, H, W), K_norm)
    with pytest.raises(GeometryError):
        normalized_intrinsics_to_pixels(K_norm, 0, W)


# --------------------------------------------------------------------------- NED (TartanAir)


def _ned_pose(yaw: float, pitch: float, position) -> torch.Tensor:
    """NED body pose: yaw about down (z), then pitch about right (y); x body = forward."""
    R = Rotation.from_euler("ZY", [yaw, pitch]).as_matrix()
    T = torch.eye(4, dtype=D)
    T[:3, :3] = torch.from_numpy(R)
    T[:3, 3] = torch.tensor(position, dtype=D)
    return T


def test_ned_identity_camera_looks_north():
    T = ned_to_opencv_cam2world(torch.eye(4, dtype=D), world="ned")
    # Camera forward (cv z) = north (NED x), right (cv x) = east (NED y), down (cv y) = NED z.
    torch.testing.assert_close(T[:3, 2], torch.tensor([1.0, 0, 0], dtype=D))
    torch.testing.assert_close(T[:3, 0], torch.tensor([0.0, 1, 0], dtype=D))
    torch.testing.assert_close(T[:3, 1], torch.tensor([0.0, 0, 1], dtype=D))
    # With the default OpenCV world, the identity stays the identity.
    torch.testing.assert_close(ned_to_opencv_cam2world(torch.eye(4, dtype=D)), torch.eye(4, dtype=D))


def test_ned_camera_facing_east_sees_a_point_to_the_east():
    pos = [10.0, -3.0, -1.5]  # NED: 1.5 m above the ground plane z = 0
    T_ned = _ned_pose(math.pi / 2, 0.0, pos)  # yaw +90 deg: facing east
    # Points in the NED world: 5 m east (ahead), and one further 1 m down (NED +z) and 2 m south.
    ahead = torch.tensor([[pos[0], pos[1] + 5, pos[2]]], dtype=D)
    down_right = torch.tensor([[pos[0] - 2, pos[1] + 5, pos[2] + 1]], dtype=D)
    K = torch.tensor([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]], dtype=D)
    for world in ["ned", "opencv"]:
        T_cv = ned_to_opencv_cam2world(T_ned, world=world)
        to_world = torch.eye(4, dtype=D)
        if world == "opencv":  # re-label the world points like the world axes: (east, down, north)
            to_world[:3, :3] = torch.tensor([[0.0, 1, 0], [0, 0, 1], [1, 0, 0]], dtype=D)
        pts = lambda p: p @ to_world[:3, :3].T  # noqa: E731
        uv, z = project(_to_cam(T_cv, pts(ahead)), K)
        torch.testing.assert_close(uv[0], torch.tensor([50.0, 40.0], dtype=D))
        assert z.item() == pytest.approx(5.0)
        # Facing east, south is to the right (u > cx) and NED down is image-down (v > cy).
        uv2, z2 = project(_to_cam(T_cv, pts(down_right)), K)
        assert uv2[0, 0] > 50 and uv2[0, 1] > 40 and z2.item() == pytest.approx(5.0)
        assert torch.linalg.det(T_cv[:3, :3]).item() == pytest.approx(1.0)


def test_ned_pitch_up_sees_points_above():
    T_ned = _ned_pose(0.0, math.radians(30), [0.0, 0.0, 0.0])  # pitch +30 deg about right: nose up
    T_cv = ned_to_opencv_cam2world(T_ned, world="ned")
    forward = T_cv[:3, 2]
    # Nose-up: forward has a negative NED z (up) component of sin 30.
    torch.testing.assert_close(forward, torch.tensor([math.cos(math.radians(30)), 0.0, -0.5], dtype=D))


def test_ned_relative_motion_is_preserved():
    a = _ned_pose(0.3, -0.1, [1.0, 2.0, 3.0])
    b = _ned_pose(-0.7, 0.2, [0.5, -1.0, 2.0])
    rel_ned = invert_rigid(a) @ b
    for world in ["ned", "opencv"]:
        A, B = ned_to_opencv_cam2world(a, world=world), ned_to_opencv_cam2world(b, world=world)
        rel = invert_rigid(A) @ B
        # Same relative motion, expressed in OpenCV camera axes.
        torch.testing.assert_close(rel, ned_to_opencv_cam2world(rel_ned))
        # Distances between camera centres are unchanged.
        assert (A[:3, 3] - B[:3, 3]).norm().item() == pytest.approx((a[:3, 3] - b[:3, 3]).norm().item())
    with pytest.raises(GeometryError):
        ned_to_opencv_cam2world(a, world="enu")
