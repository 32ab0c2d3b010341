"""The loaders' fast unprojection: the geometry of depth_to_pointmap, NaN where it puts NaN."""

import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from dynamicverse.errors import GeometryError
from dynamicverse.geometry import depth_to_pointmap, depth_to_pointmap_fast, so3_exp
from dynamicverse.loaders import ClipDataset, Crop, HorizontalFlip, Resize

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _poses(n: int, seed: int) -> torch.Tensor:
    """(n, 4, 4) float64 rigid cam2world: random rotations, translations up to 50 m."""
    g = torch.Generator().manual_seed(seed)
    C = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    C[:, :3, :3] = so3_exp(torch.randn(n, 3, generator=g, dtype=torch.float64) * 2)
    C[:, :3, 3] = torch.randn(n, 3, generator=g, dtype=torch.float64) * 20
    return C


def _depth(n: int, H: int, W: int, seed: int, invalid=(-1.0, -math.inf)) -> torch.Tensor:
    """(n, H, W) float32 depths in (0.05, 80) m, 20 % zeros, and the ``invalid`` values at the
    start of the last row of every frame."""
    g = torch.Generator().manual_seed(seed)
    d = (torch.rand(n, H, W, generator=g) * 80 + 0.05).float()
    d[torch.rand(n, H, W, generator=g) < 0.2] = 0.0
    k = min(len(invalid), W)
    d[:, -1, :k] = torch.tensor(invalid[:k])
    return d


def _intrinsics(n: int) -> torch.Tensor:
    """Non-centred principal points, fx != fy, non-zero skew, one per frame."""
    K = torch.zeros(n, 3, 3, dtype=torch.float64)
    K[:, 0, 0] = torch.linspace(300, 700, n)
    K[:, 1, 1] = torch.linspace(320, 650, n)
    K[:, 0, 1] = torch.linspace(-2.0, 3.0, n)
    K[:, 0, 2] = torch.linspace(5.0, 60.0, n)
    K[:, 1, 2] = torch.linspace(40.0, 2.0, n)
    K[:, 2, 2] = 1.0
    return K


def _assert_same_points(fast: torch.Tensor, ref: torch.Tensor, scale: float) -> None:
    assert fast.shape == ref.shape
    assert torch.equal(torch.isnan(fast), torch.isnan(ref).expand_as(fast)), "NaN exactly where the reference has NaN"
    torch.testing.assert_close(fast.double(), ref.double(), rtol=0, atol=4e-7 * scale, equal_nan=True)


# Without NaN or +inf in the depth the fast path thresholds; with them it masks.
@pytest.mark.parametrize("invalid", [(-1.0, -math.inf), (math.nan, math.inf, -1.0)], ids=["finite", "nan-inf"])
@pytest.mark.parametrize("H,W", [(37, 53), (48, 20), (1, 1)])
def test_equals_depth_to_pointmap_in_float32(H, W, invalid):
    n = 5
    depth, K, C = _depth(n, H, W, seed=H, invalid=invalid), _intrinsics(n), _poses(n, seed=W)
    ref = depth_to_pointmap(depth.double(), K, C)  # the geometry, in float64
    fast = depth_to_pointmap_fast(depth, K.float(), C.float())
    assert fast.dtype == torch.float32
    _assert_same_points(fast, ref, scale=float(C[:, :3, 3].abs().max()) + 80 * 3)
    # ... and with the reference computed in float32, as the loaders did before.
    _assert_same_points(fast, depth_to_pointmap(depth, K.float(), C.float()), scale=float(C[:, :3, 3].abs().max()) + 80 * 3)


def test_camera_frame_and_float64():
    depth, K = _depth(3, 30, 41, seed=1), _intrinsics(3)
    _assert_same_points(depth_to_pointmap_fast(depth, K), depth_to_pointmap(depth.double(), K), scale=80 * 3)
    fast64 = depth_to_pointmap_fast(depth.double(), K, _poses(3, seed=2))
    assert fast64.dtype == torch.float64
    torch.testing.assert_close(fast64, depth_to_pointmap(depth.double(), K, _poses(3, seed=2)), rtol=0, atol=1e-10, equal_nan=True)


def test_batch_dims_broadcast():
    depth = _depth(6, 12, 17, seed=3).reshape(2, 3, 12, 17)
    K, C = _intrinsics(1)[0], _poses(3, seed=4)  # one K for all; one pose per second index
    fast = depth_to_pointmap_fast(depth, K, C)
    assert fast.shape == (2, 3, 12, 17, 3)
    _assert_same_points(fast, depth_to_pointmap(depth.double(), K, C), scale=300)
    one = depth_to_pointmap_fast(depth[0, 0], K, C[0])
    assert one.shape == (12, 17, 3)
    torch.testing.assert_close(one, fast[0, 0], equal_nan=True)
    assert depth_to_pointmap_fast(torch.zeros(0, 4, 5), K).shape == (0, 4, 5, 3)


