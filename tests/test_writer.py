"""ShardWriter / write_dataset: round trip, determinism, size bounds, modes, atomicity, streaming."""

import os
import shutil
import tarfile
import tracemalloc

import numpy as np
import pytest

from dynamicverse.io.snapshot import dataset_entries

from conftest import toy_scene
from dynamicverse import open_dataset, write_dataset
from dynamicverse.errors import DatasetExistsError, SchemaError
from dynamicverse.io import codecs
from dynamicverse.io.records import read_failures
from dynamicverse.io.validate import validate_dataset


def test_round_trip_keeps_ground_truth(dataset_dir, synthetic_scenes):
    ds = open_dataset(dataset_dir)
    assert ds.scene_ids == [s.info.id for s in synthetic_scenes]
    for scene in synthetic_scenes:
        handle = ds.scene(scene.info.id)
        assert handle.info == scene.info
        for original, read in zip(scene.frames, handle):
            assert np.array_equal(read.K, original.K) and np.array_equal(read.cam2world, original.cam2world)
            assert np.array_equal(read.instance_mask, original.instance_mask)
            assert np.array_equal(read.dynamic_mask, original.dynamic_mask)
            rel = np.abs(read.depth - original.depth) / original.depth
            assert rel.max() <= codecs.DEPTH_RELATIVE_ERROR_BOUND + 1e-7
            mse = np.mean((read.rgb.astype(float) - original.rgb) ** 2)
            assert 10 * np.log10(255**2 / mse) > 33  # JPEG q95 4:4:4 on fine synthetic texture
            assert read.timestamp == original.timestamp


def test_same_input_gives_same_bytes(tmp_path, synthetic_scenes):
    for name in ("a", "b"):
        write_dataset(synthetic_scenes[:2], tmp_path / name, rgb_format="png")
    files = dataset_entries(tmp_path / "a")
    assert files == dataset_entries(tmp_path / "b") and "_versions/00000000000000000001.json" in files
    for name in files:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name


def test_tar_members_are_sample_adjacent_with_fixed_metadata(dataset_dir):
    with tarfile.open(dataset_dir / "shard-000000.tar") as tar:
        members = tar.getmembers()
    keys = [m.name.split(".", 1)[0] for m in members]
    # Each key's members are adjacent and frames of a scene appear in order.
    assert [k for i, k in enumerate(keys) if i == 0 or keys[i - 1] != k] == list(dict.fromkeys(keys))
    assert all(m.mtime == 0 and m.uid == 0 and m.uname == "" for m in members)
    assert all("." not in k for k in keys)
    assert members[0].name == "synthetic-0000/000000.rgb.jpg"


def test_shards_respect_the_size_bound_and_scenes_that_fit_are_not_split(tmp_path):
    scenes = [toy_scene(f"s{i}", num_frames=6, height=24, width=32, seed=i) for i in range(5)]
    one_frame = 24 * 32 * 3 + 6000
    bound = 8 * one_frame
    report = write_dataset(scenes, tmp_path, max_shard_bytes=bound, rgb_format="png")
    ds = open_dataset(tmp_path)
    assert len(report.shards) > 1
    for shard in ds.manifest["shards"]:
        assert shard["bytes"] <= bound + 1024  # + the end-of-archive marker
    per_scene = ds.frames.group_by("scene_id").aggregate([("shard", "count_distinct")])
    assert set(per_scene["shard_count_distinct"].to_pylist()) == {1}
    assert validate_dataset(str(tmp_path)).ok


def test_a_scene_larger_than_a_shard_spans_shards_and_reads_back(tmp_path):
    write_dataset([toy_scene("long", num_frames=12, height=24, width=32)], tmp_path, max_shard_bytes=20_000, rgb_format="png")
    ds = open_dataset(tmp_path)
    assert len(ds.manifest["shards"]) > 2
    expected = list(toy_scene("long", num_frames=12, height=24, width=32).frames)
    assert [np.array_equal(f.rgb, e.rgb) for f, e in zip(ds.scene("long"), expected)] == [True] * 12
    assert validate_dataset(str(tmp_path)).ok


