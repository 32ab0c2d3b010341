"""Member encodings: depth within its documented bound, masks and cameras lossless."""

import numpy as np
import pytest

from dynamicverse.errors import ShardError
from dynamicverse.io import codecs


def test_depth_relative_error_is_within_the_documented_bound_over_the_whole_range():
    depth = np.geomspace(codecs.DEPTH_MIN_M, codecs.DEPTH_MAX_M, 200_000).astype(np.float32).reshape(400, 500)
    data, out_of_range = codecs.encode_depth(depth)
    decoded = codecs.decode_depth(data)
    rel = np.abs(decoded.astype(np.float64) - depth) / depth
    assert out_of_range == 0
    assert codecs.DEPTH_RELATIVE_ERROR_BOUND < 1e-4
    # float32 rounding of the decoded value adds at most ~6e-8 on top of the quantisation bound.
    assert rel.max() <= codecs.DEPTH_RELATIVE_ERROR_BOUND + 1e-7


def test_depth_invalid_and_out_of_range_become_zero():
    depth = np.array([[0.0, 0.01, 2.0, 5000.0]], dtype=np.float32)
    data, out_of_range = codecs.encode_depth(depth)
    decoded = codecs.decode_depth(data)
    assert out_of_range == 2
    assert decoded[0, 0] == 0 and decoded[0, 1] == 0 and decoded[0, 3] == 0
    assert abs(decoded[0, 2] - 2.0) / 2.0 < 1e-4


def test_masks_confidence_and_png_rgb_are_lossless():
    rng = np.random.default_rng(0)
    mask = rng.integers(0, 65536, (20, 30)).astype(np.uint16)
    assert np.array_equal(codecs.decode_instance_mask(codecs.encode_instance_mask(mask)), mask)
    dyn = rng.random((20, 30)) > 0.5
    assert np.array_equal(codecs.decode_dynamic_mask(codecs.encode_dynamic_mask(dyn)), dyn)
    rgb = rng.integers(0, 256, (20, 30, 3), dtype=np.uint8)
    assert np.array_equal(codecs.decode_rgb(codecs.encode_rgb_png(rgb)), rgb)
    conf = rng.random((20, 30)).astype(np.float32)
    assert np.abs(codecs.decode_confidence(codecs.encode_confidence(conf)) - conf).max() <= 0.5 / 65535 + 1e-7


def test_jpeg_keeps_channel_order():
    rgb = np.zeros((16, 16, 3), np.uint8)
    rgb[..., 0] = 250  # pure red
    decoded = codecs.decode_rgb(codecs.encode_rgb_jpg(rgb))
    assert decoded[..., 0].mean() > 240 and decoded[..., 2].mean() < 10


def test_camera_json_is_exact():
    K = np.array([[500.123456789, 0, 319.5], [0, 499.9, 239.5], [0, 0, 1]])
    T = np.eye(4)
    T[:3, 3] = [1 / 3, -2 / 7, 1e-9]
    cam = codecs.decode_camera(codecs.encode_camera(K, T, 0.125, 7))
    assert np.array_equal(cam["K"], K) and np.array_equal(cam["cam2world"], T)
    assert cam["timestamp"] == 0.125 and cam["frame_index"] == 7


@pytest.mark.parametrize("field", ["rgb", "depth", "instance_mask", "dynamic_mask", "camera"])
def test_garbage_bytes_raise_shard_error_naming_the_field(field):
    with pytest.raises(ShardError) as info:
        codecs.DECODERS[field](b"\x89PNG garbage")
    assert info.value.field == field


def test_wrong_png_kind_is_refused():
    eight_bit = codecs.encode_dynamic_mask(np.zeros((4, 4), bool))
    with pytest.raises(ShardError, match="uint16"):
        codecs.decode_depth(eight_bit)
