"""Quality features of the filtering step: each moves the right way on inputs made to differ in
exactly what it measures (blurred vs sharp frames, jerky vs smooth cameras, fisheye vs pinhole
images, near vs far depth, zooming vs fixed focal length)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from dynamicverse.filtering import features as F
from dynamicverse.synthetic import build_world, camera_trajectory


@pytest.fixture(scope="module")
def room():
    """Six frames (120 x 160) of a synthetic room seen by a static camera: rgb, depth, the world."""
    world = build_world(3, 6, 120, 160, camera_motion="static")
    renders = [world.render(i) for i in range(6)]
    return np.stack([r["rgb"] for r in renders]), np.stack([r["depth"] for r in renders]), world


def stripes(height: int = 240, width: int = 400) -> np.ndarray:
    """A pinhole view of a plane with horizontal stripes on one half and vertical ones on the
    other (long straight edges that never cross), under a perspective homography."""
    rng = np.random.default_rng(0)
    plane = np.zeros((2 * height, 2 * width), np.uint8)
    plane[:height] = ((np.arange(height) // 16 % 2) * 150 + 50)[:, None]
    plane[height:] = ((np.arange(2 * width) // 16 % 2) * 150 + 50)[None, :]
    plane = np.clip(plane + rng.normal(0, 8, plane.shape), 0, 255).astype(np.uint8)
    corners = np.float32([[0, 0], [2 * width, 0], [2 * width, 2 * height], [0, 2 * height]])
    seen = np.float32([[-60, -30], [width + 50, -12], [width + 90, height + 40], [-40, height + 60]])
    grey = cv2.warpPerspective(plane, cv2.getPerspectiveTransform(corners, seen), (width, height), borderMode=cv2.BORDER_REFLECT)
    return np.dstack([grey] * 3)


def fisheye(image: np.ndarray, half_fov_deg: float) -> np.ndarray:
    """``image`` (a pinhole view) as an equidistant fisheye (``r = f theta``) whose half diagonal
    sees ``half_fov_deg`` degrees off axis; the pinhole image is cropped to the same corners."""
    H, W = image.shape[:2]
    R, theta_max = 0.5 * math.hypot(W, H), math.radians(half_fov_deg)
    f_fisheye, f_pinhole = R / theta_max, R / math.tan(theta_max)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    x, y = u - (W - 1) / 2, v - (H - 1) / 2
    r = np.hypot(x, y)
    scale = np.where(r > 0, f_pinhole * np.tan(r / f_fisheye) / np.maximum(r, 1e-9), f_pinhole / f_fisheye)
    mx, my = ((W - 1) / 2 + x * scale).astype(np.float32), ((H - 1) / 2 + y * scale).astype(np.float32)
    return cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def division_lambda_of_fisheye(half_fov_deg: float) -> float:
    """The division-model coefficient equivalent to :func:`fisheye` at the corners: the pinhole
    radius over the fisheye radius grows by ``tan(theta_max) / theta_max`` from the centre to the
    corner, and ``1 / (1 + lambda)`` must match that growth."""
    theta_max = math.radians(half_fov_deg)
    return theta_max / math.tan(theta_max) - 1


def jitter(cam2world: np.ndarray, sigma_m: float, seed: int = 0) -> np.ndarray:
    """Poses with white noise: ``sigma_m`` metres on positions, ``sigma_m / 2`` radians of rotation."""
    rng = np.random.default_rng(seed)
    out = cam2world.copy()
    out[:, :3, 3] += rng.normal(0, sigma_m, (len(out), 3))
    for t in range(len(out)):
        out[t, :3, :3] = out[t, :3, :3] @ cv2.Rodrigues(rng.normal(0, sigma_m / 2, 3))[0]
    return out


def zoom_clip(world, renders, zoom: float) -> F.VideoClip:
    """A clip whose frames are the static renders magnified about the centre by ``1 .. 1 + zoom``
    (a zoom lens: the focal length grows by that factor), with the world's shared intrinsics."""
    H, W = world.height, world.width
    rgb, depth = renders
    T = len(rgb)
    frames, depths = [], []
    for t in range(T):
        s = 1 + zoom * t / (T - 1)
        M = np.array([[s, 0, (W - 1) / 2 * (1 - s)], [0, s, (H - 1) / 2 * (1 - s)]])
        frames.append(cv2.warpAffine(rgb[t], M, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT))
        depths.append(cv2.warpAffine(depth[t], M, (W, H), flags=cv2.INTER_NEAREST))
    K = np.tile(world.K, (T, 1, 1))
    return F.VideoClip(np.stack(frames), np.arange(T), world.cam2world[:T], K, np.stack(depths))


