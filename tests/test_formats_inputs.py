"""dynamicverse.io.formats.inputs: the file a user names is read by its suffix's reader."""

import numpy as np
import pytest

from dynamicverse.errors import EvaluationError, FormatError
from dynamicverse.io.formats._common import write_png
from dynamicverse.io.formats.inputs import DEPTH_READERS, INTRINSICS_READERS, read_depth_video, read_intrinsics, read_poses
from dynamicverse.io.formats.sintel import write_dpt


def test_each_depth_suffix_reads_the_same_video(tmp_path):
    depth = np.random.default_rng(0).uniform(0.5, 5, (3, 4, 5)).round(3)
    np.savez(tmp_path / "v.npz", depth=depth, other=depth)
    np.save(tmp_path / "v.npy", depth)
    for kind in ("npy", "png", "dpt"):
        (tmp_path / kind).mkdir()
        for i, frame in enumerate(depth):
            path = tmp_path / kind / f"{i:03d}.{kind}"
            if kind == "npy":
                np.save(path, frame)
            elif kind == "png":
                write_png(path, np.round(frame * 1000).astype(np.uint16))
            else:
                write_dpt(path, frame.astype(np.float32))
    assert sorted(DEPTH_READERS) == [".dpt", ".npy", ".npz", ".png"]
    for path in ("v.npz", "v.npy", "npy", "png", "dpt"):
        np.testing.assert_allclose(read_depth_video(tmp_path / path, 1000.0, "pred"), depth, rtol=1e-6, err_msg=path)
    (tmp_path / "v.exr").write_bytes(b"")
    with pytest.raises(EvaluationError, match="unsupported depth input '.exr'") as err:
        read_depth_video(tmp_path / "v.exr", 1000.0, "pred")
    assert err.value.file == str(tmp_path / "v.exr")


def test_intrinsics_and_poses_by_suffix_and_columns(tmp_path):
    K = np.array([[500.0, 0, 320], [0, 510, 240], [0, 0, 1]])
    np.save(tmp_path / "K.npy", K)
    np.savetxt(tmp_path / "K.txt", K)
    np.savetxt(tmp_path / "K.csv", [[500.0, 510, 320, 240]])  # not in the table: read as text
    assert sorted(INTRINSICS_READERS) == [".npy", ".npz", ".txt"]
    for name in ("K.npy", "K.txt"):
        np.testing.assert_array_equal(read_intrinsics(tmp_path / name, "gt"), K)
    np.testing.assert_array_equal(read_intrinsics(tmp_path / "K.csv", "gt"), [[500.0, 510]])
    (tmp_path / "tum.txt").write_text("0.0 1 2 3 0 0 0 1\n0.1 1 2 4 0 0 0 1\n")
    cam2world, timestamps = read_poses(tmp_path / "tum.txt", "gt")
    assert cam2world.shape == (2, 4, 4) and list(timestamps) == [0.0, 0.1] and cam2world[1, 2, 3] == 4
    (tmp_path / "kitti.txt").write_text("1 0 0 5 0 1 0 6 0 0 1 7\n")
    cam2world, timestamps = read_poses(tmp_path / "kitti.txt", "gt")
    assert timestamps is None and list(cam2world[0, :3, 3]) == [5, 6, 7]
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    with pytest.raises(FormatError, match="expected 8 or 12 columns") as err:
        read_poses(tmp_path / "bad.txt", "gt")
    assert err.value.file == str(tmp_path / "bad.txt")