def test_refuses_non_empty_directory_unless_told(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(DatasetExistsError, match="not empty"):
        write_dataset([toy_scene("a")], tmp_path)
    write_dataset([toy_scene("a")], tmp_path / "ds")
    write_dataset([toy_scene("b")], tmp_path / "ds", mode="overwrite")
    assert open_dataset(tmp_path / "ds").scene_ids == ["b"]
    # the old version's files are gone once the new one is committed; its record stays
    assert dataset_entries(tmp_path / "ds") == [
        "_catalog/frames-000001.arrow", "_catalog/scenes-000002.arrow", "_catalog/scenes-000002.objects.arrow",
        "_versions/00000000000000000001.json", "_versions/00000000000000000002.json", "manifest.json", "shard-000001.tar",
    ]


def test_append_adds_scenes_and_refuses_duplicates(tmp_path):
    write_dataset([toy_scene("a")], tmp_path)
    write_dataset([toy_scene("b", num_frames=3)], tmp_path, mode="append")
    ds = open_dataset(tmp_path)
    assert ds.scene_ids == ["a", "b"] and ds.frames.num_rows == 7 and len(ds.manifest["shards"]) == 2
    assert validate_dataset(str(tmp_path)).ok
    with pytest.raises(SchemaError, match="duplicate scene id"):
        write_dataset([toy_scene("a")], tmp_path, mode="append")
    assert open_dataset(tmp_path).scene_ids == ["a", "b"]


@pytest.mark.parametrize("max_shard_bytes", [10**9, 9_000])
def test_failing_scene_is_cut_out_and_the_build_goes_on(tmp_path, max_shard_bytes):
    scenes = [toy_scene("ok1", seed=1), toy_scene("bad", num_frames=6, fail_at=4), toy_scene("ok2", seed=2)]
    # toy_scene's failure is a RuntimeError; wrap it the way builders report failures.
    def wrapped():
        for scene in scenes:
            if scene.info.id == "bad":
                frames = scene.frames

                def failing(frames=frames):
                    try:
                        yield from frames
                    except RuntimeError as err:
                        raise SchemaError(str(err), field="rgb") from err

                scene.frames = failing()
            yield scene

    report = write_dataset(wrapped(), tmp_path, on_error="skip", max_shard_bytes=max_shard_bytes, rgb_format="png")
    assert [f["scene"] for f in report.failures] == ["bad"]
    assert "frame 4" in report.failures[0]["message"]
    ds = open_dataset(tmp_path)
    assert ds.scene_ids == ["ok1", "ok2"] and ds.frames.num_rows == 8
    assert [name for name in os.listdir(tmp_path) if name.startswith(".")] == []
    assert list(read_failures(tmp_path)) == ["bad"] and read_failures(tmp_path)["bad"]["stage"] == "write"
    names = [s["name"] for s in ds.manifest["shards"]]
    assert names == [f"shard-{i:06d}.tar" for i in range(len(names))]
    assert validate_dataset(str(tmp_path)).ok
    expected = list(toy_scene("ok2", seed=2).frames)
    assert all(np.array_equal(f.rgb, e.rgb) for f, e in zip(ds.scene("ok2"), expected))


def test_on_error_raise_publishes_nothing(tmp_path):
    bad = toy_scene("bad", num_frames=3)
    bad.info.num_frames = 4  # the frames will not match the declared count
    with pytest.raises(SchemaError, match="expected 4 frames, got 3") as info:
        write_dataset([toy_scene("ok"), bad], tmp_path)
    assert info.value.scene == "bad"
    assert not (tmp_path / "manifest.json").exists()
    assert [n for n in os.listdir(tmp_path) if n.endswith(".tmp")] == []


def test_frames_are_streamed_not_held_in_memory(tmp_path):
    height, width, frames = 96, 128, 300
    frame_bytes = height * width * (3 + 4 + 2 + 1)
    tracemalloc.start()
    write_dataset([toy_scene("long", num_frames=frames, height=height, width=width)], tmp_path, rgb_format="png")
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak < 40 * frame_bytes, f"peak {peak / 1e6:.1f} MB for {frames} frames of {frame_bytes / 1e6:.2f} MB"
    assert open_dataset(tmp_path).frames.num_rows == frames


def test_copy_of_dataset_is_still_valid(tmp_path, dataset_dir):
    shutil.copytree(dataset_dir, tmp_path / "copy")
    assert validate_dataset(str(tmp_path / "copy")).ok
