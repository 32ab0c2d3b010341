"""Tests of the procedural 4D scene generator (dynamicverse.synthetic)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pytest
import torch

from dynamicverse.errors import DynamicVerseError
from dynamicverse.geometry import depth_to_pointmap
from dynamicverse.schemas import Frame, Scene
from dynamicverse.synthetic import (
    FLOOR_CODE,
    OBJECT_CODE,
    ROOM_HI,
    ROOM_LO,
    SyntheticFrames,
    build_world,
    camera_trajectory,
    intrinsics,
    make_scene,
)

H, W = 64, 96


def _quat_to_R(q: np.ndarray) -> np.ndarray:
    """wxyz -> rotation matrix, written independently of the module under test."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
        ]
    )


def _world_points(frame: Frame) -> np.ndarray:
    pts = depth_to_pointmap(
        torch.from_numpy(frame.depth.astype(np.float64)),
        torch.from_numpy(frame.K),
        torch.from_numpy(frame.cam2world),
    )
    return pts.numpy()


def _angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1) / 2
    return float(np.arccos(np.clip(c, -1, 1)))


@pytest.fixture(scope="module")
def small_scene() -> Scene:
    return make_scene(seed=7, num_frames=12, height=H, width=W, num_objects=3)


@pytest.fixture(scope="module")
def small_frames(small_scene) -> list[Frame]:
    return list(small_scene.frames)


# ---- API, metadata, laziness ------------------------------------------------------------


def test_scene_info_fields(small_scene):
    info = small_scene.info
    assert info.id == "synthetic-0007"
    assert info.source == "synthetic" and info.license == "CC0-1.0" and info.split == "train"
    assert info.modalities == ("depth", "instance_mask", "dynamic_mask")
    assert (info.num_frames, info.height, info.width, info.fps) == (12, H, W, 30.0)
    for name in ("depth", "instance_mask", "dynamic_mask"):
        assert info.provenance.modality_sources[name] == "ground_truth:synthetic"
    assert set(info.provenance.modality_sources.values()) == {"ground_truth:synthetic"}
    assert info.captions.scene is None and info.captions.camera is None and info.captions.summary is None
    assert info.quality.score is None
    assert [o.id for o in info.objects] == [1, 2, 3]
    assert [o.category for o in info.objects] == ["box", "box", "blob"]
    assert all(o.dynamic is True and o.caption is None for o in info.objects)
    for obj in info.objects:
        assert obj.boxes.frames.tolist() == list(range(12))
    assert make_scene(seed=7, num_frames=2, height=H, width=W, scene_id="my_scene").info.id == "my_scene"


def test_options_change_objects():
    rigid = make_scene(seed=1, num_frames=2, height=H, width=W, num_objects=2, nonrigid=False)
    assert [o.category for o in rigid.info.objects] == ["box", "box"]
    none = make_scene(seed=1, num_frames=2, height=H, width=W, num_objects=0)
    assert none.info.objects == []
    assert not none.frames[0].dynamic_mask.any()
    big = make_scene(seed=1, num_frames=2, height=H, width=W, num_objects=2, object_scale=2.0)
    small = make_scene(seed=1, num_frames=2, height=H, width=W, num_objects=2, object_scale=1.0)
    for ob, os_ in zip(big.info.objects, small.info.objects):
        np.testing.assert_allclose(ob.boxes.size[0], 2.0 * os_.boxes.size[0])
    with pytest.raises(DynamicVerseError):
        make_scene(num_frames=2, height=H, width=W, camera_motion="zoom")
    with pytest.raises(ValueError):
        make_scene(num_frames=2, height=H, width=W, object_scale=0.0)


def test_frames_are_a_lazy_sequence(small_scene, small_frames):
    frames = small_scene.frames
    assert isinstance(frames, Sequence) and isinstance(frames, SyntheticFrames)
    assert len(frames) == 12
    last = frames[-1]
    assert last.index == 11 and np.array_equal(last.rgb, small_frames[11].rgb)
    sub = frames[2:5]
    assert len(sub) == 3 and [f.index for f in sub] == [2, 3, 4]
    with pytest.raises(IndexError):
        frames[12]
    # Iterating twice gives identical frames (nothing random at render time).
    again = list(frames)
    for a, b in zip(small_frames, again):
        for name in ("rgb", "depth", "instance_mask", "dynamic_mask", "cam2world", "K"):
            assert np.array_equal(getattr(a, name), getattr(b, name))


