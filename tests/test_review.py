"""Human review: export a queue of captions and masks, apply decisions, serve the reviewed dataset, undo."""

from __future__ import annotations

import csv
import hashlib
import json
import os
import shutil
from datetime import datetime, timezone

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from dynamicverse import open_dataset, write_dataset
from dynamicverse.errors import CatalogError, DatasetExistsError, SchemaError
from dynamicverse.io.validate import validate_dataset
from dynamicverse.io.review import Decision, ItemRef, Review
from dynamicverse.review import apply_decisions, export_queue
from dynamicverse.schemas import Captions, Frame, Provenance, Scene, SceneInfo, SceneObject
from dynamicverse.viz import object_strip
from conftest import edit_snapshot
from http_server import serve

H, W = 24, 32
WHEN = datetime(2025, 6, 1, 12, 0, tzinfo=timezone.utc)
PARK_CAPTIONS = Captions(scene="A dog chases a ball in a park", camera="The camera pans left slowly",
                         summary="A dog chases a ball while the camera pans left")
DOG, BALL = np.s_[2:10, 2:12], np.s_[14:20, 18:26]


def _scene(scene_id, num_frames, objects, *, captions=Captions(), modalities=("instance_mask",), seed=0):
    """A scene of flat random colours; object 1 covers ``DOG`` on every frame, object 3 ``BALL`` on its frames."""
    info = SceneInfo(id=scene_id, source="toy", num_frames=num_frames, height=H, width=W, fps=10.0, modalities=modalities,
                     objects=objects, captions=captions,
                     provenance=Provenance(package_version="test",
                                           modality_sources={"captions.scene": "template:scene:v1", "instance_mask": "ground_truth:toy"}))

    def frames():
        rng = np.random.default_rng(seed)
        for i in range(num_frames):
            mask = np.zeros((H, W), np.uint16)
            for obj in objects:
                if i in obj.frames:
                    mask[BALL if obj.id == 3 else DOG] = obj.id
            yield Frame(index=i, timestamp=i / 10, rgb=rng.integers(0, 256, (H, W, 3), dtype=np.uint8), K=np.eye(3),
                        cam2world=np.eye(4), instance_mask=mask if modalities else None)

    return Scene(info, frames())


def _park():
    return _scene("park", 6, [SceneObject(1, "dog", list(range(6)), caption="a brown dog"),
                              SceneObject(3, "ball", [1, 2, 3, 4], caption="a red ball")], captions=PARK_CAPTIONS)


def _room():
    return _scene("room", 4, [SceneObject(2, "cat", list(range(4)))], seed=1)


def _bare():
    return _scene("bare", 3, [SceneObject(5, "crate", [0, 1, 2], caption="a wooden crate")], modalities=(), seed=2)


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    """park: all three captions, a dog (1) and a ball (3) with captions and masks; room: a cat mask, no
    captions; bare: no masks, a crate with a caption."""
    out = tmp_path_factory.mktemp("reviewable")
    write_dataset([_park(), _room(), _bare()], out, rgb_format="png")
    return out


@pytest.fixture
def dataset(source, tmp_path):
    """A fresh copy of :func:`source` to review."""
    return shutil.copytree(source, tmp_path / "ds")


def _write_csv(path, text: str):
    path.write_text("item,decision,text,reviewer\n" + text, encoding="utf-8")
    return path


def _read_csv(path) -> list[dict]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def _stored_files(root) -> dict[str, str]:
    names = [n for n in os.listdir(root) if n.startswith("shard-")] + [f"_catalog/{n}" for n in os.listdir(root / "_catalog") if not n.startswith("review-")]
    return {n: hashlib.sha256((root / n).read_bytes()).hexdigest() for n in names}


def _review_file(root):
    """The review part the newest snapshot lists."""
    return root / json.loads((root / "manifest.json").read_text())["catalog"]["review"]["name"]