# -- blur ---------------------------------------------------------------------------------


def test_blur_grows_as_frames_are_blurred(room):
    frames = room[0]
    values = [F.blur(np.stack([cv2.GaussianBlur(f, (0, 0), s) if s else f for f in frames])) for s in (0, 1.0, 2.0, 4.0)]
    assert values[0] < 0.2  # the synthetic renders are sharp
    assert values == sorted(values) and values[-1] - values[0] > 0.5
    assert all(0 <= v <= 1 for v in values)


def test_laplacian_variance_is_measured_at_a_bounded_size():
    rng = np.random.default_rng(0)
    small = rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)
    large = cv2.resize(small, (1280, 960), interpolation=cv2.INTER_NEAREST)  # short side 960 -> shrunk to 480
    assert F.laplacian_variance(large) == pytest.approx(F.laplacian_variance(cv2.resize(large, (640, 480), interpolation=cv2.INTER_AREA)))


# -- camera-motion smoothness -------------------------------------------------------------


@pytest.mark.parametrize("motion", ["orbit", "rotation", "translation", "static"])
def test_motion_smoothness_drops_with_camera_shake(motion):
    smooth = camera_trajectory(0, 40, motion)
    values = [F.motion_smoothness(jitter(smooth, sigma)) for sigma in (0.0, 0.003, 0.03)]
    assert values[0] > 0.95
    assert values[0] > values[1] > values[2]
    assert values[2] < 0.35  # mostly shake: close to the white-noise value 1 / (1 + 3)


def test_motion_smoothness_does_not_depend_on_speed():
    slow, fast = camera_trajectory(0, 40, "orbit", fps=60.0), camera_trajectory(0, 40, "orbit", fps=15.0)
    assert F.motion_smoothness(slow) > 0.99 and F.motion_smoothness(fast) > 0.99


@pytest.mark.parametrize("motion", ["rotation", "orbit", "translation"])
def test_motion_smoothness_from_the_frames_drops_with_camera_shake(motion):
    """Before the reconstruction (no cameras) the homography chain ranks the same renders as
    the cameras do: smooth above lightly shaken above mostly shaken, which nears 1 / (1 + 3)."""
    world = build_world(3, 16, 96, 128, camera_motion=motion)
    smooth = world.cam2world.copy()
    values = []
    for sigma in (0.0, 0.003, 0.03):
        world.cam2world = jitter(smooth, sigma)
        frames = np.stack([world.render(i)["rgb"] for i in range(16)])
        report = F.compute_features(F.VideoClip(frames, np.arange(16)), ["motion_smoothness"])
        assert report.methods["motion_smoothness"] == "homography_chain_jerk:dis:medium"
        values.append(report.values["motion_smoothness"])
    assert values[0] > 0.6 and values[0] > values[1] > values[2]
    assert values[2] < 0.3


def _warped(homographies, size=(360, 480)) -> np.ndarray:
    """(N, H, W, 3) views of one textured plane through the given (N, 3, 3) homographies."""
    rng = np.random.default_rng(0)
    texture = cv2.resize((rng.random((175, 225, 3)) * 255).astype(np.uint8), (900, 700), interpolation=cv2.INTER_CUBIC)
    return np.stack([cv2.warpPerspective(texture, H, (size[1], size[0])) for H in homographies])


