"""What spawned DataLoader workers receive: large arrays through shared memory, a dataset whose
pickled size does not grow with its scenes or shards (dynamicverse.io.shared; docs/format.md)."""

from __future__ import annotations

import gc
import os
import pickle

import numpy as np
import pytest

from conftest import grown_by_appends, toy_scene
from dynamicverse import open_dataset, write_dataset
from dynamicverse.io import shared
from dynamicverse.loaders import ClipDataset


def test_a_large_array_pickles_as_a_read_only_map_of_one_shared_file():
    def ours():
        return {f for f in os.listdir(shared.SHARED_MEMORY) if f.startswith(f"dynamicverse-{os.getpid()}-")}

    before = ours()
    array = shared.shareable(np.arange(shared.MIN_SHARED_BYTES // 8 + 1, dtype=np.int64))
    assert isinstance(array, shared.SharedArray)
    data = pickle.dumps(array)
    assert len(data) < 1000  # the path, not the bytes
    copy = pickle.loads(data)
    assert np.array_equal(copy, array) and not copy.flags.writeable
    again = pickle.loads(pickle.dumps(copy))  # a copy pickled again names the same file
    files = sorted(ours() - before)
    assert len(files) == 1
    del array
    gc.collect()
    assert not os.path.exists(os.path.join(shared.SHARED_MEMORY, files[0]))  # removed with the original
    assert int(copy[-1]) == int(again[-1]) == shared.MIN_SHARED_BYTES // 8  # the maps outlive the name
    assert type(copy + 1) is np.ndarray and isinstance(copy.sum(), np.integer)


def test_a_small_array_pickles_by_value():
    small = shared.shareable(np.arange(10))
    assert type(small) is np.ndarray and np.array_equal(pickle.loads(pickle.dumps(small)), small)


def _pickled_loader_size(root) -> int:
    clips = ClipDataset(root, 2)
    clips[0]
    return len(pickle.dumps(clips))


def test_a_pickled_loader_does_not_grow_with_the_scenes_and_shards(tmp_path, monkeypatch):
    """With every array shared (the threshold lowered), what a spawned worker receives is the
    same size for 4 scenes in 1 shard and 64 scenes in 32 shards: no scene id, shard entry or
    per-clip value travels by value, and the copy still reads items and its snapshot's lists."""
    monkeypatch.setattr(shared, "MIN_SHARED_BYTES", 0)
    sizes = {}
    for n, shard_bytes in ((4, 1 << 30), (64, 8_000)):
        root = tmp_path / f"ds{n}"
        write_dataset([toy_scene(f"scene-{i:04d}", num_frames=3, seed=i) for i in range(n)], root, max_shard_bytes=shard_bytes)
        sizes[n] = _pickled_loader_size(root)
    assert len(open_dataset(tmp_path / "ds64").manifest["shards"]) >= 32
    assert abs(sizes[64] - sizes[4]) < 1500, sizes
    clips = ClipDataset(tmp_path / "ds64", 2)
    clips[0]
    data = pickle.dumps(clips)
    assert b"scene-0063" not in data and b"shard-000031" not in data
    copy = pickle.loads(data)
    last = len(clips) - 1
    assert np.array_equal(copy[last]["rgb"].numpy(), clips[last]["rgb"].numpy())
    assert copy.view.scene_ids[-1] == "scene-0063" and copy.view.scene_ids == clips.view.scene_ids
    assert [s["name"] for s in copy.view.dataset.manifest["shards"]] == [s["name"] for s in clips.view.dataset.manifest["shards"]]


def test_spawned_workers_read_the_same_items(tmp_path):
    import torch

    root = tmp_path / "ds"
    write_dataset([toy_scene(f"s{i}", num_frames=4, seed=i) for i in range(3)], root, max_shard_bytes=8_000)
    clips = ClipDataset(root, 2, modalities=["rgb", "depth", "camera"])
    loader = torch.utils.data.DataLoader(clips, batch_size=None, num_workers=2, multiprocessing_context="spawn")
    got = {(item["scene_id"], int(item["frame_index"][0])): item["rgb"] for item in loader}
    assert len(got) == len(clips) == 6
    for i in range(len(clips)):
        item = clips[i]
        assert torch.equal(got[(item["scene_id"], int(item["frame_index"][0]))], item["rgb"])


def _mapped_catalog_files(root) -> set[str]:
    """The dataset's catalog files this process has memory-mapped (``/proc/self/maps``)."""
    catalog = os.path.join(os.path.realpath(root), "_catalog")
    with open("/proc/self/maps") as f:
        return {line.split()[-1] for line in f if line.rstrip().split()[-1].startswith(catalog)}


@pytest.mark.skipif(not os.path.exists("/proc/self/maps"), reason="reads Linux's /proc/self/maps")
def test_a_reader_keeps_few_catalog_files_mapped(tmp_path):
    """What a DataLoader worker keeps of its catalog reads stays small whatever it read: at
    most OPEN_PARTS frames parts mapped, and the scenes' objects files never (a batch of them
    is read into memory that is freed), after reading every scene of a dataset of 12 shards."""
    from dynamicverse.io import catalog

    root = tmp_path / "ds"
    write_dataset([toy_scene(f"s{i:02d}", num_frames=3, seed=i) for i in range(12)], root, max_shard_bytes=8_000)
    for n in range(6):  # one scenes part (light and objects files) per commit
        write_dataset([toy_scene(f"a{n}", num_frames=3, seed=100 + n)], root, mode="append")
    clips = ClipDataset(root, 2)
    ds = clips.view.dataset
    assert len(ds.manifest["shards"]) >= 12 and len(ds.manifest["catalog"]["scenes"]) == 7
    assert {clips[i]["scene_id"] for i in range(len(clips))} == set(ds.scene_ids)
    for scene_id in ds.scene_ids:
        assert ds.scene_info(scene_id).id == scene_id
    mapped = _mapped_catalog_files(root)
    assert not [m for m in mapped if m.endswith(".objects.arrow")], mapped
    assert len([m for m in mapped if os.path.basename(m).startswith("frames-")]) <= catalog.OPEN_PARTS, mapped


@pytest.mark.skipif(not os.path.exists("/proc/self/fd"), reason="reads Linux's /proc/self/fd")
def test_a_reader_of_a_dataset_grown_by_appends_keeps_few_files_open(tmp_path, monkeypatch):
    """One scenes part per commit: reading every scene of 13 commits, in two different orders,
    gives the same rows and never holds more than OPEN_SCENE_FILES of their files open."""
    from dynamicverse.io import catalog

    monkeypatch.setattr(catalog, "OPEN_SCENE_FILES", 3)
    root = tmp_path / "ds"
    grown_by_appends(root, 13)
    ds = open_dataset(root)
    assert len(ds.manifest["catalog"]["scenes"]) == 13
    catalog_dir = os.path.join(os.path.realpath(root), "_catalog")

    def open_catalog_files() -> int:
        fds = os.listdir("/proc/self/fd")
        return sum(1 for fd in fds if os.path.realpath(f"/proc/self/fd/{fd}").startswith(catalog_dir))

    first = {}
    for scene_id in ds.scene_ids:
        first[scene_id] = ds.scene_info(scene_id)
        assert open_catalog_files() <= 3
    for scene_id in reversed(ds.scene_ids):
        info = ds.scene_info(scene_id)
        assert info.id == scene_id and len(info.objects) == len(first[scene_id].objects)
        assert [o.id for o in info.objects] == [o.id for o in first[scene_id].objects]
        assert open_catalog_files() <= 3
