"""The per-scene tables (dynamicverse.io.records): one failures table for the writer and the
pipeline, a previous release's failures.json still read, appends keeping earlier failures."""

import json

import pytest

from conftest import toy_scene
from dynamicverse import open_dataset, write_dataset
from dynamicverse.cli.info import summarize
from dynamicverse.errors import SchemaError
from dynamicverse.io.records import failure_row, read_exclusions, read_failures, write_exclusions, write_failures
from dynamicverse.io.validate import validate_dataset


def failing_scene(scene_id):
    """A scene whose frames raise a SchemaError (what write_dataset(on_error="skip") records)."""
    scene = toy_scene(scene_id)

    def frames():
        raise SchemaError("no frames here", field="rgb")
        yield

    scene.frames = frames()
    return scene


def test_tables_round_trip_sorted_and_vanish_when_empty(tmp_path):
    rows = {s: failure_row(s, "reconstruct", ValueError(f"bad {s}"), "trace") for s in ("b", "a")}
    write_failures(tmp_path, rows)
    read = read_failures(tmp_path)
    assert list(read) == ["a", "b"] and read["b"]["message"] == "bad b" and read["a"]["error"] == "ValueError"
    write_exclusions(tmp_path, {"a": {"scene": "a", "stage": "filter", "reasons": ["too dark"], "time": None}})
    assert read_exclusions(tmp_path)["a"]["reasons"] == ["too dark"]
    write_failures(tmp_path, {})
    write_exclusions(tmp_path, {})
    assert read_failures(tmp_path) == {} and read_exclusions(tmp_path) == {} and list(tmp_path.iterdir()) == []


def test_a_dataset_of_the_previous_release_with_failures_json_opens_and_its_failures_are_read(tmp_path):
    write_dataset([toy_scene("ok")], tmp_path)
    legacy = [{"scene_id": "bad", "error": "SchemaError", "message": "frame 4: broken", "traceback": "Traceback ..."}]
    (tmp_path / "failures.json").write_text(json.dumps(legacy, indent=2))
    assert open_dataset(tmp_path).scene_ids == ["ok"]
    assert validate_dataset(str(tmp_path)).ok
    assert summarize(str(tmp_path))["scenes"] == 1
    row = read_failures(tmp_path)["bad"]
    assert (row["stage"], row["error"], row["message"], row["time"]) == ("write", "SchemaError", "frame 4: broken", None)


def test_append_keeps_earlier_failures_and_drops_those_now_written(tmp_path):
    report = write_dataset([toy_scene("a"), failing_scene("b"), failing_scene("c")], tmp_path, on_error="skip")
    assert [row["scene"] for row in report.failures] == ["b", "c"]
    write_dataset([toy_scene("b", seed=1), failing_scene("e")], tmp_path, mode="append", on_error="skip")
    assert list(read_failures(tmp_path)) == ["c", "e"]
    assert open_dataset(tmp_path).scene_ids == ["a", "b"]


def test_appending_to_a_dataset_with_failures_json_moves_its_rows_into_the_table(tmp_path):
    write_dataset([toy_scene("a")], tmp_path)
    legacy = [{"scene_id": s, "error": "SchemaError", "message": "m", "traceback": "t"} for s in ("b", "d")]
    (tmp_path / "failures.json").write_text(json.dumps(legacy))
    write_dataset([toy_scene("b", seed=1), failing_scene("e")], tmp_path, mode="append", on_error="skip")
    assert list(read_failures(tmp_path)) == ["d", "e"] and not (tmp_path / "failures.json").exists()


@pytest.mark.parametrize("legacy", [False, True])
def test_overwrite_removes_the_failures_table(tmp_path, legacy):
    write_dataset([toy_scene("a"), failing_scene("b")], tmp_path, on_error="skip")
    if legacy:
        (tmp_path / "failures.parquet").unlink()
        (tmp_path / "failures.json").write_text("[]")
    write_dataset([toy_scene("c")], tmp_path, mode="overwrite")
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith("failures")) == []
    assert read_failures(tmp_path) == {}
