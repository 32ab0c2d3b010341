"""The ``filter`` pipeline stage on synthetic scenes (after ``curate`` and ``reconstruct``), its
quality model and threshold, and the VLM judgement against a local chat-completions server."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from dynamicverse.errors import ConfigError
from dynamicverse.filtering import FEATURE_NAMES, FilterConfig, FilterStage, PrefilterConfig, PrefilterStage
from dynamicverse.filtering.judge import check_judgement, judge_video
from dynamicverse.models.chat import OpenAIChat, ReplyParseError
from dynamicverse.objects.stage import ObjectsStage
from dynamicverse.pipeline.artefacts import SOURCE, SceneView
from dynamicverse.pipeline.config import PipelineConfig
from dynamicverse.pipeline.graph import validate_graph
from dynamicverse.pipeline.stages import AssembleStage, CurateStage, ReconstructStage
from tests.chat_server import chat_server


@pytest.fixture(scope="module")
def scene_and_artefacts(tmp_path_factory):
    """A synthetic scene (8 frames, 64 x 96, ground-truth geometry) and its curate + reconstruct artefacts."""
    from dynamicverse.builders.synthetic import SyntheticBuilder

    builder = SyntheticBuilder(tmp_path_factory.mktemp("src"), scenes=1, num_frames=8, height=64, width=96)
    scene = builder.load_scene(builder.scene_ids()[0])
    artefacts = CurateStage().run(SceneView(scene, {}))
    artefacts.update(ReconstructStage().run(SceneView(scene, artefacts)))
    return scene, artefacts


def constant_model(tmp_path, score: float, names=FEATURE_NAMES) -> str:
    """A model file whose every prediction is ``score`` (trained on identical labels)."""
    from dynamicverse.filtering.model import train_quality_model

    pytest.importorskip("sklearn")
    rng = np.random.default_rng(0)
    features = {f"v{i}": {n: float(rng.random()) for n in names} for i in range(10)}
    path = str(tmp_path / "model.json")
    train_quality_model(dict.fromkeys(features, score), features, n_estimators=5).save(path)
    return path


def test_offline_default_gives_features_only_and_keeps_the_scene(scene_and_artefacts):
    scene, artefacts = scene_and_artefacts
    out = FilterStage().run(SceneView(scene, artefacts))
    assert set(out) == set(FilterStage.outputs) - {"excluded"}  # a kept scene is not excluded
    quality = out["quality"]
    assert set(quality) == {"score", "features"} and quality["score"] is None
    assert all(0 <= v <= 1 for v in quality["features"].values())
    # exact ground truth: a smooth camera with a fixed focal length, sharp renders, a room 2+ m away
    f = quality["features"]
    assert f["focal_stability"] == 1.0 and f["motion_smoothness"] > 0.95 and f["blur"] < 0.2 and f["proximal_depth"] == 0.0
    assert out["quality_verdict"] == {"keep": True, "reasons": []}
    sources = out["quality_sources"]
    # the small render has too few long straight edges to measure lens distortion: said, not guessed
    assert set(f) == set(FEATURE_NAMES) - {"distortion"}
    assert sources["quality.features.distortion"] == "unavailable: too few straight edges to measure lens distortion"
    assert sources["quality.features"] == "dynamicverse.filtering.features:v1"
    assert sources["quality.features.focal_stability"] == "per_frame_K"  # the source's K is ground truth
    assert "quality.score" not in sources


def test_a_model_scores_the_scene_and_the_threshold_marks_it(scene_and_artefacts, tmp_path):
    scene, artefacts = scene_and_artefacts
    path = constant_model(tmp_path, 1.0)
    out = FilterStage(FilterConfig(model=path, threshold=2.5)).run(SceneView(scene, artefacts))
    assert out["quality"]["score"] == pytest.approx(1.0)
    assert out["quality_verdict"]["keep"] is False
    assert out["quality_verdict"]["reasons"] == ["quality score 1.00 is below the threshold 2.5"]
    assert out["quality_sources"]["quality.score"].startswith("random_forest:")
    assert FilterStage(FilterConfig(model=path, threshold=0.5)).run(SceneView(scene, artefacts))["quality_verdict"]["keep"] is True


def test_a_model_on_other_features_than_configured_is_refused(scene_and_artefacts, tmp_path):
    scene, artefacts = scene_and_artefacts
    path = constant_model(tmp_path, 3.0, names=("blur", "motion_smoothness"))
    with pytest.raises(ConfigError, match=r"trained on the features \['blur', 'motion_smoothness'\]"):
        FilterStage(FilterConfig(model=path)).run(SceneView(scene, artefacts))
    out = FilterStage(FilterConfig(model=path, scores=("motion_smoothness", "blur"))).run(SceneView(scene, artefacts))
    assert set(out["quality"]["features"]) == {"blur", "motion_smoothness"} and out["quality"]["score"] == pytest.approx(3.0)


def test_config_checks_its_values():
    with pytest.raises(ValueError, match="unknown features \\['sharpness'\\]"):
        FilterConfig(scores=("blur", "sharpness"))
    with pytest.raises(ValueError, match="threshold must be a score in \\[0, 5\\]"):
        FilterConfig(threshold=7)
    with pytest.raises(ValueError, match="judge_frames must be >= 1"):
        PrefilterConfig(judge_frames=0)
    with pytest.raises(ValueError, match=r"rules: \['proximal_depth'\] are not frame-only features"):
        PrefilterConfig(rules={"proximal_depth": 0.5})
    with pytest.raises(ValueError, match=r"rules: \['motion_smoothness'\] are not frame-only features whose 1 is the bad end"):
        PrefilterConfig(rules={"motion_smoothness": 0.5})  # measured before the reconstruction, but 1 is smooth
    with pytest.raises(ValueError, match="rules.blur must be a feature value in \\[0, 1\\]"):
        PrefilterConfig(rules={"blur": 2})
    with pytest.raises(ConfigError, match=r"filter.judge: unknown key \(filter.judge moved to prefilter.judge\)"):
        PipelineConfig.from_dict({"filter": {"judge": "openai:http://127.0.0.1:1/v1:m"}})


def test_the_stage_fits_the_graph_and_the_writer_stores_its_quality(scene_and_artefacts, tmp_path):
    scene, artefacts = scene_and_artefacts
    stages = [CurateStage(), PrefilterStage(), ObjectsStage(), ReconstructStage(), FilterStage()]
    upstream = tuple(dict.fromkeys([SOURCE, *(name for s in stages for name in s.outputs)]))
    validate_graph([*stages, AssembleStage(inputs=upstream)])
    out = FilterStage().run(SceneView(scene, artefacts))
    info = AssembleStage().run(SceneView(scene, {**artefacts, **out}))["scene"].info
    assert info.quality.score is None and info.quality.features == out["quality"]["features"]
    assert info.provenance.modality_sources["quality.features.blur"] == out["quality_sources"]["quality.features.blur"]


def test_the_stage_pickles_without_its_loaded_model(scene_and_artefacts, tmp_path):
    stage = FilterStage(FilterConfig(model=constant_model(tmp_path, 2.0)))
    assert stage.quality_model() is not None
    copy = pickle.loads(pickle.dumps(stage))
    assert copy._model is None and copy.config == stage.config and copy.quality_model().features == list(FEATURE_NAMES)


# -- the VLM judgement --------------------------------------------------------------------


def test_check_judgement_accepts_booleans_and_explains_what_is_wrong():
    assert check_judgement({"suitable": True, "reason": " real  footage "}) == {"suitable": True, "reason": "real footage"}
    assert check_judgement({"suitable": "false", "reason": "a slideshow"})["suitable"] is False
    with pytest.raises(TypeError, match="'suitable' must be true or false"):
        check_judgement({"suitable": "maybe", "reason": ""})
    with pytest.raises(ValueError, match='expected a JSON object {"suitable"'):
        check_judgement([True])


def test_judge_video_sends_the_frames_and_prompt_and_retries_a_bad_reply():
    frames = [np.full((24, 32, 3), 40 * i, np.uint8) for i in range(3)]
    with chat_server() as server:
        server.reply("It looks fine to me.", 'Sure: {"suitable": false, "reason": "a screen recording"}')
        judgement = judge_video(OpenAIChat(server.url, "qwen2.5-vl"), frames, [0, 4, 9], 10)
    assert (judgement.suitable, judgement.reason) == (False, "a screen recording")
    assert judgement.producer == "openai:qwen2.5-vl:prompt=filter_judgement.v1"
    first, second = server.requests
    parts = first["body"]["messages"][0]["content"]
    assert [p["type"] for p in parts] == ["image_url"] * 3 + ["text"]
    assert "3 frames of one video" in parts[-1]["text"] and "frames 1, 5, 10 of 10" in parts[-1]["text"]
    assert '{"suitable": true or false' in parts[-1]["text"]
    assert second["body"]["messages"][1] == {"role": "assistant", "content": "It looks fine to me."}  # re-asked with the error


def test_judge_video_gives_up_after_the_retries():
    with chat_server() as server:
        server.reply("no", "still no")
        with pytest.raises(ReplyParseError, match="no usable JSON in 2 replies"):
            judge_video(OpenAIChat(server.url, "m"), [np.zeros((8, 8, 3), np.uint8)], [0], 1, retries=1)


def test_the_prefilter_drops_a_scene_the_vlm_judges_unsuitable(scene_and_artefacts):
    scene, artefacts = scene_and_artefacts
    with chat_server() as server:
        server.reply('{"suitable": false, "reason": "nothing real: a rendered cartoon"}', '{"suitable": true, "reason": "a room"}')
        config = PrefilterConfig(judge=f"openai:{server.url}:qwen2.5-vl", judge_frames=2)
        dropped = PrefilterStage(config).run(SceneView(scene, artefacts))
        kept = PrefilterStage(config).run(SceneView(scene, artefacts))
    assert dropped["prefilter"]["verdict"] == {"keep": False, "reasons": ["the VLM judged the video unsuitable: nothing real: a rendered cartoon"]}
    assert dropped["excluded"] == dropped["prefilter"]["verdict"]["reasons"]  # left out of the dataset by the runner
    assert kept["prefilter"]["verdict"] == {"keep": True, "reasons": []} and "excluded" not in kept
    assert dropped["prefilter_sources"]["quality.judgement"] == "openai:qwen2.5-vl:prompt=filter_judgement.v1"
    parts = server.requests[0]["body"]["messages"][0]["content"]
    assert [p["type"] for p in parts] == ["image_url", "image_url", "text"] and "frames 1, 8 of 8" in parts[-1]["text"]


def test_the_runner_leaves_an_unsuitable_scene_out_and_records_why(tmp_path):
    from dynamicverse import open_dataset
    from dynamicverse.io.records import read_exclusions
    from dynamicverse.pipeline.building import build

    options = {"scenes": 2, "num_frames": 6, "height": 48, "width": 64}
    (tmp_path / "src").mkdir()
    with chat_server() as server:  # scenes are built in id order in this process
        server.reply('{"suitable": false, "reason": "a screen recording"}', '{"suitable": true, "reason": "a room"}')
        config = {"prefilter": {"judge": f"openai:{server.url}:qwen2.5-vl", "judge_frames": 2}}
        report = build("synthetic", tmp_path / "src", tmp_path / "out", config=config, builder_options=options, progress=False)
    assert report.failed == [] and [row["scene"] for row in report.excluded] == ["synthetic-0000"]
    assert open_dataset(tmp_path / "out").scene_ids == ["synthetic-0001"]
    row = read_exclusions(tmp_path / "out")["synthetic-0000"]
    assert row["stage"] == "prefilter" and row["reasons"] == ["the VLM judged the video unsuitable: a screen recording"]
    assert "left out" in report.summary()
    # judged before the reconstruction: the excluded scene cost no moving-object recovery and no bundle adjustment
    assert report.stage_runs["prefilter"] == 2 and report.stage_runs["objects"] == report.stage_runs["reconstruct"] == 1


def test_the_prefilter_rule_excludes_a_blurred_video_before_the_reconstruction(tmp_path):
    import cv2

    from dynamicverse.builders import SourceScene, register
    from dynamicverse.builders.synthetic import SyntheticBuilder
    from dynamicverse.io.records import read_exclusions
    from dynamicverse.pipeline.building import build

    @register
    class Blurred(SyntheticBuilder):
        """The synthetic source with scene 0's frames blurred (a Gaussian of sigma 3 px)."""

        name = "blurred_synthetic"

        def load_scene(self, scene_id: str) -> SourceScene:
            scene = super().load_scene(scene_id)
            if scene_id.endswith("0000"):
                sharp = scene.load_rgb
                scene.load_rgb = lambda t: cv2.GaussianBlur(sharp(t), (0, 0), 3)
            return scene

    options = {"scenes": 2, "num_frames": 6, "height": 48, "width": 64}
    (tmp_path / "src").mkdir()
    report = build("blurred_synthetic", tmp_path / "src", tmp_path / "out", builder_options=options, progress=False)
    row = read_exclusions(tmp_path / "out")["synthetic-0000"]
    assert row["stage"] == "prefilter" and row["reasons"][0].startswith("blur 1.00 is above the prefilter's rule 0.95")
    assert report.stage_runs["prefilter"] == 2 and report.stage_runs["objects"] == report.stage_runs["reconstruct"] == 1
    assert report.stage_runs["write"] == 1