def test_image_motion_jerkiness_of_known_homographies():
    """Pans and zooms at constant speed measure ~0, whatever the speed; white-noise shake ~3."""
    rng = np.random.default_rng(1)

    def shift(x, y):
        return np.array([[1, 0, x], [0, 1, y], [0, 0, 1.0]])

    def zoom(s):
        return np.array([[s, 0, 240 * (1 - s)], [0, s, 180 * (1 - s)], [0, 0, 1.0]])

    slow = [shift(-100 - 3 * t, -100) for t in range(12)]
    fast = [shift(-100 - 12 * t, -100 - 2 * t) for t in range(12)]
    zooming = [zoom(1 + 0.02 * t) @ shift(-100, -100) for t in range(12)]
    shaking = [shift(-100 + rng.normal(0, 2), -100 + rng.normal(0, 2)) for _ in range(12)]
    for smooth in (slow, fast, zooming):
        assert F.image_motion_jerkiness(_warped(smooth)) < 0.05
    assert 2.0 < F.image_motion_jerkiness(_warped(shaking)) < 4.0
    with pytest.raises(ValueError, match="at least 4 frames"):
        F.image_motion_jerkiness(_warped(slow[:3]))


def test_motion_smoothness_needs_four_frames():
    with pytest.raises(ValueError, match="at least 4 frames"):
        F.motion_jerkiness(np.tile(np.eye(4), (3, 1, 1)))


# -- non-perspective distortion -----------------------------------------------------------


def test_pinhole_stripes_measure_no_distortion():
    assert F.distortion_coefficient(stripes()[None]) == 0.0
    assert F.distortion(stripes()[None]) == 0.0


@pytest.mark.parametrize("half_fov", [30, 45, 60])
def test_fisheye_distortion_is_recovered_by_the_plumb_line_estimate(half_fov):
    image = fisheye(stripes(), half_fov)
    assert F.distortion_coefficient(image[None]) == pytest.approx(division_lambda_of_fisheye(half_fov), abs=0.03)


def test_distortion_grows_with_the_fisheye_field_of_view():
    values = [F.distortion(stripes()[None])] + [F.distortion(fisheye(stripes(), fov)[None]) for fov in (30, 45, 60)]
    assert values == sorted(values) and values[0] == 0.0 and values[-1] > 0.8


def test_distortion_of_a_synthetic_room_is_zero(room):
    assert F.distortion(room[0]) == 0.0  # a pinhole render: its straight edges need no undistortion


