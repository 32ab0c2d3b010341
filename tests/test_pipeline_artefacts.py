"""The stage contract (dynamicverse.pipeline.artefacts): what a SceneView reads from the
artefacts and what from the source, how often it decodes a source frame (in one view, and in
the one view the runner passes to every stage of a scene), and the reconstruct stage's
geometry_metric artefact."""

from __future__ import annotations

import collections
import dataclasses
import warnings

import numpy as np
import pytest

from dynamicverse.builders import SourceScene
from dynamicverse.builders.base import SourceObject
from dynamicverse.builders.synthetic import SyntheticBuilder
from dynamicverse.errors import SchemaError
from dynamicverse.pipeline.artefacts import PER_FRAME, SceneView, Stage, StageObject
from dynamicverse.pipeline.cache import stage_keys
from dynamicverse.pipeline.graph import default_graph
from dynamicverse.pipeline.parts import SceneJob, run_scene
from dynamicverse.pipeline.stages import CurateStage, ReconstructStage
from dynamicverse.synthetic import build_world

T, H, W = 4, 6, 8


def counted_scene(**overrides) -> tuple[SourceScene, collections.Counter]:
    """A source scene whose loaders count their calls; frame ``i`` holds the value ``i``."""
    calls = collections.Counter()

    def loader(name, dtype, shape=(H, W)):
        def load(i):
            calls[name] += 1
            return np.full(shape, i, dtype)

        return load

    fields = dict(
        id="counted", source="test", num_frames=T, height=H, width=W, fps=10.0,
        load_rgb=loader("rgb", np.uint8, (H, W, 3)), load_depth=loader("depth", np.float32),
        load_instance_mask=loader("instance_mask", np.uint16), objects=[SourceObject(2, "dog", True)],
    )
    return SourceScene(**{**fields, **overrides}), calls


def test_the_view_reads_a_stage_artefact_else_the_source_at_the_source_frame():
    scene, calls = counted_scene()
    artefacts = {"frame_indices": np.array([1, 3]), "depth": np.zeros((2, H, W), np.float32)}
    view = SceneView(scene, artefacts)
    assert view.num_frames == 2 and view.has("depth") and view.produced("depth") and not view.produced("instance_mask")
    assert view.depth(1).max() == 0 and calls["depth"] == 0  # the artefact
    assert view.instance_mask(1).max() == 3 and view.rgb(0).max() == 1  # the source's, at source frames 3 and 1
    assert not view.has("dynamic_mask") and view.reader("dynamic_mask") is None
    with pytest.raises(SchemaError, match="no dynamic_mask"):
        view.dynamic_mask(0)
    with pytest.raises(KeyError):
        view.has("flow")


def test_a_source_frame_is_decoded_once_per_view_unless_read_in_one_pass():
    scene, calls = counted_scene()
    view = SceneView(scene, {"frame_indices": np.arange(T)})
    for _ in range(3):
        view.instance_mask(2)
        view.rgb(2)
    assert view.rgb_stack().shape == (T, H, W, 3) and view.rgb_stack() is view.rgb_stack()
    assert calls["instance_mask"] == 1 and calls["rgb"] == T  # frame 2 once, the others once for the stack
    read = view.reader("depth", keep=False)
    read(0), read(0)
    assert calls["depth"] == 2
    view.forget(2)
    view.instance_mask(2)
    assert calls["instance_mask"] == 2


def test_a_stage_artefact_releases_what_the_view_held_of_the_source():
    scene, calls = counted_scene()
    artefacts = {"frame_indices": np.arange(T)}
    view = SceneView(scene, artefacts)
    held = view.stack("depth")
    assert view.stack("depth") is held and calls["depth"] == T
    artefacts["depth"] = np.zeros((T, H, W), np.float32)  # what the runner does after a stage made depth
    view.release("depth")
    assert view.depth(1).max() == 0 and view.stack("depth") is artefacts["depth"]
    del artefacts["depth"]
    assert view.depth(1).max() == 1 and calls["depth"] == T + 1  # decoded again: the view no longer held it