def test_a_pixel_by_hand():
    # fx 2, fy 4, skew 1, principal point (1, 2); pose: rotate 90 deg about z, then t = (10, 0, 0).
    K = torch.tensor([[2.0, 1.0, 1.0], [0.0, 4.0, 2.0], [0.0, 0.0, 1.0]])
    C = torch.tensor([[0.0, -1.0, 0.0, 10.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    depth = torch.zeros(3, 4)
    depth[2, 3] = 2.0  # v = 2, u = 3: y = (2 - 2) / 4 = 0, x = (3 - 1 - 1 * 0) / 2 = 1 -> cam (2, 0, 2)
    points = depth_to_pointmap_fast(depth, K, C)
    assert points[2, 3].tolist() == [10.0, 2.0, 2.0]
    assert torch.isnan(points).sum() == 3 * 11


def test_bad_input():
    with pytest.raises(GeometryError):
        depth_to_pointmap_fast(torch.zeros(4, 5), torch.eye(4))
    with pytest.raises(GeometryError):
        depth_to_pointmap_fast(torch.zeros(4, 5), torch.eye(3), torch.eye(3))
    with pytest.raises(GeometryError):
        depth_to_pointmap_fast(torch.zeros(4, 5, dtype=torch.int32), torch.eye(3))
    with pytest.raises(GeometryError):
        depth_to_pointmap_fast(torch.zeros(5), torch.eye(3))


def _reference_item(item: dict) -> dict:
    ref = dict(item)
    ref["pointmap"] = depth_to_pointmap(item["depth"].double(), item["K"].double(), item["cam2world"].double()).float()
    return ref


def test_loader_point_maps_equal_the_reference(dataset_dir):
    for item in (ClipDataset(dataset_dir, 3)[1], ClipDataset(dataset_dir, 4, modalities=["depth", "camera", "pointmap"])[0]):
        ref = _reference_item(item)
        assert item["pointmap"].dtype == torch.float32 and item["pointmap"].shape == (*item["depth"].shape, 3)
        _assert_same_points(item["pointmap"], ref["pointmap"], scale=float(item["depth"].max()) * 3 + 20)
        assert torch.equal(torch.isnan(item["pointmap"][..., 0]), item["depth"] <= 0)


@pytest.mark.parametrize("transform", [Resize(16, 21), Crop(5, 7, 30, 40), HorizontalFlip()], ids=repr)
def test_transforms_treat_fast_point_maps_as_the_reference(dataset_dir, transform):
    item = ClipDataset(dataset_dir, 3, modalities=["depth", "camera", "pointmap"])[0]
    ref = _reference_item(item)
    out, out_ref = transform(item), transform(ref)
    _assert_same_points(out["pointmap"], out_ref["pointmap"], scale=float(item["depth"].max()) * 3 + 20)
    torch.testing.assert_close(out["K"], out_ref["K"])
    torch.testing.assert_close(out["depth"], out_ref["depth"])



def test_out_and_huge_page_allocation():
    from dynamicverse.loaders.items import HUGE_PAGE_MIN_BYTES, empty_on_huge_pages

    depth, K, C = _depth(2, 400, 700, seed=5), _intrinsics(2), _poses(2, seed=6)
    out = empty_on_huge_pages((2, 400, 700, 3), torch.float32)  # 6.7 MB
    big = empty_on_huge_pages((3, 400, 700, 3), torch.float32)  # 10 MB: on huge pages where offered
    assert big.nbytes >= HUGE_PAGE_MIN_BYTES > out.nbytes and big.is_contiguous() and big.shape == (3, 400, 700, 3)
    big.fill_(1.5)
    assert float(big.sum()) == 1.5 * big.numel()
    assert depth_to_pointmap_fast(depth, K, C, out=out) is out
    _assert_same_points(out, depth_to_pointmap(depth.double(), K, C), scale=300)
    for wrong in (torch.empty(2, 400, 700, 3, dtype=torch.float64), torch.empty(2, 400, 701, 3), torch.empty(2, 400, 3, 700).transpose(-1, -2)):
        with pytest.raises(GeometryError):
            depth_to_pointmap_fast(depth, K, C, out=wrong)


def test_benchmark_quick_mode_runs():
    """benchmarks/loader_throughput.py --quick (one small scene, no peers) prints the new rows."""
    done = subprocess.run(
        [sys.executable, os.path.join(ROOT, "benchmarks", "loader_throughput.py"), "--quick"],
        capture_output=True, text=True, timeout=120,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    for row in ("ClipDataset rgb+depth+camera+masks+pointmap", "ClipDataset default modalities", "pointmap cost over"):
        assert row in done.stdout
    assert np.isfinite(float(done.stdout.split("ClipDataset default modalities")[1].split()[0]))
