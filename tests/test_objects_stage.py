"""The ``objects`` stage's offline paths on synthetic videos: source annotations kept, and
motion segmentation of dynamic masks measured against the true objects."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from dynamicverse import open_dataset
from dynamicverse.builders.synthetic import SyntheticBuilder
from dynamicverse.errors import ConfigError
from dynamicverse.objects.evaluate import instance_match
from dynamicverse.objects.stage import MotionConfig, ObjectsConfig, ObjectsStage
from dynamicverse.pipeline.cache import stage_keys
from dynamicverse.pipeline.parts import SceneJob, part_dir, run_scene
from dynamicverse.pipeline.artefacts import SOURCE, SceneView
from dynamicverse.pipeline.graph import validate_graph
from dynamicverse.pipeline.stages import AssembleStage, CurateStage, ReconstructStage


def _video(tmp_path, seeds: int, **size):
    """The synthetic builder's videos (RGB, instance masks, categories) and their full truth."""
    builder = SyntheticBuilder(tmp_path, scenes=seeds, as_video=True, **size)
    return builder, builder.scene_ids()


def _without_masks(scene):
    """The scene as a video source without annotations (no instance masks, no objects)."""
    return dataclasses.replace(scene, load_instance_mask=None, objects=[])


def _truth(builder, scene_id: str) -> tuple[np.ndarray, np.ndarray]:
    gt = builder.ground_truth(scene_id)
    T = gt.num_frames
    return np.stack([gt.load_instance_mask(t) for t in range(T)]), np.stack([gt.load_dynamic_mask(t) for t in range(T)])


def test_source_annotations_are_kept(tmp_path):
    builder, ids = _video(tmp_path, 1, num_frames=8, height=48, width=64)
    scene = builder.load_scene(ids[0])
    out = ObjectsStage().run(SceneView(scene, CurateStage().run(SceneView(scene, {}))))
    assert "instance_mask" not in out  # the writer and later stages read the source's masks
    assert out["objects"] == [{"id": o.id, "category": o.category, "dynamic": o.dynamic} for o in scene.objects]
    assert out["objects_sources"] == {name: "ground_truth:synthetic" for name in ("instance_mask", "objects.categories", "objects.dynamic")}
    assert out["keyframes"].dtype == np.int64 and len(out["keyframes"]) == 1  # ceil(0.1 * 8)
    # ids in the masks that the source does not list are kept, honestly as "unknown"
    unlisted = ObjectsStage().run(SceneView(dataclasses.replace(scene, objects=scene.objects[:1]), CurateStage().run(SceneView(scene, {}))))
    assert [o["category"] for o in unlisted["objects"]][1:] == ["unknown"] * (len(scene.objects) - 1)
    assert unlisted["objects"][1]["dynamic"] is None


def test_motion_segmentation_of_true_dynamic_masks(tmp_path):
    """Perfect dynamic masks isolate what the region tracking itself does (``offline =
    "regions"``): every object keeps one id, and objects that touch in the image (seeds 1-6,
    from the first frame on) merge."""
    T = 12
    builder, ids = _video(tmp_path, 8, num_frames=T, height=64, width=96)
    scores = {}
    for scene_id in ids:
        truth, dynamic = _truth(builder, scene_id)
        scene = _without_masks(builder.load_scene(scene_id))
        out = ObjectsStage(ObjectsConfig(offline="regions")).run(SceneView(scene, {**CurateStage().run(SceneView(scene, {})), "dynamic_mask": dynamic}))
        mask, objects = out["instance_mask"], out["objects"]
        assert mask.dtype == np.uint16 and mask.shape == truth.shape
        assert [o["id"] for o in objects] == list(range(1, int(mask.max()) + 1))
        assert {o["category"] for o in objects} == {"unknown"} and all(o["dynamic"] is True for o in objects)
        assert out["objects_sources"]["instance_mask"] == "motion_segmentation:v1:dynamic_mask=artefact,flow=dis"
        assert np.array_equal(mask > 0, dynamic)  # every moving pixel is in an object
        scores[scene_id] = instance_match(mask, truth)
    # measured: mean best IoU 0.667, id stability 1.0; seeds 0 and 7 have 3 separate objects
    assert all(s["mean_id_stability"] == 1.0 for s in scores.values())
    assert np.mean([s["mean_best_iou"] for s in scores.values()]) > 0.62
    for seed in (0, 7):
        assert scores[ids[seed]]["num_predicted"] == 3 and scores[ids[seed]]["mean_best_iou"] == 1.0