DECISIONS = """park/caption.scene,edit,A dog chases a red ball across the grass,alice
park/caption.camera,accept,,alice
park/caption.summary,reject,,bob
park/object.1.caption,edit,a small brown dog,
park/object.3.mask,reject,,
park/object.1.mask,,,
room/object.2.mask,accept,,bob
"""


def test_export_writes_items_previews_and_an_empty_decisions_template(dataset, tmp_path):
    queue = export_queue(dataset, tmp_path / "queue")
    rows = _read_csv(tmp_path / "queue" / "items.csv")
    assert [(r["item"], r["kind"], r["object_id"], r["category"], r["text"]) for r in rows] == [
        ("park/caption.scene", "scene_caption", "", "", PARK_CAPTIONS.scene),
        ("park/caption.camera", "camera_caption", "", "", PARK_CAPTIONS.camera),
        ("park/caption.summary", "summary_caption", "", "", PARK_CAPTIONS.summary),
        ("park/object.1.caption", "object_caption", "1", "dog", "a brown dog"),
        ("park/object.1.mask", "object_mask", "1", "dog", ""),
        ("park/object.3.caption", "object_caption", "3", "ball", "a red ball"),
        ("park/object.3.mask", "object_mask", "3", "ball", ""),
        ("room/object.2.mask", "object_mask", "2", "cat", ""),  # no captions: the mask is still exported
        ("bare/object.5.caption", "object_caption", "5", "crate", "a wooden crate"),  # no masks: no mask item
    ]
    assert (queue.scenes, queue.captions, queue.masks, queue.items) == (3, 6, 3, 9)
    assert all(r["scene"] == r["item"].split("/")[0] and r["review_decision"] == "" for r in rows)
    import cv2

    for r in rows:
        assert r["preview"] == f"previews/{r['item']}.jpg"
        image = cv2.imread(str(tmp_path / "queue" / r["preview"]))
        assert image is not None and image.shape[0] > H and image.shape[1] > W, r["item"]
    assert (tmp_path / "queue" / "decisions.csv").read_text() == "item,decision,text,reviewer\n"
    with pytest.raises(DatasetExistsError, match="not empty"):
        export_queue(dataset, tmp_path / "queue")


def test_object_preview_tints_only_that_objects_mask(dataset):
    from dynamicverse.viz import object_colour

    handle = open_dataset(dataset).scene("park")
    strip = object_strip(handle, 3)
    assert strip.shape == (22 + 5 * H + 18, 4 + 4 * (5 * W + 4), 3)  # 4 frames (1..4), magnified 5x
    for column, index in enumerate([1, 2, 3, 4]):
        rgb = handle[index].rgb.astype(np.float64)
        x0 = 4 + column * (5 * W + 4)
        ball_pixel, dog_pixel = strip[22 + 5 * 16 + 2, x0 + 5 * 20 + 2], strip[22 + 5 * 5 + 2, x0 + 5 * 5 + 2]
        np.testing.assert_array_equal(ball_pixel, np.round(0.5 * rgb[16, 20] + 0.5 * np.array(object_colour(3))))
        np.testing.assert_array_equal(dog_pixel, rgb[5, 5])