def test_frames_validate_and_iterate(small_scene, small_frames):
    count = 0
    for i, frame in enumerate(small_scene.iter_frames()):
        assert isinstance(frame, Frame)
        assert frame.index == i and frame.timestamp == pytest.approx(i / 30.0)
        assert frame.rgb.shape == (H, W, 3) and frame.rgb.dtype == np.uint8
        assert frame.depth.dtype == np.float32 and frame.instance_mask.dtype == np.uint16
        assert frame.dynamic_mask.dtype == np.bool_
        assert frame.depth.min() > 0  # closed room: every pixel valid
        count += 1
    assert count == 12
    K = intrinsics(H, W)
    assert K[0, 0] == K[1, 1] == pytest.approx(0.8 * W)
    assert (K[0, 2], K[1, 2]) == ((W - 1) / 2, (H - 1) / 2)
    for f in small_frames:
        assert np.array_equal(f.K, K)


def test_determinism_per_seed():
    a = make_scene(seed=11, num_frames=3, height=H, width=W)
    b = make_scene(seed=11, num_frames=3, height=H, width=W)
    c = make_scene(seed=12, num_frames=3, height=H, width=W)
    for fa, fb, fc in zip(a.frames, b.frames, c.frames):
        for name in ("rgb", "depth", "instance_mask", "dynamic_mask", "cam2world"):
            assert np.array_equal(getattr(fa, name), getattr(fb, name))
        assert not np.array_equal(fa.rgb, fc.rgb)
        assert not np.array_equal(fa.cam2world, fc.cam2world)
    for oa, ob in zip(a.info.objects, b.info.objects):
        assert np.array_equal(oa.boxes.center, ob.boxes.center) and oa.frames == ob.frames


def test_camera_trajectory_matches_frames(small_scene, small_frames):
    traj = camera_trajectory(7, 12, "orbit")
    assert traj.shape == (12, 4, 4) and traj.dtype == np.float64
    for i, f in enumerate(small_frames):
        assert np.array_equal(f.cam2world, traj[i])


# ---- geometry ---------------------------------------------------------------------------


def test_depth_is_z_depth_on_room_planes(small_frames):
    world = build_world(seed=7, num_frames=12, height=H, width=W, num_objects=3)
    planes = {0: (0, ROOM_LO[0]), 1: (0, ROOM_HI[0]), 2: (1, ROOM_LO[1]), 3: (1, ROOM_HI[1]), 4: (2, ROOM_LO[2]), 5: (2, ROOM_HI[2])}
    seen_floor = 0
    for i in (0, 6, 11):
        surface = world.render(i, rgb=False)["surface"]
        pts = _world_points(small_frames[i])
        for code, (axis, value) in planes.items():
            sel = surface == code
            if code == FLOOR_CODE:
                seen_floor += int(sel.sum())
            if sel.any():
                err = np.abs(pts[sel][:, axis] - value)
                assert err.max() < 1e-4, (i, code, err.max())
    assert seen_floor > 100