class _CountingBuilder:
    """A builder whose scenes count each source frame's decodes, by modality and frame."""

    def __init__(self, builder) -> None:
        self.builder, self.calls = builder, collections.Counter()

    def load_scene(self, scene_id: str) -> SourceScene:
        scene = self.builder.load_scene(scene_id)

        def counted(name, load):
            def read(i):
                self.calls[name, int(i)] += 1
                return load(i)

            return read

        loaders = {f"load_{n}": getattr(scene, f"load_{n}") for n in ("rgb", *PER_FRAME)}
        return dataclasses.replace(scene, **{key: counted(key[5:], load) for key, load in loaders.items() if load is not None})


def test_the_default_graph_decodes_each_source_frame_once_per_scene(tmp_path):
    # one view passes through every stage: before it, this scene decoded each RGB frame 3
    # times, each depth 4, each instance mask 3 and each dynamic mask 2
    builder = _CountingBuilder(SyntheticBuilder(tmp_path, scenes=1, num_frames=8, height=48, width=64))
    stages = default_graph()
    outcome = run_scene(SceneJob(builder, "synthetic-0000", stages, stage_keys(stages, "source"), str(tmp_path / "out")))
    assert outcome.failure is None and outcome.ran == [stage.name for stage in stages]
    per_frame = {(name, i): builder.calls[name, i] for name in ("rgb", *PER_FRAME) for i in range(8)}
    assert per_frame == dict.fromkeys(per_frame, 1), per_frame  # every frame of every modality read, once


def test_instance_masks_count_when_every_curated_frame_is_annotated():
    scene, _ = counted_scene(annotated_frames=[0, 2])
    assert SceneView(scene, {"frame_indices": np.array([0, 2])}).has("instance_mask")
    assert not SceneView(scene, {"frame_indices": np.array([0, 1])}).has("instance_mask")


def test_objects_are_the_artefact_else_the_source_and_cameras_likewise():
    scene, _ = counted_scene(K=np.tile(np.eye(3), (T, 1, 1)), cam2world=np.tile(np.eye(4), (T, 1, 1)))
    indices = np.array([0, 2])
    assert SceneView(scene, {"frame_indices": indices}).objects() == [StageObject(2, "dog", True)]
    listed = [{"id": np.int64(5), "category": "unknown", "dynamic": None}]
    (obj,) = SceneView(scene, {"frame_indices": indices, "objects": listed}).objects()
    assert obj == StageObject(5, "unknown") and type(obj.id) is int and obj.as_dict() == {"id": 5, "category": "unknown", "dynamic": None}
    K, cam2world = SceneView(scene, {"frame_indices": indices, "K": np.zeros((2, 3, 3))}).cameras()
    assert K.max() == 0 and cam2world.shape == (2, 4, 4)
    bare, _ = counted_scene()
    with pytest.raises(SchemaError, match="no cameras"):
        SceneView(bare, {"frame_indices": indices}).cameras()


def test_geometry_is_metric_unless_the_reconstruction_had_no_depth_prior():
    world = build_world(0, 6, 48, 64, 1)
    frames = [world.render(t) for t in range(6)]
    video = SourceScene(id="video", source="test", num_frames=6, height=48, width=64, fps=30.0, load_rgb=lambda t: frames[t]["rgb"])
    artefacts = CurateStage().run(SceneView(video, {}))
    assert SceneView(video, artefacts).geometry_metric  # nothing said otherwise
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = ReconstructStage().run(SceneView(video, artefacts))  # the constant depth model: no scale
    assert out["geometry_sources"]["depth"].startswith("dynamic_ba:depth_prior=constant")
    assert not SceneView(video, {**artefacts, **out}).geometry_metric
    truth = SourceScene(**{**video.__dict__, "K": np.tile(world.K, (6, 1, 1)), "cam2world": world.cam2world, "load_depth": lambda t: frames[t]["depth"]})
    kept = ReconstructStage().run(SceneView(truth, artefacts))
    assert set(kept) == {"geometry_sources", "geometry_metric"} and SceneView(truth, {**artefacts, **kept}).geometry_metric


def test_a_stage_subclass_gets_the_shared_constructor():
    class Half(Stage):
        name, inputs, outputs, version = "half", ("source",), ("half",), 1
        config_class = dict

    assert Half().config == {} and Half({"a": 1}).config == {"a": 1} and Half().num_gpus == 0 and Half().cacheable