def test_apply_serves_the_reviewed_dataset_and_deleting_the_review_restores_it(dataset, tmp_path):
    stored = _stored_files(dataset)
    original = open_dataset(dataset)
    report = apply_decisions(dataset, _write_csv(tmp_path / "decisions.csv", DECISIONS), reviewer="carol", now=WHEN)
    assert (report.decisions, report.counts, report.skipped, report.items) == (6, {"edit": 2, "accept": 2, "reject": 2}, 1, 6)

    ds = open_dataset(dataset)
    info = ds.scene_info("park")
    assert info.captions == Captions(scene="A dog chases a red ball across the grass", camera=PARK_CAPTIONS.camera, summary=None)
    assert [(o.id, o.caption) for o in info.objects] == [(1, "a small brown dog")]
    sources = info.provenance.modality_sources
    assert sources["captions.scene"] == "review:edited:template:scene:v1"
    assert (sources["captions.camera"], sources["captions.summary"]) == ("review:accepted", "review:rejected")
    assert (sources["objects.1.caption"], sources["objects.3.mask"]) == ("review:edited", "review:rejected:ground_truth:toy")
    assert ds.scene_info("room").objects == original.scene_info("room").objects
    assert ds.scene_info("bare") == original.scene_info("bare")

    # Served masks: the ball's pixels read 0; the stored members still hold them.
    rows = ds.frame_rows("park")
    for i in range(6):
        served, raw = ds.scene("park")[i].instance_mask, ds.read_field(rows[i], "instance_mask")
        assert not (served == 3).any() and (raw == 3).any() == (1 <= i <= 4)
        np.testing.assert_array_equal(served, np.where(raw == 3, 0, raw))
    assert ds.filter(text="red ball across").scene_ids == ["park"]
    assert ds.filter(text="while the camera").scene_ids == []  # the rejected summary
    assert ds.filter(text="a brown dog").scene_ids == []  # the edited object caption
    assert ds.filter(category="ball").scene_ids == [] and ds.filter(category="dog").scene_ids == ["park"]
    assert ds.filter(source="toy").scene_info("park") == info

    table = pq.read_table(_review_file(dataset)).to_pylist()
    assert [r["item"] for r in table] == sorted(["park/caption.scene", "park/caption.camera", "park/caption.summary",
                                                 "park/object.1.caption", "park/object.3.mask", "room/object.2.mask"])
    edit = next(r for r in table if r["item"] == "park/caption.scene")
    assert edit == {"item": "park/caption.scene", "scene_id": "park", "kind": "scene_caption", "object_id": None,
                    "decision": "edit", "original": PARK_CAPTIONS.scene, "new": "A dog chases a red ball across the grass",
                    "reviewer": "alice", "time": "2025-06-01T12:00:00+00:00", "original_source": "template:scene:v1",
                    "origin": "decisions.csv:2"}
    mask = next(r for r in table if r["item"] == "park/object.3.mask")
    assert (mask["kind"], mask["object_id"], mask["original"], mask["new"], mask["reviewer"], mask["origin"]) == (
        "object_mask", 3, None, None, "carol", "decisions.csv:6")
    manifest = json.loads((dataset / "manifest.json").read_text())
    assert manifest["catalog"]["review"]["sha256"] == hashlib.sha256(_review_file(dataset).read_bytes()).hexdigest()
    assert _stored_files(dataset) == stored  # shards and catalog tables untouched
    report = validate_dataset(str(dataset))
    assert report.ok, [str(p) for p in report.problems]
    with serve(dataset) as url:
        assert open_dataset(url).scene_info("park") == info

    export_queue(dataset, tmp_path / "queue")
    decided = {r["item"]: (r["review_decision"], r["review_text"], r["text"]) for r in _read_csv(tmp_path / "queue" / "items.csv")}
    assert decided["park/caption.scene"] == ("edit", "A dog chases a red ball across the grass", PARK_CAPTIONS.scene)
    assert decided["park/object.3.mask"] == ("reject", "", "") and decided["park/object.3.caption"] == ("", "", "a red ball")

    os.remove(_review_file(dataset))
    restored = open_dataset(dataset)
    assert restored.review is None and restored.scene_info("park") == original.scene_info("park")
    assert (restored.scene("park")[2].instance_mask == 3).any()
    assert validate_dataset(str(dataset)).ok


