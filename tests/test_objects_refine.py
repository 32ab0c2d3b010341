"""Appearance refinement of the motion objects' masks (dynamicverse.objects.refine) on frames made
to order: a red disk over a green-blue textured background, and a grouping mask that spills onto
the background beside it (as a wake or spray that moves with a mover does) and misses a wedge of
it (a part that moves little)."""

from __future__ import annotations

import numpy as np
import pytest

from dynamicverse.errors import SchemaError
from dynamicverse.objects.motion import motion_objects
from dynamicverse.objects.motion_config import MotionConfig
from dynamicverse.objects.refine import flow_consistency, guided_filter, refine_instances, stable_cut

T, H, W = 8, 96, 128


def _disk(t: int) -> np.ndarray:
    v, u = np.mgrid[:H, :W]
    return (u - (30 + 5 * t)) ** 2 + (v - 48) ** 2 <= 18**2


def _scene(seed: int = 0):
    """``(frames, truth, grouped, magnitude)``: (T, H, W, 3) uint8 frames, the disk's true
    masks, a grouping mask (the disk and a 12-pixel wide band of background trailing it, minus
    a wedge of the disk) and a residual magnitude (4 px on the disk, 3 px on the band)."""
    rng = np.random.default_rng(seed)
    frames = np.empty((T, H, W, 3), np.uint8)
    truth = np.stack([_disk(t) for t in range(T)])
    grouped = np.zeros_like(truth)
    magnitude = np.zeros((T, H, W), np.float32)
    v, u = np.mgrid[:H, :W]
    for t in range(T):
        background = np.stack([rng.integers(0, 40, (H, W)), rng.integers(100, 200, (H, W)), rng.integers(80, 220, (H, W))], axis=-1)
        frames[t] = np.where(truth[t][..., None], (200, 30, 30), background).astype(np.uint8)
        cx = 30 + 5 * t
        band = (u < cx) & (u > cx - 40) & (np.abs(v - 48) < 24)
        wedge = truth[t] & (u > cx + 6) & (v < 48)
        grouped[t] = (truth[t] | band) & ~wedge
        magnitude[t][truth[t]], magnitude[t][band & ~truth[t]] = 4.0, 3.0
    return frames, truth, grouped, magnitude


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.mean((a & b).sum(axis=(1, 2)) / np.maximum((a | b).sum(axis=(1, 2)), 1)))


def test_the_guided_filter_keeps_the_edges_of_the_image():
    image = np.zeros((40, 40, 3), np.float32)
    image[:, 20:] = (0.9, 0.2, 0.1)
    step = np.zeros((40, 40), np.float32)
    step[:, 20:] = 1.0
    noisy = step + np.random.default_rng(0).normal(0, 0.2, step.shape).astype(np.float32)
    out = guided_filter(image, noisy, 4)
    assert np.abs(out - step).max() < 0.15  # the step stays where the image's edge is
    assert np.allclose(guided_filter(image, np.full((40, 40), 0.3, np.float32), 4), 0.3, atol=1e-4)


def test_flow_consistency_is_zero_for_a_flow_and_its_inverse():
    forward = np.zeros((H, W, 2), np.float32)
    forward[..., 0] = 3.0
    assert np.abs(flow_consistency(forward, -forward)[:, : W - 3]).max() < 1e-5
    assert np.allclose(flow_consistency(forward, forward), 6.0)
    forward[0, 0] = np.nan
    assert np.isinf(flow_consistency(forward, -forward)[0, 0])


def test_the_stable_cut_finds_the_plateau_between_two_groups_of_scores():
    rng = np.random.default_rng(0)
    spill, own, rest = rng.uniform(0.45, 0.62, 4000), rng.uniform(0.68, 1.0, 3000), rng.uniform(0.0, 0.45, 9000)
    cut = stable_cut([spill[:2000], np.concatenate([spill[2000:], own, rest])], 0.75)
    assert 0.62 < cut < 0.68
    assert stable_cut([spill, own], 0.5) == 0.5  # the range is the cut alone
    assert stable_cut([np.linspace(0, 1, 10001)], 0.75) == 0.5  # steady: no plateau inside the range
    assert stable_cut([], 0.75) == 0.5


