"""Writes are transactions: crashes at every publish step, concurrent writers, readers during
writes, versions, vacuum, and datasets written by release 0.1 (docs/format.md, "Snapshots")."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import signal
import time

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from conftest import edit_snapshot, grown_by_appends, toy_scene
from dynamicverse import open_dataset, write_dataset
from dynamicverse.errors import CatalogError, DatasetLockedError
from dynamicverse.io import snapshot as snapshots
from dynamicverse.io.validate import validate_dataset

#: The steps of a write that publish something, in order; a crash is injected before and after each.
PUBLISH_STEPS = ("publish", "write_arrow_atomic", "write_scenes_part", "commit", "write_bytes_atomic", "remove_unreferenced")


def _scene_ids(root) -> list[str]:
    return open_dataset(root).scene_ids


def _crash_at(step: str, when: str, nth: int, fn, *args, **kwargs) -> None:
    """In a child: call ``fn(*args, **kwargs)`` and SIGKILL this process ``when`` ("before" or
    "after") the ``nth`` call of publish step ``step``."""
    from dynamicverse.io import snapshot, writer

    module = {"commit": snapshot, "write_bytes_atomic": snapshot, "remove_unreferenced": snapshot}.get(step, writer)
    original = getattr(module, step)
    calls = [0]

    def wrapped(*a, **k):
        calls[0] += 1
        if calls[0] == nth and when == "before":
            os.kill(os.getpid(), signal.SIGKILL)
        result = original(*a, **k)
        if calls[0] == nth and when == "after":
            os.kill(os.getpid(), signal.SIGKILL)
        return result

    setattr(module, step, wrapped)
    fn(*args, **kwargs)


def _write(root, mode: str, scenes: list[str]) -> None:
    write_dataset([toy_scene(s, num_frames=3) for s in scenes], root, mode=mode, max_shard_bytes=6_000)


def _run_crashing(root, mode, scenes, step, when, nth) -> int:
    return _run_child(step, when, nth, _write, str(root), mode, scenes)


def _run_child(step, when, nth, fn, *args) -> int:
    ctx = mp.get_context("fork")
    child = ctx.Process(target=_crash_at, args=(step, when, nth, fn, *args))
    child.start()
    child.join(60)
    return child.exitcode


@pytest.mark.parametrize("mode", ["append", "overwrite"])
@pytest.mark.parametrize("step", PUBLISH_STEPS)
@pytest.mark.parametrize("when", ["before", "after"])
def test_a_write_killed_at_any_publish_step_leaves_the_last_version_readable(tmp_path, mode, step, when):
    root = tmp_path / "ds"
    write_dataset([toy_scene("a", num_frames=3), toy_scene("b", num_frames=3)], root, max_shard_bytes=6_000)
    before = _scene_ids(root)
    new = ["c", "d"]
    code = _run_crashing(root, mode, new, step, when, nth=1)
    committed = {"append": before + new, "overwrite": new}[mode]
    seen = _scene_ids(root)
    if code == -signal.SIGKILL:
        # killed: the dataset is the previous version, or (killed after the commit) the new one
        assert seen in (before, committed), (step, when, seen)
    else:
        assert code == 0 and seen == committed  # the step was never reached (overwrite only removes)
    report = validate_dataset(str(root))
    assert report.ok, [str(p) for p in report.problems]
    # the next write succeeds and ignores (or reuses the names of) the leftovers
    write_dataset([toy_scene("e", num_frames=3)], root, mode="append", max_shard_bytes=6_000)
    assert _scene_ids(root) == seen + ["e"]
    assert validate_dataset(str(root)).ok
    snapshots.vacuum(root)
    assert validate_dataset(str(root)).ok and _scene_ids(root) == seen + ["e"]
    assert not [e for e in os.listdir(root) if e.endswith(".tmp")]


@pytest.mark.parametrize("step", ["publish", "write_arrow_atomic", "write_scenes_part", "commit", "write_bytes_atomic"])
@pytest.mark.parametrize("when", ["before", "after"])
def test_a_create_killed_at_any_publish_step_leaves_no_dataset_or_the_new_one_and_a_retry_works(tmp_path, step, when):
    root = tmp_path / "ds"
    code = _run_crashing(root, "create", ["a", "b"], step, when, nth=1)
    assert code == -signal.SIGKILL, "every step of a create is reached"
    if snapshots.list_versions(root):  # killed after the commit
        assert _scene_ids(root) == ["a", "b"] and validate_dataset(str(root)).ok
        return
    with pytest.raises(CatalogError, match="no committed version"):
        open_dataset(root)
    # the retry (a plain create) takes over the leftovers of the write that never committed
    write_dataset([toy_scene(s, num_frames=3) for s in ("a", "b")], root, max_shard_bytes=6_000)
    assert _scene_ids(root) == ["a", "b"] and validate_dataset(str(root)).ok
    snapshots.vacuum(root)
    assert validate_dataset(str(root)).ok and not [e for e in os.listdir(root) if e.endswith(".tmp")]


def _merge(inputs, out) -> None:
    from dynamicverse.pipeline.building import merge

    merge(inputs, out)


@pytest.mark.parametrize("step, nth", [("link_atomic", 1), ("link_atomic", 3), ("commit", 1), ("write_bytes_atomic", 1)])
@pytest.mark.parametrize("when", ["before", "after"])
def test_a_merge_killed_at_any_publish_step_leaves_its_inputs_and_a_retry_works(tmp_path, step, nth, when):
    from dynamicverse.pipeline.building import merge

    inputs = [str(tmp_path / "n0"), str(tmp_path / "n1")]
    write_dataset([toy_scene(s, num_frames=3) for s in ("a", "b")], inputs[0], max_shard_bytes=6_000)
    write_dataset([toy_scene(s, num_frames=3) for s in ("c", "d")], inputs[1], max_shard_bytes=6_000)
    out = tmp_path / "merged"
    assert _run_child(step, when, nth, _merge, inputs, str(out)) == -signal.SIGKILL
    assert [_scene_ids(p) for p in inputs] == [["a", "b"], ["c", "d"]]
    assert all(validate_dataset(p).ok for p in inputs)
    if not snapshots.list_versions(out):
        with pytest.raises(CatalogError, match="no committed version"):
            open_dataset(out)
        merge(inputs, out)  # the retry replaces the leftovers
    assert _scene_ids(out) == ["a", "b", "c", "d"] and validate_dataset(str(out)).ok
    write_dataset([toy_scene("e", num_frames=3)], out, mode="append")
    assert _scene_ids(out)[-1] == "e" and validate_dataset(str(out)).ok


def test_a_failing_source_during_overwrite_keeps_the_old_dataset(tmp_path):
    root = tmp_path / "ds"
    write_dataset([toy_scene("a", num_frames=3)], root)

    def scenes():
        yield toy_scene("b", num_frames=3)
        raise RuntimeError("the source broke")

    with pytest.raises(RuntimeError, match="the source broke"):
        write_dataset(scenes(), root, mode="overwrite")
    assert _scene_ids(root) == ["a"] and validate_dataset(str(root)).ok


def _append(root, name, timeout):
    try:
        write_dataset([toy_scene(name, num_frames=4)], root, mode="append", lock_timeout=timeout)
        return "ok"
    except DatasetLockedError as err:
        return f"refused: {err}"


@pytest.mark.parametrize("writers", [2, 4])
def test_concurrent_appenders_all_land_exactly_once(tmp_path, writers):
    root = tmp_path / "ds"
    write_dataset([toy_scene("base", num_frames=4)], root)
    names = [f"w{i}" for i in range(writers)]
    with mp.get_context("spawn").Pool(writers) as pool:
        results = pool.starmap(_append, [(str(root), n, 60.0) for n in names])
    assert results == ["ok"] * writers
    ids = _scene_ids(root)
    assert sorted(ids) == sorted(["base", *names]) and len(ids) == len(set(ids))
    assert validate_dataset(str(root)).ok
    assert snapshots.list_versions(root) == list(range(1, writers + 2))


def test_a_second_writer_is_refused_naming_the_holder(tmp_path):
    root = tmp_path / "ds"
    write_dataset([toy_scene("base", num_frames=4)], root)
    with snapshots.DatasetLock(root, "a long build"):
        ctx = mp.get_context("spawn")
        with ctx.Pool(1) as pool:
            result = pool.apply(_append, (str(root), "late", 0.0))
    assert result.startswith("refused:") and f"pid {os.getpid()}" in result and "a long build" in result
    assert _scene_ids(root) == ["base"]


def _read_loop(root, seconds: float, queue) -> None:
    errors, opens = [], 0
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        try:
            ds = open_dataset(root)
            ds.scene(ds.scene_ids[-1])[0]
            opens += 1
        except Exception as err:  # noqa: BLE001 - any error is the failure this test looks for
            errors.append(f"{type(err).__name__}: {err}")
    queue.put((opens, errors))


def test_a_reader_looping_while_writers_append_never_errors(tmp_path):
    root = tmp_path / "ds"
    write_dataset([toy_scene("base", num_frames=4)], root)
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    reader = ctx.Process(target=_read_loop, args=(str(root), 6.0, queue))
    reader.start()
    for i in range(8):
        write_dataset([toy_scene(f"s{i}", num_frames=4)], root, mode="append")
    opens, errors = queue.get(timeout=60)
    reader.join(30)
    assert not errors, errors[:3]
    assert opens > 10


def test_versions_can_be_listed_opened_and_vacuumed(tmp_path):
    root = tmp_path / "ds"
    write_dataset([toy_scene("a", num_frames=3)], root)
    write_dataset([toy_scene("b", num_frames=3)], root, mode="append")
    write_dataset([toy_scene("c", num_frames=3)], root, mode="append")
    assert snapshots.list_versions(root) == [1, 2, 3]
    assert [open_dataset(root, version=v).scene_ids for v in (1, 2, 3)] == [["a"], ["a", "b"], ["a", "b", "c"]]
    with pytest.raises(CatalogError, match="no version 7"):
        open_dataset(root, version=7)
    # an append wrote only the new scene's files: the first version's parts are untouched
    first = snapshots.read_snapshot(root, 1)["catalog"]
    third = snapshots.read_snapshot(root, 3)["catalog"]
    assert third["scenes"][0] == first["scenes"][0] and third["frames"][0] == first["frames"][0]
    assert len(third["scenes"]) == 3
    (tmp_path / "ds" / "shard-000099.tar").write_bytes(b"left by a crashed writer")
    removed = snapshots.vacuum(root, keep=2)
    assert "shard-000099.tar" in removed and "_versions/00000000000000000001.json" in removed
    assert snapshots.list_versions(root) == [2, 3]
    assert open_dataset(root, version=2).scene_ids == ["a", "b"] and validate_dataset(str(root)).ok


def test_a_release_0_1_dataset_opens_and_takes_appends(tmp_path):
    """A dataset in release 0.1's layout (manifest.json, frames.parquet and scenes.parquet at the
    root, catalog ``{file: sha256}``), made from this release's parts the way 0.1 wrote them."""
    import hashlib

    root, legacy = tmp_path / "new", tmp_path / "legacy"
    write_dataset([toy_scene("a", num_frames=3), toy_scene("b", num_frames=3)], root)
    ds = open_dataset(root)
    legacy.mkdir()
    for shard in ds.manifest["shards"]:
        shutil.copy(root / shard["name"], legacy / shard["name"])
    pq.write_table(ds.frames, legacy / "frames.parquet", compression="zstd")
    pq.write_table(ds.scenes, legacy / "scenes.parquet", compression="zstd")
    digest = {name: hashlib.sha256((legacy / name).read_bytes()).hexdigest() for name in ("frames.parquet", "scenes.parquet")}
    manifest = {k: ds.manifest[k] for k in ("format", "schema_version", "package_version", "rgb_format", "depth_encoding", "shards")}
    manifest.update(num_scenes=2, num_frames=6, catalog=digest)
    (legacy / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")

    old = open_dataset(legacy)
    assert old.manifest["version"] == 0 and old.scene_ids == ["a", "b"] and validate_dataset(str(legacy)).ok
    assert old.frames.to_pylist() == ds.frames.to_pylist()
    def named(runs):  # the runs with shard names, comparable across catalog layouts
        return [(runs.shards[c], s, a, b) for c, s, a, b in zip(*runs[1:])]

    assert named(old.frame_runs()) == named(ds.frame_runs())
    write_dataset([toy_scene("c", num_frames=3)], legacy, mode="append")
    assert open_dataset(legacy).scene_ids == ["a", "b", "c"] and validate_dataset(str(legacy)).ok
    assert open_dataset(legacy, version=0).scene_ids == ["a", "b"]
    write_dataset([toy_scene("d", num_frames=3)], legacy, mode="overwrite")
    assert open_dataset(legacy).scene_ids == ["d"] and not (legacy / "frames.parquet").exists()


def test_a_newer_catalog_format_is_refused(tmp_path):
    root = tmp_path / "ds"
    write_dataset([toy_scene("a", num_frames=3)], root)
    edit_snapshot(root, lambda snapshot: snapshot.update(format_version=99))
    newest = root / "_versions" / "00000000000000000001.json"
    with pytest.raises(CatalogError, match="catalog format version 99") as info:
        open_dataset(root)
    assert info.value.file == str(newest)


def test_two_builds_into_one_out_the_second_is_refused(tmp_path):
    from dynamicverse.pipeline import build

    with snapshots.DatasetLock(tmp_path / "out", "build"):
        ctx = mp.get_context("spawn")
        with ctx.Pool(1) as pool:
            message = pool.apply(_try_build, (str(tmp_path / "out"),))
    assert "another writer holds this dataset's lock" in message and "build since" in message
    assert build is not None


def _try_build(out: str) -> str:
    from dynamicverse.pipeline import build

    try:
        build("synthetic", "unused", out, resume=True, builder_options={"scenes": 1})
    except DatasetLockedError as err:
        return str(err)
    return "built"


def test_arrow_parts_are_what_the_reader_memory_maps(tmp_path):
    root = tmp_path / "ds"
    write_dataset([toy_scene("a", num_frames=3)], root)
    (part,) = snapshots.read_snapshot(root)["catalog"]["frames"]
    with pa.memory_map(str(root / part["name"])) as source:
        table = pa.ipc.open_file(source).read_all()
    assert table.num_rows == 3 and table.column("scene_id").to_pylist() == ["a"] * 3


def test_an_open_dataset_pickles_without_its_open_files_and_reads_after(tmp_path):
    """Spawned DataLoader workers receive the dataset pickled: no memory map or Parquet reader goes
    with it, and the copy opens the parts it reads itself."""
    import pickle

    root = tmp_path / "ds"
    write_dataset([toy_scene("a", num_frames=3), toy_scene("b", num_frames=3)], root)
    ds = open_dataset(root)
    expected = ds.scene("b")[2].rgb
    copy = pickle.loads(pickle.dumps(ds))
    assert (copy.scene("b")[2].rgb == expected).all() and copy.scene_ids == ["a", "b"]


def test_opening_reads_no_frames_part(tmp_path):
    """Opening and building a loader read the snapshot and the scenes' light columns only: a
    frames part made unreadable is noticed by the first item that needs it, not before."""
    from dynamicverse.loaders import ClipDataset

    root = tmp_path / "ds"
    write_dataset([toy_scene("a", num_frames=4), toy_scene("b", num_frames=4)], root, max_shard_bytes=6_000)
    parts = snapshots.read_snapshot(root)["catalog"]["frames"]
    assert len(parts) >= 2
    (root / parts[-1]["name"]).write_bytes(b"not arrow")
    clips = ClipDataset(root, 2)
    assert len(clips) == 4 and clips[0]["rgb"].shape[0] == 2  # scene a lies in the first part
    with pytest.raises(CatalogError, match="sha256 does not match") as info:
        clips[len(clips) - 1]
    assert info.value.scene == "b"


def test_appends_hold_the_content_of_a_one_shot_write(tmp_path):
    """Scenes appended one write at a time read back as the same catalog rows (but where their
    members lie) and the same member bytes as the same scenes written at once."""
    names = ["a", "b", "c"]
    write_dataset([toy_scene(n, num_frames=3) for n in names], tmp_path / "once")
    write_dataset([toy_scene("a", num_frames=3)], tmp_path / "appended")
    for n in names[1:]:
        write_dataset([toy_scene(n, num_frames=3)], tmp_path / "appended", mode="append")
    once, appended = open_dataset(tmp_path / "once"), open_dataset(tmp_path / "appended")
    assert once.scenes.equals(appended.scenes) and once.num_frames == appended.num_frames == 9
    placement = [c for c in once.frames.column_names if c == "shard" or c.endswith("_offset")]
    assert once.frames.drop_columns(placement).equals(appended.frames.drop_columns(placement))
    fields = ("rgb", "depth", "instance_mask", "camera")
    for n in names:
        for row_once, row_appended in zip(once.frame_rows(n), appended.frame_rows(n)):
            for field in fields:
                assert once._read_member(row_once, field) == appended._read_member(row_appended, field)


def test_a_pickled_catalog_shares_its_scenes_table_through_shared_memory(tmp_path):
    """What a spawned worker receives names a shared-memory Arrow file, memory-mapped by the copy,
    and removed once the original is gone."""
    import gc
    import pickle

    from dynamicverse.io import catalog

    root = tmp_path / "ds"
    write_dataset([toy_scene("a", num_frames=3), toy_scene("b", num_frames=3)], root)
    parts = open_dataset(root)._scene_parts
    state = parts.__getstate__()
    path = state["light"]
    assert isinstance(path, str) and path.startswith(catalog.SHARED_MEMORY) and os.path.exists(path)
    copy = pickle.loads(pickle.dumps(parts))
    assert copy.light.equals(parts.light) and copy.light["scene_id"].to_pylist() == ["a", "b"]
    del parts, state
    gc.collect()
    assert not os.path.exists(path)
    assert copy.light["scene_id"].to_pylist() == ["a", "b"]  # the copy's mapping outlives the file's name


def test_a_full_disk_when_the_last_shard_is_finished_leaves_no_temporary(tmp_path, monkeypatch):
    import errno

    from dynamicverse.io.tarshard import TarShard

    root = tmp_path / "ds"
    write_dataset([toy_scene("a", num_frames=3)], root)
    real_finish = TarShard.finish

    def full_disk(self):
        real_finish(self)
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(TarShard, "finish", full_disk)
    with pytest.raises(OSError, match="No space left"):
        write_dataset([toy_scene("b", num_frames=3)], root, mode="append")
    assert not [e for e in os.listdir(root) if e.endswith(".tmp")]
    assert _scene_ids(root) == ["a"] and validate_dataset(str(root)).ok


def test_compacting_the_scenes_catalog_of_a_dataset_grown_by_appends(tmp_path):
    """13 commits, 13 scenes parts: compaction commits one part with the same scenes in the same
    order (so every frame still reads), the older version still opens with its 13, vacuum then
    removes them, a later append adds one part, and a held lock refuses the compaction."""
    import numpy as np

    from dynamicverse.io.writer import compact_scenes

    root = tmp_path / "ds"
    grown_by_appends(root, 13)
    before = open_dataset(root)
    assert len(before.manifest["catalog"]["scenes"]) == 13
    rgb = {s: before.read_frames(s, [0, 1], ["rgb"])["rgb"] for s in before.scene_ids}
    committed = compact_scenes(root)
    after = open_dataset(root)
    assert committed["operation"] == "compact" and after.manifest["version"] == before.manifest["version"] + 1
    assert len(after.manifest["catalog"]["scenes"]) == 1 and after.scene_ids == before.scene_ids
    assert after.manifest["catalog"]["frames"] == before.manifest["catalog"]["frames"]
    assert after.scenes.equals(before.scenes)
    for scene_id in after.scene_ids:
        assert np.array_equal(after.read_frames(scene_id, [0, 1], ["rgb"])["rgb"], rgb[scene_id])
    assert len(open_dataset(root, version=before.manifest["version"]).manifest["catalog"]["scenes"]) == 13
    assert validate_dataset(root).ok
    parts = lambda: sorted(n for n in os.listdir(root / "_catalog") if n.startswith("scenes-"))  # noqa: E731
    assert len(parts()) == 2 * 14  # a light and an objects file per part, the old ones still referenced
    snapshots.vacuum(os.fspath(root), keep=1)
    assert len(parts()) == 2
    write_dataset([toy_scene("s13", num_frames=2, seed=13)], root, mode="append")
    assert len(open_dataset(root).manifest["catalog"]["scenes"]) == 2
    with snapshots.DatasetLock(os.fspath(root), "a test holding the lock"):
        ctx = mp.get_context("fork")
        proc = ctx.Process(target=_compact_expecting_the_lock, args=(os.fspath(root),))
        proc.start()
        proc.join(60)
        assert proc.exitcode == 0
    with pytest.raises(CatalogError, match="local dataset directory"):
        compact_scenes("s3://bucket/ds")


def _compact_expecting_the_lock(root: str) -> None:
    from dynamicverse.io.writer import compact_scenes

    try:
        compact_scenes(root)
    except DatasetLockedError as err:
        os._exit(0 if "a test holding the lock" in str(err) else 2)
    os._exit(1)