def test_multi_view_consistency_of_static_surfaces(small_frames):
    world = build_world(seed=7, num_frames=12, height=H, width=W, num_objects=3)
    K = intrinsics(H, W)
    for i, j in ((0, 5), (3, 11)):
        fi, fj = small_frames[i], small_frames[j]
        static_i = world.render(i, rgb=False)["surface"] < OBJECT_CODE
        static_j = world.render(j, rgb=False)["surface"] < OBJECT_CODE
        pts = _world_points(fi)[static_i]
        w2c = np.linalg.inv(fj.cam2world)
        cam = pts @ w2c[:3, :3].T + w2c[:3, 3]
        z = cam[:, 2]
        u = K[0, 0] * cam[:, 0] / z + K[0, 2]
        v = K[1, 1] * cam[:, 1] / z + K[1, 2]
        ui, vi = np.rint(u).astype(int), np.rint(v).astype(int)
        inside = (z > 0) & (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
        assert inside.sum() > 0.3 * len(z)
        ui, vi, z = ui[inside], vi[inside], z[inside]
        keep = static_j[vi, ui]
        rel = np.abs(fj.depth[vi, ui][keep] - z[keep]) / z[keep]
        assert np.median(rel) < 0.005
        assert np.mean(rel < 0.03) > 0.9
        # Texture is fixed to the world: colours agree at corresponding pixels.
        diff = np.abs(fj.rgb[vi, ui][keep].astype(int) - fi.rgb[static_i][inside][keep].astype(int)).mean(axis=1)
        assert np.median(diff) < 20


def test_instance_pixels_lie_in_their_boxes(small_scene, small_frames):
    objects = {o.id: o for o in small_scene.info.objects}
    checked = 0
    for i, frame in enumerate(small_frames):
        pts = _world_points(frame)
        for k, obj in objects.items():
            sel = frame.instance_mask == k
            if not sel.any():
                continue
            R = _quat_to_R(obj.boxes.rotation[i])
            local = (pts[sel] - obj.boxes.center[i]) @ R
            half = obj.boxes.size[i] / 2
            assert np.all(np.abs(local) <= half + 1e-4), (i, k, (np.abs(local) - half).max())
            if obj.category == "blob":  # exactly on the ellipsoid surface
                r = np.linalg.norm(local / half, axis=1)
                assert np.abs(r - 1).max() < 1e-4
            else:  # on the box surface: one coordinate at +-half
                assert np.all(np.min(np.abs(np.abs(local) - half), axis=1) < 1e-4)
            checked += int(sel.sum())
    assert checked > 200


def test_box_sizes_and_dynamic_mask(small_scene, small_frames):
    for obj in small_scene.info.objects:
        sizes = obj.boxes.size
        if obj.category == "box":
            assert np.array_equal(sizes, np.broadcast_to(sizes[0], sizes.shape))
        else:
            assert np.ptp(sizes, axis=0).max() > 1e-3  # the blob deforms
        # it moves and rotates
        assert np.linalg.norm(obj.boxes.center[-1] - obj.boxes.center[0]) > 0.05
        assert _angle(_quat_to_R(obj.boxes.rotation[0]), _quat_to_R(obj.boxes.rotation[-1])) > 0.05
        assert np.allclose(np.linalg.norm(obj.boxes.rotation, axis=1), 1)
    for frame in small_frames:
        assert np.array_equal(frame.dynamic_mask, frame.instance_mask > 0)
        assert set(np.unique(frame.instance_mask).tolist()) <= {0, 1, 2, 3}


@pytest.mark.parametrize(
    "seed, motion, scale",
    [(7, "orbit", 1.0), (2, "rotation", 1.0), (5, "translation", 1.5), (3, "orbit", 2.0)],
)
def test_visibility_frames_match_masks(seed, motion, scale):
    T = 30
    scene = make_scene(seed=seed, num_frames=T, height=48, width=80, num_objects=3, camera_motion=motion, object_scale=scale)
    world = scene.frames.world
    expected: dict[int, list[int]] = {o.id: [] for o in scene.info.objects}
    for i in range(T):
        mask = world.render(i, rgb=False)["instance_mask"]
        for k in np.unique(mask):
            if k:
                expected[int(k)].append(i)
    assert {o.id: o.frames for o in scene.info.objects} == expected


def test_visibility_covers_partial_cases():
    """At least one of these objects leaves or enters the view, so visibility is not trivial."""
    partial = 0
    for seed in (2, 5):
        scene = make_scene(seed=seed, num_frames=90, height=24, width=40, num_objects=3, camera_motion="rotation", fps=10.0)
        world = scene.frames.world
        for obj in scene.info.objects:
            if 0 < len(obj.frames) < 90:
                partial += 1
                i = obj.frames[0]
                assert (world.render(i, rgb=False)["instance_mask"] == obj.id).any()
                missing = sorted(set(range(90)) - set(obj.frames))
                assert not (world.render(missing[0], rgb=False)["instance_mask"] == obj.id).any()
    assert partial > 0


def test_camera_never_inside_objects_or_furniture():
    for motion in ("orbit", "rotation", "translation", "static"):
        for scale in (1.0, 2.5):
            world = build_world(seed=4, num_frames=300, height=8, width=8, num_objects=3, camera_motion=motion, object_scale=scale, fps=10.0)
            eye = world.cam2world[:, :3, 3]
            assert np.all((eye > ROOM_LO + 0.5) & (eye < ROOM_HI - 0.5))
            for j, obj in enumerate(world.objects):
                gap = np.linalg.norm(eye - world.centers[j], axis=1) - np.linalg.norm(world.sizes[j] / 2, axis=1)
                assert gap.min() > 0.2, (motion, scale, gap.min())
            for furn in world.furniture:
                local = (eye - furn.center) @ furn.R
                assert np.all(np.max(np.abs(local) - furn.half, axis=1) > 0.2)


# ---- camera motion types ----------------------------------------------------------------


def _motion_stats(motion: str, T: int = 30) -> tuple[float, float]:
    traj = camera_trajectory(9, T, motion)
    trans = max(float(np.linalg.norm(traj[i, :3, 3] - traj[0, :3, 3])) for i in range(T))
    rot = max(_angle(traj[0, :3, :3], traj[i, :3, :3]) for i in range(T))
    return trans, rot


def test_camera_motion_types():
    t, r = _motion_stats("orbit")
    assert t > 0.3 and r > 0.1
    t, r = _motion_stats("static")
    assert t < 0.01 and r < 0.003
    t, r = _motion_stats("rotation")
    assert r > 0.1 and r * 3.5 > 5 * t  # rotation-induced motion dominates (scene depth ~3.5 m)
    t, r = _motion_stats("translation")
    assert t > 0.3 and t > 5 * r * 3.5
    for motion in ("orbit", "rotation", "translation", "static"):
        traj = camera_trajectory(9, 30, motion)
        R = traj[:, :3, :3]
        assert np.allclose(np.swapaxes(R, 1, 2) @ R, np.eye(3), atol=1e-9)
        assert np.allclose(np.linalg.det(R), 1)
        # smooth: no frame-to-frame jumps
        steps = np.linalg.norm(np.diff(traj[:, :3, 3], axis=0), axis=1)
        assert steps.max() < 0.1


# ---- image content ----------------------------------------------------------------------


def test_texture_is_trackable():
    cv2 = pytest.importorskip("cv2")
    scene = make_scene(seed=0, num_frames=4, height=256, width=448)
    world = scene.frames.world
    f0, f3 = scene.frames[0], scene.frames[3]
    g0 = cv2.cvtColor(f0.rgb, cv2.COLOR_RGB2GRAY)
    g3 = cv2.cvtColor(f3.rgb, cv2.COLOR_RGB2GRAY)
    corners = cv2.goodFeaturesToTrack(g0, maxCorners=2000, qualityLevel=0.01, minDistance=5)
    assert corners is not None and len(corners) >= 300
    tracked, status, _ = cv2.calcOpticalFlowPyrLK(g0, g3, corners, None, winSize=(21, 21), maxLevel=3)
    assert status.mean() > 0.8
    # Lucas-Kanade agrees with the ground-truth motion of the surface points.
    px = np.rint(corners[:, 0]).astype(int)
    truth = world.correspondences(0, 3)["uv"][px[:, 1], px[:, 0]]
    err = np.linalg.norm(tracked[:, 0] - truth, axis=1)[status[:, 0] == 1]
    assert np.median(err) < 0.5 and np.mean(err < 1.0) > 0.7


def test_large_frame_renders():
    scene = make_scene(seed=1, num_frames=1, height=480, width=854)
    frame = scene.frames[0]
    assert frame.rgb.shape == (480, 854, 3) and frame.depth.shape == (480, 854)
    assert frame.depth.min() > 0


def test_partial_trace_agrees_with_full_trace():
    world = build_world(seed=3, num_frames=4, height=H, width=W, num_objects=3)
    for i in range(4):
        t, code, *_ = world.trace(i)
        for rect, step in (((5, 40, 7, 90), 1), ((0, H - 1, 0, W - 1), 4), ((3, 60, 11, 50), 3)):
            tp, cp, *_ = world.trace(i, rect, step)
            v0, v1, u0, u1 = rect
            assert np.array_equal(tp, t[v0 : v1 + 1 : step, u0 : u1 + 1 : step])
            assert np.array_equal(cp, code[v0 : v1 + 1 : step, u0 : u1 + 1 : step])


def test_correspondences_follow_objects():
    world = build_world(seed=7, num_frames=12, height=H, width=W, num_objects=3)
    i, j = 2, 6
    corr = world.correspondences(i, j)
    target = world.render(j, rgb=False)
    uv = np.rint(corr["uv"]).astype(int)
    for k in (1, 2, 3):
        sel = corr["surface"] == OBJECT_CODE + k
        if not sel.any():
            continue
        u, v, z = uv[sel][:, 0], uv[sel][:, 1], corr["depth"][sel]
        inside = (z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        u, v, z = u[inside], v[inside], z[inside]
        unoccluded = np.abs(target["depth"][v, u] - z) < 0.02 * z
        # where the point is not hidden, it lands on the same object
        assert unoccluded.sum() > 10
        assert np.mean(target["instance_mask"][v, u][unoccluded] == k) > 0.9
    poses = world.object_poses(0)
    assert np.allclose(poses[:, :3, 3], world.centers[0])
    assert np.allclose(poses[:, :3, :3], np.stack([_quat_to_R(q) for q in world.quaternions[0]]))