def test_distortion_is_unknown_without_straight_edges():
    y, x = np.mgrid[0:120, 0:160]
    rings = ((np.hypot(x - 80, y - 60) // 8 % 2) * 200 + 20).astype(np.uint8)
    assert np.isnan(F.distortion(np.dstack([rings] * 3)[None]))


# -- proximal depth -----------------------------------------------------------------------


def test_proximal_depth_counts_the_share_of_near_pixels(room):
    depth = room[1]  # the room is 2-12 m from the camera
    assert F.proximal_depth(depth) == 0.0
    assert F.proximal_depth(depth * 0.1) > F.proximal_depth(depth * 0.2) > F.proximal_depth(depth)
    half = np.full((2, 10, 10), 3.0, np.float32)
    half[:, :5] = 0.3
    assert F.proximal_depth(half) == pytest.approx(0.5)
    half[:, :, :2] = 0  # invalid pixels are not counted
    assert F.proximal_depth(half) == pytest.approx(0.5)
    assert np.isnan(F.proximal_depth(np.zeros((2, 4, 4), np.float32)))


# -- focal-length stability ---------------------------------------------------------------


def test_focal_stability_from_per_frame_intrinsics():
    K = np.tile(np.diag([100.0, 100.0, 1.0]), (5, 1, 1))
    assert F.focal_stability(F.log_focal_of_intrinsics(K)) == 1.0
    K[:, 0, 0] = K[:, 1, 1] = 100 * np.array([1.0, 1.05, 1.1, 1.15, 1.2])
    expected = math.exp(-np.std(np.log(K[:, 0, 0])) / F.FOCAL_SPREAD_SCALE)
    assert F.focal_stability(F.log_focal_of_intrinsics(K)) == pytest.approx(expected)
    clip = F.VideoClip(np.zeros((5, 8, 8, 3), np.uint8), np.arange(5), np.tile(np.eye(4), (5, 1, 1)), K)
    report = F.compute_features(clip, ["focal_stability"])
    assert report.values["focal_stability"] == pytest.approx(expected) and report.methods["focal_stability"] == "per_frame_K"


@pytest.mark.parametrize("zoom", [0.1, 0.25])
def test_focal_reestimates_recover_a_zoom_hidden_behind_a_shared_focal_length(room, zoom):
    world = room[2]
    fixed = F.reestimated_log_focal(zoom_clip(world, room[:2], 0.0))
    zoomed = F.reestimated_log_focal(zoom_clip(world, room[:2], zoom))
    truth = np.log(1 + zoom * np.arange(6) / 5)
    assert np.abs(fixed).max() < 0.01
    assert np.abs(zoomed - truth).max() < 0.01
    assert F.focal_stability(fixed) > 0.95 > F.focal_stability(zoomed)
    report = F.compute_features(zoom_clip(world, room[:2], zoom), ["focal_stability"])
    assert report.methods["focal_stability"] == "flow_reestimate:dis:medium"
    assert report.values["focal_stability"] == pytest.approx(F.focal_stability(truth), abs=0.05)


# -- the feature report -------------------------------------------------------------------


def test_features_without_depth_or_cameras_are_missing_with_a_reason(room):
    clip = F.VideoClip(room[0], np.arange(6))
    report = F.compute_features(clip)
    assert set(report.values) <= {"blur", "distortion", "motion_smoothness"} and "blur" in report.values
    assert set(report.missing) >= {"proximal_depth", "focal_stability"}
    assert "no depth" in report.missing["proximal_depth"]
    assert report.methods["motion_smoothness"] == "homography_chain_jerk:dis:medium"  # from the frames
    three = F.compute_features(F.VideoClip(room[0][:3], np.arange(3)), ["motion_smoothness"])
    assert three.missing == {"motion_smoothness": "fewer than 4 frames"}


def test_compute_features_rejects_unknown_names(room):
    with pytest.raises(ValueError, match="unknown quality features"):
        F.compute_features(F.VideoClip(room[0], np.arange(6)), ["sharpness"])


def test_load_clip_samples_evenly_and_keeps_every_camera(room):
    rgb, depth, world = room
    clip = F.load_clip(6, lambda t: rgb[t], max_frames=3, cam2world=world.cam2world, K=np.tile(world.K, (6, 1, 1)), load_depth=lambda t: depth[t])
    assert clip.indices.tolist() == [0, 2, 5]
    assert clip.frames.shape == (3, 120, 160, 3) and clip.depth.dtype == np.float32 and len(clip.cam2world) == 6
    assert np.array_equal(clip.frames[1], rgb[clip.indices[1]])


def test_clip_facts_read_the_geometry_producers():
    truth = {"K": "ground_truth:sintel", "depth": "ground_truth:sintel"}
    reconstructed = {"K": "dynamic_ba:depth_prior=constant:1,tracker=lucas_kanade", "depth": "dynamic_ba:depth_prior=constant:1,tracker=lucas_kanade"}
    assert F.clip_facts(truth) == {"K_measured_per_frame": True, "depth_is_metric": True}
    assert F.clip_facts(reconstructed) == {"K_measured_per_frame": False, "depth_is_metric": False}
    clip = F.VideoClip(np.zeros((2, 8, 8, 3), np.uint8), np.arange(2), depth=np.ones((2, 8, 8), np.float32), depth_is_metric=False)
    assert F.compute_features(clip, ["proximal_depth"]).missing == {"proximal_depth": "the depth has no metric scale"}