def test_motion_segmentation_of_epipolar_masks(tmp_path):
    """Without any masks the ``regions`` method computes the epipolar masks from flow itself
    (as the reconstruct stage does) and tracks their regions; the default ``motion`` method
    groups the flow's residual against the rigid background on the same scenes."""
    T = 16
    builder, ids = _video(tmp_path, 8, num_frames=T, height=128, width=224)
    scores, grouped = [], []
    for seed in (1, 7):  # rotating and static camera
        truth, _ = _truth(builder, ids[seed])
        scene = _without_masks(builder.load_scene(ids[seed]))
        view = SceneView(scene, CurateStage().run(SceneView(scene, {})))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the masking reports its homography fallback
            out = ObjectsStage(ObjectsConfig(offline="regions")).run(view)
        assert out["objects_sources"]["instance_mask"].startswith("motion_segmentation:v1:dynamic_mask=epipolar")
        scores.append(instance_match(out["instance_mask"], truth))
        out = ObjectsStage().run(view)
        assert out["objects_sources"]["instance_mask"] == "motion_segmentation:v2:residual=homography,refine=colour,flow=dis"
        assert all(0.5 <= o["confidence"] <= 1 for o in out["objects"])
        grouped.append(instance_match(out["instance_mask"], truth))
    # measured: best IoU 0.54 / 0.74 per scene (mean 0.64), id stability 0.85 / 1.0
    print([round(s["mean_best_iou"], 3) for s in scores], [round(s["mean_id_stability"], 3) for s in scores])
    assert np.mean([s["mean_best_iou"] for s in scores]) > 0.5
    assert np.mean([s["mean_id_stability"] for s in scores]) > 0.8
    assert all(s["num_predicted"] <= 4 for s in scores)  # noise regions are dropped
    # measured (motion grouping, refined): best IoU 0.56 / 0.65 (0.50 / 0.59 unrefined), id
    # stability 0.69 / 0.75: these blobs move under a pixel a frame at 224 px wide and touch
    # each other
    print([round(s["mean_best_iou"], 3) for s in grouped], [round(s["mean_id_stability"], 3) for s in grouped])
    assert np.mean([s["mean_best_iou"] for s in grouped]) > 0.45
    assert all(1 <= s["num_predicted"] <= 3 for s in grouped)


def test_annotations_can_be_ignored(tmp_path):
    builder, ids = _video(tmp_path, 1, num_frames=8, height=48, width=64)
    scene = builder.load_scene(ids[0])
    truth, dynamic = _truth(builder, ids[0])
    out = ObjectsStage(ObjectsConfig(use_source=False, offline="regions", min_region_px=16)).run(SceneView(scene, {**CurateStage().run(SceneView(scene, {})), "dynamic_mask": dynamic}))
    assert "instance_mask" in out and {o["category"] for o in out["objects"]} == {"unknown"}
    assert instance_match(out["instance_mask"], truth)["mean_id_stability"] == 1.0


def test_config_checks_and_graph(tmp_path):
    for bad in ({"backend": "sam"}, {"offline": "blobs"}, {"keyframe_ratio": 0}, {"min_overlap": 1.5}, {"min_region_px": 0}, {"max_missing": -1}):
        with pytest.raises(ValueError):
            ObjectsConfig(**bad)
    for bad in ({"coherence": 0}, {"min_confidence": 1.5}, {"min_part_px": 0}, {"max_gap": 0}, {"work_side": 8}):
        with pytest.raises(ValueError, match="motion."):
            MotionConfig(**bad)
    with pytest.raises(ConfigError, match="objects.vlm"):
        ObjectsStage(ObjectsConfig(backend="model", segmenter="sa2va:/models/sa2va"))
    with pytest.raises(ConfigError, match="objects.segmenter"):
        ObjectsStage(ObjectsConfig(backend="model", vlm="openai:http://127.0.0.1:1/v1:m"))
    assert ObjectsStage().num_gpus == 0
    assert ObjectsStage(ObjectsConfig(backend="model", vlm="transformers:/m", segmenter="sa2va:/s", device="cuda")).num_gpus == 1
    stages = [CurateStage(), ObjectsStage(), ReconstructStage()]
    upstream = tuple(dict.fromkeys([SOURCE, *(name for s in stages for name in s.outputs)]))
    validate_graph([*stages, AssembleStage(inputs=upstream)])


def test_the_stage_runs_in_the_runner_through_the_cache(tmp_path):
    """Curate -> reconstruct (ground truth kept) -> objects (motion segmentation of the source's
    dynamic masks) -> write: the artefacts survive the per-scene cache and land in the scene."""
    builder = SyntheticBuilder(tmp_path, scenes=1, num_frames=8, height=48, width=64)
    stages = [CurateStage(), ObjectsStage(ObjectsConfig(use_source=False, min_region_px=16)), ReconstructStage()]
    stages.append(AssembleStage(inputs=tuple(dict.fromkeys([SOURCE, *(name for s in stages for name in s.outputs)]))))
    job = SceneJob(builder, "synthetic-0000", stages, stage_keys(stages, "source"), str(tmp_path / "out"))
    first, second = run_scene(job), run_scene(job)
    assert first.failure is None and "objects" in first.ran and "objects" in second.cached
    scene = open_dataset(part_dir(str(tmp_path / "out"), "synthetic-0000")).scene("synthetic-0000")
    truth, _ = _truth(builder, "synthetic-0000")
    assert {o.category for o in scene.info.objects} == {"unknown"} and all(o.dynamic for o in scene.info.objects)
    sources = scene.info.provenance.modality_sources
    assert sources["instance_mask"] == "motion_segmentation:v1:dynamic_mask=source:synthetic,flow=dis"
    written = np.stack([frame.instance_mask for frame in scene])
    assert instance_match(written, truth)["mean_id_stability"] == 1.0
