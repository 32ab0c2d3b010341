"""Geometric consistency of dynamicverse.loaders.transforms on a small synthetic clip."""

from __future__ import annotations

import itertools

import pytest
import torch

from dynamicverse.errors import GeometryError
from dynamicverse.geometry import depth_to_pointmap, invert_rigid, pixel_grid, project, transform_points
from dynamicverse.geometry.rotations import quaternion_wxyz_to_matrix
from dynamicverse.loaders.transforms import (
    CenterCrop,
    Compose,
    Crop,
    HorizontalFlip,
    RandomCrop,
    RandomHorizontalFlip,
    Resize,
)

T, H, W = 3, 12, 18


def _random_rotation(g: torch.Generator) -> torch.Tensor:
    q, r = torch.linalg.qr(torch.randn(3, 3, generator=g, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r))
    if torch.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def make_item(seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    depth = 1.0 + 4.0 * torch.rand(T, H, W, generator=g)
    depth[torch.rand(T, H, W, generator=g) < 0.1] = 0.0  # some invalid pixels
    K = torch.zeros(T, 3, 3)
    for t in range(T):
        K[t] = torch.tensor([[20.0 + t, 0.3, 8.3 + 0.1 * t], [0.0, 22.0 - t, 5.7], [0.0, 0.0, 1.0]])
    cam2world = torch.eye(4, dtype=torch.float64).repeat(T, 1, 1)
    for t in range(T):
        cam2world[t, :3, :3] = _random_rotation(g)
        cam2world[t, :3, 3] = torch.randn(3, generator=g, dtype=torch.float64)
    cam2world = cam2world.float()
    pointmap = depth_to_pointmap(depth, K, cam2world)
    instance_mask = torch.zeros(T, H, W, dtype=torch.int32)
    instance_mask[:, 2:7, 3:9] = 1
    instance_mask[:, 6:11, 10:17] = 2
    q = torch.tensor([[0.8, -0.2, 0.5, 0.1], [-0.3, 0.6, -0.1, 0.7]])  # second one has w < 0
    q = q / q.norm(dim=-1, keepdim=True)
    boxes = torch.zeros(T, 2, 10)
    for t in range(T):
        boxes[t, 0, :6] = torch.tensor([0.5 + 0.1 * t, -1.0, 3.0, 1.0, 0.5, 2.0])
        boxes[t, 1, :6] = torch.tensor([-2.0, 0.3, 1.0 - 0.2 * t, 0.4, 0.8, 0.3])
        boxes[t, :, 6:] = q
    return {
        "scene_id": "synthetic-0",
        "frame_index": torch.arange(T, dtype=torch.int64) * 2,
        "timestamp": torch.arange(T, dtype=torch.float64) * 0.1,
        "rgb": torch.randint(0, 256, (T, 3, H, W), generator=g, dtype=torch.uint8),
        "depth": depth,
        "depth_confidence": torch.rand(T, H, W, generator=g),
        "K": K,
        "cam2world": cam2world,
        "pointmap": pointmap,
        "instance_mask": instance_mask,
        "dynamic_mask": instance_mask == 2,
        "boxes3d": boxes,
        "boxes3d_valid": torch.tensor([[True, True], [True, False], [False, True]]),
        "objects": {"ids": torch.tensor([1, 2]), "categories": ["car", "person"]},
        "captions": {"scene": "a street", "camera": None, "summary": None},
        "extra_unknown_key": [1, 2, 3],
    }


def reprojection(item: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(pixel error (T,H,W,2), camera-frame z of the pointmap (T,H,W), valid mask)."""
    P = item["pointmap"].to(torch.float64)
    Tn, h, w, _ = P.shape
    cam = transform_points(invert_rigid(item["cam2world"].to(torch.float64)), P.reshape(Tn, -1, 3))
    uv, z = project(cam, item["K"].to(torch.float64))
    err = uv.reshape(Tn, h, w, 2) - pixel_grid(h, w, dtype=torch.float64)
    valid = torch.isfinite(P).all(-1)
    return err, z.reshape(Tn, h, w), valid


def assert_consistent(item: dict, tol_px: tuple[float, float] = (1e-3, 1e-3)) -> None:
    err, z, valid = reprojection(item)
    depth = item["depth"].to(torch.float64)
    assert torch.equal(valid, depth > 0), "pointmap NaN exactly where depth is invalid"
    assert valid.any()
    assert err[valid][:, 0].abs().max() <= tol_px[0]
    assert err[valid][:, 1].abs().max() <= tol_px[1]
    torch.testing.assert_close(z[valid], depth[valid], rtol=1e-5, atol=1e-5)


def world_points(seed: int = 1, n: int = 50) -> torch.Tensor:
    """(T, n, 3) world points, row t in front of camera t of make_item (depth 1..4 m)."""
    item = make_item()
    g = torch.Generator().manual_seed(seed)
    uv = torch.rand(T, n, 2, generator=g, dtype=torch.float64) * torch.tensor([W - 1.0, H - 1.0])
    z = 1.0 + 3.0 * torch.rand(T, n, generator=g, dtype=torch.float64)
    from dynamicverse.geometry import unproject

    cam = unproject(uv, z, item["K"].to(torch.float64))
    return transform_points(item["cam2world"].to(torch.float64), cam)


def project_world(item: dict, points: torch.Tensor) -> torch.Tensor:
    cam = transform_points(invert_rigid(item["cam2world"].to(torch.float64)), points)
    uv, _ = project(cam, item["K"].to(torch.float64))
    return uv


def box_corners(boxes: torch.Tensor) -> torch.Tensor:
    """(..., 10) boxes -> (..., 8, 3) corners."""
    signs = torch.tensor(list(itertools.product([-1.0, 1.0], repeat=3)), dtype=boxes.dtype)
    R = quaternion_wxyz_to_matrix(boxes[..., 6:10])
    local = signs * boxes[..., None, 3:6] / 2
    return boxes[..., None, 0:3] + local @ R.transpose(-1, -2)


def assert_items_equal(a: dict, b: dict, atol: float = 0.0) -> None:
    assert a.keys() == b.keys()
    for key in a:
        x, y = a[key], b[key]
        if isinstance(x, torch.Tensor):
            assert x.dtype == y.dtype and x.shape == y.shape, key
            if x.is_floating_point():
                torch.testing.assert_close(x, y, atol=atol, rtol=0, equal_nan=True, msg=key)
            else:
                assert torch.equal(x, y), key
        else:
            assert x == y or x is y, key


def snapshot(item: dict) -> dict:
    return {k: (v.clone() if isinstance(v, torch.Tensor) else v) for k, v in item.items()}


# --------------------------------------------------------------------------------------


def test_fixture_is_consistent():
    assert_consistent(make_item())


@pytest.mark.parametrize("size", [(4, 6), (12, 18)])  # scale 1/3 and 1: nearest is exact
def test_resize_exact_scales(size):
    item = make_item()
    before = snapshot(item)
    out = Resize(*size)(item)
    assert_items_equal(item, before)  # input untouched
    assert out["rgb"].shape == (T, 3, *size) and out["rgb"].dtype == torch.uint8
    for key in ("depth", "depth_confidence", "instance_mask", "dynamic_mask"):
        assert out[key].shape == (T, *size) and out[key].dtype == item[key].dtype
    assert out["pointmap"].shape == (T, *size, 3)
    assert_consistent(out)


@pytest.mark.parametrize("size", [(7, 11), (5, 18), (20, 30), (25, 9)])
def test_resize_general_scales(size):
    item = make_item()
    out = Resize(*size)(item)
    h, w = size
    sx, sy = w / W, h / H
    # nearest sampling: within half a source pixel of the target pixel centre
    assert_consistent(out, tol_px=(0.5 * sx + 1e-3, 0.5 * sy + 1e-3))
    # the sampled source pixel is the one containing the target centre; nothing is invented
    rows = torch.clamp(torch.floor((torch.arange(h) + 0.5) / sy).long(), 0, H - 1)
    cols = torch.clamp(torch.floor((torch.arange(w) + 0.5) / sx).long(), 0, W - 1)
    for key in ("depth", "depth_confidence", "instance_mask", "dynamic_mask"):
        assert torch.equal(out[key], item[key][:, rows][:, :, cols]), key
    torch.testing.assert_close(out["pointmap"], item["pointmap"][:, rows][:, :, cols], atol=0, rtol=0, equal_nan=True)


@pytest.mark.parametrize("size", [(7, 11), (4, 6), (20, 30)])
def test_resize_pixel_mapping_of_world_points(size):
    item = make_item()
    out = Resize(*size)(item)
    s = torch.tensor([size[1] / W, size[0] / H], dtype=torch.float64)
    pts = world_points()
    uv, uv2 = project_world(item, pts), project_world(out, pts)
    torch.testing.assert_close(uv2, (uv + 0.5) * s - 0.5, atol=1e-3, rtol=0)
    torch.testing.assert_close(out["K"][:, 0, 0], item["K"][:, 0, 0] * s[0].float())
    torch.testing.assert_close(out["K"][:, 0, 2], (item["K"][:, 0, 2] + 0.5) * s[0].float() - 0.5)


def test_resize_rgb_bilinear_keeps_constant_image():
    item = {"rgb": torch.full((T, 3, H, W), 77, dtype=torch.uint8)}
    for size in [(5, 7), (30, 40)]:
        out = Resize(*size)(item)
        assert out.keys() == {"rgb"}
        assert torch.all(out["rgb"] == 77)


def test_crop():
    item = make_item()
    before = snapshot(item)
    out = Crop(3, 5, 7, 10)(item)
    assert_items_equal(item, before)
    for key in ("rgb", "depth", "depth_confidence", "instance_mask", "dynamic_mask"):
        assert torch.equal(out[key], item[key][..., 3:10, 5:15]), key
    torch.testing.assert_close(out["pointmap"], item["pointmap"][:, 3:10, 5:15], atol=0, rtol=0, equal_nan=True)
    assert_consistent(out)
    pts = world_points()
    torch.testing.assert_close(
        project_world(out, pts), project_world(item, pts) - torch.tensor([5.0, 3.0], dtype=torch.float64),
        atol=1e-3, rtol=0,
    )
    for key in ("cam2world", "boxes3d", "boxes3d_valid", "objects", "captions", "scene_id", "frame_index"):
        assert out[key] is item[key]
    # the output owns its memory
    out["depth"][...] = -1
    assert torch.equal(item["depth"], before["depth"])


@pytest.mark.parametrize(
    "args", [(0, 0, 13, 18), (0, 0, 12, 19), (6, 0, 7, 18), (0, 10, 12, 9)]
)
def test_crop_that_does_not_fit_raises(args):
    with pytest.raises(GeometryError):
        Crop(*args)(make_item())
    with pytest.raises(ValueError):
        Crop(*args)(make_item())


def test_bad_arguments_raise():
    for make in (lambda: Crop(-1, 0, 2, 2), lambda: Crop(0, 0, 0, 2), lambda: Resize(0, 3),
                 lambda: RandomHorizontalFlip(1.5), lambda: CenterCrop(2, -1)):
        with pytest.raises(GeometryError):
            make()
    with pytest.raises(GeometryError):
        CenterCrop(13, 4)(make_item())
    with pytest.raises(GeometryError):
        RandomCrop(4, 19)(make_item())
    bad = make_item()
    bad["depth"] = bad["depth"][:, :, :-1]  # sizes disagree
    with pytest.raises(GeometryError):
        Resize(4, 6)(bad)


def test_center_crop():
    item = make_item()
    out = CenterCrop(7, 10)(item)
    ref = Crop((H - 7) // 2, (W - 10) // 2, 7, 10)(item)
    assert_items_equal(out, ref)
    assert_consistent(out)


def test_random_crop_deterministic_and_same_window_for_all_frames():
    item = make_item()
    a = RandomCrop(5, 8, generator=torch.Generator().manual_seed(3))
    b = RandomCrop(5, 8, generator=torch.Generator().manual_seed(3))
    outs_a = [a(item) for _ in range(5)]
    outs_b = [b(item) for _ in range(5)]
    windows = set()
    for oa, ob in zip(outs_a, outs_b):
        assert_items_equal(oa, ob)
        assert_consistent(oa)
        # the window is recovered from K (cx' = cx - left) and must be one for all frames
        shift = item["K"][:, :2, 2] - oa["K"][:, :2, 2]
        left, top = (int(round(v)) for v in shift[0].tolist())
        torch.testing.assert_close(shift, torch.tensor([[left, top]] * T, dtype=torch.float32))
        for key in ("rgb", "depth", "instance_mask"):
            assert torch.equal(oa[key], item[key][..., top:top + 5, left:left + 8]), key
        windows.add((top, left))
    assert len(windows) > 1  # it is random


def test_horizontal_flip_geometry():
    item = make_item()
    before = snapshot(item)
    out = HorizontalFlip()(item)
    assert_items_equal(item, before)
    assert_consistent(out)

    for key in ("rgb", "depth", "depth_confidence", "instance_mask", "dynamic_mask"):
        assert torch.equal(out[key], item[key].flip(-1)), key
    torch.testing.assert_close(out["K"][:, 0, 2], W - 1 - item["K"][:, 0, 2])
    torch.testing.assert_close(out["K"][:, 0, 1], -item["K"][:, 0, 1])
    torch.testing.assert_close(out["K"][:, [0, 1], [0, 1]], item["K"][:, [0, 1], [0, 1]])

    # cam2world stays a proper rigid transform; the first camera does not move
    C = out["cam2world"].to(torch.float64)
    R = C[:, :3, :3]
    torch.testing.assert_close(R.transpose(-1, -2) @ R, torch.eye(3, dtype=torch.float64).expand(T, 3, 3), atol=1e-5, rtol=0)
    torch.testing.assert_close(torch.det(R), torch.ones(T, dtype=torch.float64), atol=1e-5, rtol=0)
    torch.testing.assert_close(C[:, 3], torch.tensor([0.0, 0, 0, 1], dtype=torch.float64).expand(T, 4))
    torch.testing.assert_close(out["cam2world"][0], item["cam2world"][0], atol=1e-6, rtol=0)

    # the mirror of the world: M = C0 F C0^-1
    C0 = item["cam2world"][0].to(torch.float64)
    M = C0 @ torch.diag(torch.tensor([-1.0, 1, 1, 1], dtype=torch.float64)) @ torch.linalg.inv(C0)
    valid = item["depth"] > 0
    torch.testing.assert_close(
        out["pointmap"].flip(2)[valid].to(torch.float64),
        transform_points(M, item["pointmap"][valid].to(torch.float64)), atol=1e-5, rtol=0,
    )
    # a mirrored world point lands on the mirrored pixel u -> W - 1 - u
    pts = world_points()
    uv, uv_f = project_world(item, pts), project_world(out, transform_points(M, pts))
    torch.testing.assert_close(uv_f[..., 0], W - 1 - uv[..., 0], atol=1e-3, rtol=0)
    torch.testing.assert_close(uv_f[..., 1], uv[..., 1], atol=1e-3, rtol=0)

    # boxes: corner set of the new box == M applied to the old corners
    assert torch.equal(out["boxes3d_valid"], item["boxes3d_valid"])
    torch.testing.assert_close(out["boxes3d"][..., 3:6], item["boxes3d"][..., 3:6])
    torch.testing.assert_close(out["boxes3d"][..., 6:].norm(dim=-1), torch.ones(T, 2))
    new = box_corners(out["boxes3d"].to(torch.float64))
    old = transform_points(M, box_corners(item["boxes3d"].to(torch.float64)))
    dist = torch.cdist(new, old)  # (T, O, 8, 8)
    match = dist.argmin(-1)
    assert torch.all(dist.min(-1).values < 1e-5)
    assert torch.all(match.sort(-1).values == torch.arange(8))  # a bijection
    # and the rotation is M_R R F, proper
    R_box = quaternion_wxyz_to_matrix(item["boxes3d"][..., 6:].to(torch.float64))
    R_new = quaternion_wxyz_to_matrix(out["boxes3d"][..., 6:].to(torch.float64))
    F3 = torch.diag(torch.tensor([-1.0, 1, 1], dtype=torch.float64))
    torch.testing.assert_close(R_new, M[:3, :3] @ R_box @ F3, atol=1e-5, rtol=0)

    # non-geometric keys pass through
    for key in ("scene_id", "frame_index", "timestamp", "objects", "captions", "extra_unknown_key"):
        assert out[key] is item[key]


def test_horizontal_flip_twice_is_identity():
    item = make_item()
    twice = HorizontalFlip()(HorizontalFlip()(item))
    assert_items_equal(twice, item, atol=1e-5)  # quaternion signs included


def test_random_horizontal_flip():
    item = make_item()
    assert_items_equal(RandomHorizontalFlip(p=0.0)(item), item)
    assert_items_equal(RandomHorizontalFlip(p=1.0)(item), HorizontalFlip()(item))
    a = RandomHorizontalFlip(generator=torch.Generator().manual_seed(7))
    b = RandomHorizontalFlip(generator=torch.Generator().manual_seed(7))
    flipped = []
    for _ in range(12):
        oa, ob = a(item), b(item)
        assert_items_equal(oa, ob)
        assert_consistent(oa)
        flipped.append(not torch.equal(oa["rgb"], item["rgb"]))
    assert any(flipped) and not all(flipped)


def test_flip_needs_cam2world_for_world_data():
    item = make_item()
    del item["cam2world"]
    with pytest.raises(GeometryError):
        HorizontalFlip()(item)
    with pytest.raises(GeometryError):  # fails deterministically, not only when it flips
        RandomHorizontalFlip(p=0.0)(item)


def test_flip_of_a_single_frame_item():
    item = {k: (v[1] if k in ("rgb", "depth", "K", "cam2world", "pointmap", "boxes3d") else v)
            for k, v in make_item().items() if k in ("rgb", "depth", "K", "cam2world", "pointmap", "boxes3d")}
    out = HorizontalFlip()(item)
    torch.testing.assert_close(out["cam2world"], item["cam2world"], atol=1e-6, rtol=0)  # C0 is itself
    batched = {k: v[None] for k, v in out.items()}
    assert_consistent(batched)


def test_compose():
    item = make_item()
    pipeline = Compose([Resize(36, 54), RandomCrop(20, 30, generator=torch.Generator().manual_seed(0)),
                        HorizontalFlip(), CenterCrop(19, 29)])
    out = pipeline(item)
    ref = CenterCrop(19, 29)(HorizontalFlip()(
        RandomCrop(20, 30, generator=torch.Generator().manual_seed(0))(Resize(36, 54)(item))))
    assert_items_equal(out, ref)
    # upsampling by 3: nearest sampling puts points within half a source pixel = 1.5 target px
    assert_consistent(out, tol_px=(1.5 + 1e-3, 1.5 + 1e-3))
    exact = Compose([Resize(4, 6), HorizontalFlip(), Crop(1, 2, 3, 3)])(item)
    assert_consistent(exact)
    assert "Resize" in repr(pipeline)


@pytest.mark.parametrize(
    "transform",
    [Resize(5, 7), Crop(1, 2, 5, 7), CenterCrop(5, 7), RandomCrop(5, 7, torch.Generator().manual_seed(0)),
     HorizontalFlip(), RandomHorizontalFlip(1.0)],
)
@pytest.mark.parametrize("keys", [("rgb",), ("depth",), ("rgb", "K"), ("instance_mask", "scene_id", "captions"),
                                  ("depth", "K", "cam2world", "pointmap")])
def test_subsets_of_keys(transform, keys):
    full = make_item()
    item = {k: full[k] for k in keys}
    before = snapshot(item)
    out = transform(item)
    assert out.keys() == item.keys()
    assert out is not item
    assert_items_equal(item, before)
    if "pointmap" in keys:
        tol = (0.5 * 7 / W + 1e-3, 0.5 * 5 / H + 1e-3) if isinstance(transform, Resize) else (1e-3, 1e-3)
        assert_consistent(out, tol_px=tol)


def test_no_image_keys():
    item = {"scene_id": "x", "cam2world": make_item()["cam2world"]}
    for t in (Resize(5, 7), Crop(0, 0, 2, 2), HorizontalFlip()):
        out = t(item)
        assert out.keys() == item.keys()
    with pytest.raises(GeometryError):
        Resize(5, 7)({"K": make_item()["K"]})
    with pytest.raises(GeometryError):
        CenterCrop(2, 2)({"scene_id": "x"})