def test_the_refinement_cuts_the_spill_and_fills_the_missed_wedge():
    frames, truth, grouped, magnitude = _scene()
    consistency = np.zeros((T, H, W), np.float32)
    refined = refine_instances(grouped.astype(np.uint16), frames, magnitude, consistency, (H, W))
    assert refined.dtype == np.uint16 and refined.shape == (T, H, W) and set(np.unique(refined)) == {0, 1}
    # measured: IoU 0.39 before, 1.00 after; 0.88 cut at 0.5 rather than at the most stable
    # threshold (the band's scores sit below the disk's); 0.44 from the motion evidence
    # alone (the colour model is what cuts the band and fills the wedge)
    before, after = _iou(grouped, truth), _iou(refined == 1, truth)
    assert before < 0.6 and after > 0.95, (before, after)
    fixed = refine_instances(grouped.astype(np.uint16), frames, magnitude, consistency, (H, W), MotionConfig(refine_max_cut=0.5))
    assert 0.8 < _iou(fixed == 1, truth) < 0.92
    motion_only = refine_instances(grouped.astype(np.uint16), frames, magnitude, consistency, (H, W), MotionConfig(refine_colour_weight=0.0))
    assert _iou(motion_only == 1, truth) < 0.6
    # at twice the size (the grouping's working size is half the video's) the masks come back
    # at the video's size, as good
    big = refine_instances(grouped.astype(np.uint16), frames, magnitude, consistency, (2 * H, 2 * W))
    assert big.shape == (T, 2 * H, 2 * W) and abs(_iou(big[:, ::2, ::2] == 1, truth) - after) < 0.02


def test_the_colour_model_discounts_pixels_whose_flow_does_not_come_back():
    """White spray in the upper half of the band, and beyond it outside the mask: the grouping
    mask holds more of it than the ring, so it reads as the object's colour, unless its pixels,
    whose flow does not come back (the spray changes from frame to frame), are discounted."""
    frames, truth, grouped, magnitude = _scene(1)
    grouped = grouped | truth  # no missed wedge here
    v, u = np.mgrid[:H, :W]
    spray = np.zeros_like(truth)
    for t in range(T):
        cx = 30 + 5 * t
        spray[t] = ~truth[t] & (u < cx) & (u > cx - 52) & (v < 48) & (v > 24)
        frames[t][spray[t]] = (240, 240, 240)
    config = MotionConfig(refine_motion_frac=0.5)  # the band's motion counts fully
    still = refine_instances(grouped.astype(np.uint16), frames, magnitude, np.zeros((T, H, W), np.float32), (H, W), config)
    error = np.where(spray, 5.0, 0.0).astype(np.float32)
    discounted = refine_instances(grouped.astype(np.uint16), frames, magnitude, error, (H, W), config)
    # measured: IoU 0.57 counting the spray, 1.00 discounting it
    assert _iou(discounted == 1, truth) > max(0.9, _iou(still == 1, truth) + 0.2)


def test_motion_objects_refines_with_the_frames_and_checks_them():
    frames, truth, _, _ = _scene()

    def flow(t, t2):  # the background still, the disk moving 5 px a frame
        f = np.zeros((H, W, 2), np.float32)
        f[_disk(t)] = (5.0 * (t2 - t), 0.0)
        return f

    grouped, _ = motion_objects(flow, (T, H, W))
    refined, _ = motion_objects(flow, (T, H, W), frames=frames)
    assert grouped.max() == refined.max() == 1
    assert _iou(refined == 1, truth) > max(0.9, _iou(grouped == 1, truth))
    assert np.array_equal(motion_objects(flow, (T, H, W), MotionConfig(refine=False), frames=frames)[0], grouped)
    with pytest.raises(SchemaError, match="frames"):
        motion_objects(flow, (T, H, W), frames=frames[:, :, :-1])