def test_loaders_serve_the_reviewed_captions_objects_and_masks(tmp_path):
    from dynamicverse.loaders import ClipDataset, ClipStream

    masked = tmp_path / "masked"  # only the scenes with instance masks: ClipStream loads every scene
    write_dataset([_park(), _room()], masked, rgb_format="png")
    apply_decisions(masked, _write_csv(tmp_path / "decisions.csv", DECISIONS), reviewer="carol", now=WHEN)
    wanted = ["instance_mask", "objects", "captions"]
    clip = next(c for c in ClipDataset(masked, 6, modalities=wanted) if c["scene_id"] == "park")
    streamed = next(c for c in ClipStream(masked, 6, modalities=wanted, shuffle=False) if c["scene_id"] == "park")
    for item in (clip, streamed):
        assert item["captions"] == {"scene": "A dog chases a red ball across the grass", "camera": PARK_CAPTIONS.camera, "summary": None}
        assert item["objects"]["ids"].tolist() == [1] and item["objects"]["captions"] == ["a small brown dog"]
        assert not (item["instance_mask"] == 3).any() and (item["instance_mask"] == 1).sum() == 6 * 8 * 10
    assert torch.equal(clip["instance_mask"], streamed["instance_mask"])
    room = next(c for c in ClipDataset(masked, 4, modalities=wanted) if c["scene_id"] == "room")
    assert (room["instance_mask"] == 2).sum() == 4 * 8 * 10  # an accepted mask is served as stored


def test_a_later_decision_replaces_an_earlier_one(dataset, tmp_path):
    apply_decisions(dataset, _write_csv(tmp_path / "first.csv", DECISIONS), reviewer="carol", now=WHEN)
    later = datetime(2025, 6, 2, 8, 30, tzinfo=timezone.utc)
    report = apply_decisions(dataset, _write_csv(tmp_path / "second.csv", "park/caption.summary,accept,,dave\n"), now=later)
    assert (report.decisions, report.items) == (1, 6)
    info = open_dataset(dataset).scene_info("park")
    assert info.captions.summary == PARK_CAPTIONS.summary and info.captions.scene.startswith("A dog chases a red ball")
    rows = {r["item"]: r for r in pq.read_table(_review_file(dataset)).to_pylist()}
    assert (rows["park/caption.summary"]["decision"], rows["park/caption.summary"]["reviewer"]) == ("accept", "dave")
    assert rows["park/caption.summary"]["time"] == "2025-06-02T08:30:00+00:00" and rows["park/caption.summary"]["origin"] == "second.csv:2"
    assert rows["park/caption.scene"]["time"] == "2025-06-01T12:00:00+00:00"


@pytest.mark.parametrize(
    "body, line, field, message",
    [
        ("nowhere/caption.scene,accept,,a\n", 2, "item", "no scene 'nowhere'"),
        ("park/caption.camera,accept,,a\npark/object.9.mask,reject,,a\n", 3, "item", "no object 9"),
        ("room/caption.scene,accept,,a\n", 2, "item", "no scene caption"),
        ("bare/object.5.mask,reject,,a\n", 2, "item", "no instance masks"),
        ("park/caption.sky,accept,,a\n", 2, "item", "not an item id"),
        ("park/caption.scene,maybe,,a\n", 2, "decision", "expected a decision of accept, edit, reject, got 'maybe'"),
        ("park/caption.scene,edit,,a\n", 2, "text", "an edit needs the new caption"),
        ("park/object.3.mask,edit,a ball,a\n", 2, "decision", "not edited"),
        ("park/caption.scene,accept,looks fine,a\n", 2, "text", "only for edits"),
        ("park/caption.scene,accept,,\n", 2, "reviewer", "no reviewer"),
        ("park/caption.scene,accept,,a\npark/caption.scene,reject,,a\n", 3, "item", "already decided on line 2"),
        ('park/caption.scene,edit,"two\nlines",a\npark/caption.camera,nope,,a\n', 4, "decision", "got 'nope'"),
    ],
)
def test_bad_rows_name_the_file_line_and_field_and_apply_nothing(dataset, tmp_path, body, line, field, message):
    path = _write_csv(tmp_path / "decisions.csv", body)
    with pytest.raises(SchemaError, match=f"line {line}: .*{message}") as caught:
        apply_decisions(dataset, path, now=WHEN)
    assert caught.value.file == str(path) and caught.value.field == field
    assert "review" not in json.loads((dataset / "manifest.json").read_text())["catalog"]
    assert not list((dataset / "_catalog").glob("review-*"))