def test_the_filter_takes_the_prefilters_features_as_measured(scene_and_artefacts):
    scene, artefacts = scene_and_artefacts
    pre = PrefilterStage().run(SceneView(scene, artefacts))
    # no straight edges: no distortion; the camera's motion from the frames' homography chain
    assert set(pre["prefilter"]["features"]) == {"blur", "motion_smoothness"} and pre["prefilter"]["verdict"]["keep"]
    assert pre["prefilter_sources"]["quality.features.motion_smoothness"].startswith("homography_chain_jerk:")
    out = FilterStage().run(SceneView(scene, {**artefacts, **pre}))
    assert out["quality"]["features"]["motion_smoothness"] == pre["prefilter"]["features"]["motion_smoothness"]
    assert out["quality_sources"]["quality.features.motion_smoothness"].startswith("homography_chain_jerk:")
    marked = {**pre, "prefilter": {**pre["prefilter"], "features": {"blur": 0.123}}}  # a value the filter would not compute
    out = FilterStage().run(SceneView(scene, {**artefacts, **marked}))
    assert out["quality"]["features"]["blur"] == 0.123 and "motion_smoothness" in out["quality"]["features"]
    assert out["quality_sources"]["quality.features.blur"] == pre["prefilter_sources"]["quality.features.blur"]
    assert out["quality_sources"]["quality.features.motion_smoothness"] == "cam2world_jerk"  # not measured before: from the cameras
