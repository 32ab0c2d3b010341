"""The per-scene stage cache: hits and misses, counted by the stages that run."""

import os

import numpy as np

from dynamicverse import open_dataset
from dynamicverse.pipeline.cache import SceneCache, stage_keys
from dynamicverse.pipeline.config import PipelineConfig
from dynamicverse.pipeline.building import build
from dynamicverse.pipeline.graph import default_graph
from pipeline_helpers import SEMANTIC, SMALL, STAGES, counts

OPTIONS = {"scenes": 3, **SMALL}


def run(tmp_path, config=None, **kwargs):
    return build("synthetic", tmp_path, tmp_path / "out", config=config, builder_options=OPTIONS, resume=True, progress=False, **kwargs)


def test_reruns_skip_cached_stages_and_a_config_change_reruns_that_stage_and_what_follows(tmp_path):
    first = run(tmp_path)
    assert first.stage_runs == counts(STAGES, 3) and first.stage_cached == {}

    same = run(tmp_path)
    assert same.stage_runs == {} and same.built == 0 and same.reused == 3 and same.scenes == 3

    reconstruct = run(tmp_path, {"reconstruct": {"seed": 7}})
    # the semantic stages after it read the reconstruction's outputs, so they run again too; the
    # prefilter and the moving objects, before it, stay cached
    assert reconstruct.stage_runs == counts(("reconstruct", *SEMANTIC, "write"), 3) and reconstruct.stage_cached == {"curate": 3, "prefilter": 3, "objects": 3}

    write = run(tmp_path, {"reconstruct": {"seed": 7}, "write": {"rgb_format": "png"}})
    assert write.stage_runs == {"write": 3} and write.stage_cached == counts(STAGES[:-1], 3)
    assert open_dataset(tmp_path / "out").manifest["rgb_format"] == "png"

    curate = run(tmp_path, {"curate": {"max_frames": 4}})
    assert curate.stage_runs == counts(STAGES, 3)
    assert open_dataset(tmp_path / "out").frames.num_rows == 12

    back = run(tmp_path)  # the first config again: its stage outputs are still cached
    assert back.stage_runs == {"write": 3} and back.stage_cached == counts(STAGES[:-1], 3)


def test_cache_files_are_per_scene_and_stage_and_a_corrupt_entry_is_a_miss(tmp_path):
    run(tmp_path)
    folder = tmp_path / "out" / ".dynamicverse" / "cache" / "synthetic-0002"
    assert sorted(n.split("-")[0] for n in os.listdir(folder)) == sorted(STAGES[:-1])
    cache = SceneCache(tmp_path / "out", "synthetic-0002")
    entry = next(folder.glob("curate-*.npz"))
    artefacts, warnings = cache.load("curate", entry.stem.split("-", 1)[1])
    assert np.array_equal(artefacts["frame_indices"], np.arange(6)) and float(artefacts["fps"]) == 30.0 and warnings == []
    entry.write_bytes(b"not a zip file")
    os.remove(tmp_path / "out" / ".dynamicverse" / "parts" / "synthetic-0002" / "part.json")  # the part is incomplete
    again = run(tmp_path)
    assert again.stage_runs == {"curate": 1, "write": 1} and again.stage_cached == counts(STAGES[1:-1], 1) and again.reused == 2


def test_keys_chain_through_the_inputs():
    a, b = stage_keys(default_graph(), "source-a"), stage_keys(default_graph(), "source-b")
    assert all(a[name] != b[name] for name in a)
    changed = stage_keys(default_graph(PipelineConfig.from_dict({"reconstruct": {"seed": 1}})), "source-a")
    assert changed["curate"] == a["curate"] and changed["reconstruct"] != a["reconstruct"] and changed["write"] != a["write"]
    assert stage_keys(default_graph(), "source-a") == a


def test_an_entry_round_trips_its_arrays_and_values_deflated(tmp_path):
    """Arrays of every kind (0-d, scalars, bool, uint16, float32 with NaN) and JSON values come
    back equal; members are deflated (an ``.npz`` that ``np.load`` reads as any other)."""
    import zipfile

    cache = SceneCache(tmp_path, "scene")
    depth = np.linspace(0, 1, 2 * 48 * 64, dtype=np.float32).reshape(2, 48, 64)
    depth[0, 0, 0] = np.nan
    arrays = {"depth": depth, "mask": np.eye(64, dtype=bool)[None], "ids": np.arange(7, dtype=np.uint16), "fps": np.float64(30.0),
              "zero_d": np.array(3, np.int64)}
    cache.save("stage", "k1", {**arrays, "report": {"a": [1, 2], "b": "x"}}, ["a warning"])
    artefacts, warnings = cache.load("stage", "k1")
    assert warnings == ["a warning"] and artefacts["report"] == {"a": [1, 2], "b": "x"}
    for name, value in arrays.items():
        assert artefacts[name].dtype == np.asarray(value).dtype and np.array_equal(artefacts[name], value, equal_nan=True), name
    with zipfile.ZipFile(cache.path("stage", "k1")) as archive:
        assert {i.compress_type for i in archive.infolist()} == {zipfile.ZIP_DEFLATED}
        assert archive.getinfo("depth.npy").compress_size < archive.getinfo("depth.npy").file_size