def test_a_header_without_a_decision_column_is_refused(dataset, tmp_path):
    path = tmp_path / "decisions.csv"
    path.write_text("item,verdict\npark/caption.scene,accept\n")
    with pytest.raises(SchemaError, match="line 1: the header has no 'decision' column") as caught:
        apply_decisions(dataset, path, reviewer="a")
    assert caught.value.field == "decision"


def test_a_changed_review_table_is_refused_and_an_unlisted_one_ignored(dataset, tmp_path):
    apply_decisions(dataset, _write_csv(tmp_path / "decisions.csv", DECISIONS), reviewer="carol", now=WHEN)
    review_file = _review_file(dataset)
    good = review_file.read_bytes()
    review_file.write_bytes(good + b"\0")
    with pytest.raises(CatalogError, match="sha256 does not match"):
        open_dataset(dataset)
    problems = validate_dataset(str(dataset)).problems
    assert [p.file for p in problems] == [review_file.name]

    review_file.write_bytes(good)
    edit_snapshot(dataset, lambda snapshot: snapshot["catalog"].pop("review"))  # the file stays, unlisted
    ds = open_dataset(dataset)
    assert ds.review is None and ds.scene_info("park").captions == PARK_CAPTIONS


@pytest.mark.parametrize(
    "decision, message",
    [
        (Decision(ItemRef("gone", "scene_caption"), "reject", "x", None, "a", "t"), "the catalog has no scene 'gone'"),
        (Decision(ItemRef("park", "object_mask", 7), "reject", None, None, "a", "t"), "has no object 7"),
        (Decision(ItemRef("park", "scene_caption"), "accept", "another caption", None, "a", "t"), "differs from the catalog's"),
    ],
)
def test_a_review_that_does_not_fit_the_catalog_is_refused(dataset, decision, message):
    path = dataset / "_catalog" / "review-by-hand.parquet"
    pq.write_table(Review([decision]).table(), path)
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    edit_snapshot(dataset, lambda snapshot: snapshot["catalog"].update(review={"name": "_catalog/review-by-hand.parquet", "sha256": digest}))
    with pytest.raises(CatalogError, match=message) as caught:
        open_dataset(dataset)
    assert caught.value.file == str(path)


def test_cli_export_and_apply(dataset, tmp_path, capsys):
    from dynamicverse.cli import main

    assert main(["review", "export", str(dataset), "-o", str(tmp_path / "queue")]) == 0
    assert "9 items (6 captions, 3 masks) of 3 scenes" in capsys.readouterr().out
    decisions = _write_csv(tmp_path / "queue" / "decisions.csv", "park/caption.summary,reject,,\n")
    assert main(["review", "apply", str(dataset), str(decisions), "--reviewer", "erin"]) == 0
    assert "1 decisions applied (1 reject)" in capsys.readouterr().out
    assert open_dataset(dataset).scene_info("park").captions.summary is None

    bad = _write_csv(tmp_path / "bad.csv", "park/caption.summary,delete,,erin\n")
    assert main(["review", "apply", str(dataset), str(bad)]) == 1
    err = capsys.readouterr().err
    assert "bad.csv" in err and "field=decision" in err and "line 2" in err


def test_a_review_survives_appending_scenes_and_overwrite_removes_it(tmp_path):
    from dynamicverse.synthetic import make_scene

    root = tmp_path / "ds"
    scene = make_scene(0, 4, 24, 32, num_objects=1)
    scene.info.captions.scene = "a room"
    write_dataset([scene], root)
    decisions = tmp_path / "decisions.csv"
    decisions.write_text("item,decision,text,reviewer\nsynthetic-0000/caption.scene,edit,a tidy room,ana\n")
    apply_decisions(root, decisions)
    write_dataset([make_scene(1, 4, 24, 32, num_objects=1)], root, mode="append")
    ds = open_dataset(root)
    assert ds.scene_info("synthetic-0000").captions.scene == "a tidy room" and len(ds.scene_ids) == 2
    assert validate_dataset(str(root)).ok
    write_dataset([make_scene(2, 4, 24, 32, num_objects=1)], root, mode="overwrite")
    assert not list((root / "_catalog").glob("review-*")) and open_dataset(root).review is None
