"""The filtering stages (paper section 3.2): ``prefilter`` before the reconstruction, ``filter`` after it.

``prefilter`` (:class:`PrefilterStage`, first after ``curate``) judges the curated video
itself, so that an unusable one costs no moving-object recovery and no reconstruction (the
paper applies its VLM judgement "before reconstruction"): the features that need only the
frames (``blur``, ``distortion``, ``motion_smoothness`` from a homography chain), the first two
checked against :attr:`PrefilterConfig.rules`, and the optional VLM judgement. It outputs ``prefilter`` (``{"features": {name: value}, "verdict":
{"keep", "reasons"}}``), ``prefilter_sources`` (provenance) and, when it drops the scene,
``excluded``.

``filter`` (:class:`FilterStage`, after ``reconstruct``) outputs the artefacts

* ``quality``: ``{"score": float in [0, 5] or None, "features": {name: float in [0, 1]}}``
  (the scene's :class:`~dynamicverse.schemas.Quality`); the score is None without a model;
* ``quality_verdict``: ``{"keep": bool, "reasons": [str, ...]}``: ``keep`` is False when the
  score is below ``threshold`` or the VLM judged the video unsuitable, with why;
* ``quality_sources``: provenance, ``quality.features`` (definitions' version),
  ``quality.features.<name>`` (how each was computed), ``quality.score`` (the model) and
  ``quality.judgement`` (the VLM and prompt version).

No quality model ships with the package (no labels of honest provenance exist for one, see
:mod:`dynamicverse.filtering.model`), so the offline ``filter`` scores nothing and keeps every
scene, and the offline ``prefilter`` applies only its documented rule: a video whose frames are
blurred past ``blur`` 0.95 (a Laplacian variance below ~12 grey levels squared: every frame of
the six DAVIS-2016 samples blurred by a Gaussian of sigma 2 px or more; their sharp frames
score 0.0-0.49, motion-blurred motocross-jump the 0.49) is excluded. ``distortion`` has no
default rule: the plumb-line estimate measures a Tears of Steel clip, a rectilinear film, at
0.93; nor ``motion_smoothness`` (its value 1 is the good end; the six DAVIS-2016 samples score
in docs/filtering.md). ``filter`` runs after ``reconstruct``: it reads the cameras, depth and
dynamic masks, and takes the prefilter's features as computed (so the pipeline's
``motion_smoothness`` is the frames' one; ``dynamicverse filter`` on a written dataset measures
it from the cameras).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from dynamicverse.filtering.catalog import quality_sources
from dynamicverse.filtering.features import FEATURE_NAMES, clip_facts, compute_features, load_clip, sample_indices
from dynamicverse.pipeline.artefacts import EXCLUDED, SOURCE, SceneView, Stage

__all__ = ["FRAME_FEATURES", "RULE_FEATURES", "FilterConfig", "FilterStage", "PrefilterConfig", "PrefilterStage"]

#: The quality features computed from the frames alone (no cameras or depth): the prefilter's.
FRAME_FEATURES = ("blur", "distortion", "motion_smoothness")
#: The frame-only features whose value 1 is the bad end, which :attr:`PrefilterConfig.rules` may bound.
RULE_FEATURES = ("blur", "distortion")


@dataclass
class FilterConfig:
    """Video quality filtering: features, the quality model, its threshold and the VLM judgement."""

    model: str | None = None
    """Quality model file (JSON written by ``dynamicverse filter train``); ``None``: features
    only, the score stays None. A model file changed under the same name is not noticed by
    the stage cache: give a new model a new file name."""
    threshold: float = 2.5
    """Scenes scoring below this (0-5) are marked ``keep = False`` in ``quality_verdict``."""
    exclude: bool = True
    """Leave scenes with ``keep = False`` out of the dataset (the runner records them, with the
    reasons, in ``excluded.parquet``); False keeps them, their verdict only in the stage's outputs."""
    scores: tuple[str, ...] = FEATURE_NAMES
    """The features to compute (any of ``dynamicverse.filtering.FEATURE_NAMES``); with a
    model, exactly the model's features."""
    max_frames: int = 32
    """Frames sampled evenly from the curated ones for the image-based features and the
    focal-length re-estimates (the motion smoothness uses every frame's camera)."""

    def __post_init__(self) -> None:
        self.scores = tuple(self.scores)
        unknown = sorted(set(self.scores) - set(FEATURE_NAMES))
        if unknown:
            raise ValueError(f"scores: unknown features {unknown}; expected any of {list(FEATURE_NAMES)}")
        if not np.isfinite(self.threshold) or not 0 <= self.threshold <= 5:
            raise ValueError(f"threshold must be a score in [0, 5], got {self.threshold}")
        if self.max_frames < 1:
            raise ValueError(f"max_frames must be >= 1, got {self.max_frames}")


class FilterStage(Stage):
    """Quality features, score and keep/drop verdict of a scene; see the module docstring."""

    name = "filter"
    inputs = (SOURCE, "frame_indices", "prefilter", "prefilter_sources", "K", "cam2world", "depth", "dynamic_mask", "geometry_sources", "geometry_metric")
    outputs = ("quality", "quality_verdict", "quality_sources", EXCLUDED)
    version = 2
    cacheable = True
    config_class: ClassVar[type] = FilterConfig

    def __init__(self, config: FilterConfig | None = None) -> None:
        super().__init__(config)
        self._model = None

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_model": None}  # workers load their own

    def quality_model(self):
        """The configured :class:`~dynamicverse.filtering.model.QualityModel` (loaded once), or None."""
        if self.config.model is not None and self._model is None:
            from dynamicverse.filtering.model import QualityModel

            self._model = QualityModel.load(self.config.model, expected_features=self.config.scores)
        return self._model

    def run(self, view: SceneView) -> dict:
        cfg = self.config
        model = self.quality_model()
        K, cam2world = view.cameras()
        clip = load_clip(
            view.num_frames,
            view.rgb,
            max_frames=cfg.max_frames,
            cam2world=cam2world,
            K=K,
            load_depth=view.reader("depth"),
            load_dynamic_mask=view.reader("dynamic_mask"),
            K_measured_per_frame=clip_facts(view.artefacts.get("geometry_sources", {}))["K_measured_per_frame"],
            depth_is_metric=view.geometry_metric,
        )
        report = _with_prefilter_features(clip, cfg.scores, view)
        score = None if model is None else float(model.predict([report.values])[0])
        sources = quality_sources(report, None if model is None else model.name)
        reasons = []
        if score is not None and score < cfg.threshold:
            reasons.append(f"quality score {score:.2f} is below the threshold {cfg.threshold:g}")
        out = {
            "quality": {"score": score, "features": report.values},
            "quality_verdict": {"keep": not reasons, "reasons": reasons},
            "quality_sources": sources,
        }
        if reasons and cfg.exclude:
            out[EXCLUDED] = reasons
        return out


@dataclass
class PrefilterConfig:
    """Filtering before the reconstruction: frame-only features against rules, and the VLM judgement."""

    rules: dict = field(default_factory=lambda: {"blur": 0.95})
    """The largest value of each of :data:`RULE_FEATURES` (frame-only features in [0, 1], 1 the
    bad end) a video may have; one past its rule excludes the video before the reconstruction.
    The default is the documented blur rule of the module docstring; ``{}`` keeps every video."""
    max_frames: int = 16
    """Frames sampled evenly from the curated ones for the features."""
    exclude: bool = True
    """Leave scenes the rules or the judge reject out of the dataset (recorded, with the reasons,
    in ``excluded.parquet``); False keeps them, their verdict only in the stage's outputs."""
    judge: str | None = None
    """Chat model spec of the VLM judgement (``"openai:<base url>:<model>"`` or
    ``"transformers:<path>"``, see :func:`~dynamicverse.models.chat.get_chat_model`); ``None``: no judgement."""
    judge_options: dict = field(default_factory=dict)
    """Constructor arguments of the judge's chat model (``timeout``, ``device``, ``dtype`` ...)."""
    judge_frames: int = 4
    """Frames (evenly spaced) shown to the judge."""
    judge_image_side: int = 448
    """Frames are scaled down so that their longest side is at most this many pixels."""
    judge_prompt_version: int | None = None
    """Version of the ``filter_judgement`` prompt; ``None``: the newest."""
    judge_retries: int = 2
    """Re-asks after a reply without a usable answer."""

    def __post_init__(self) -> None:
        self.rules = dict(self.rules)
        unknown = sorted(set(self.rules) - set(RULE_FEATURES))
        if unknown:
            raise ValueError(f"rules: {unknown} are not frame-only features whose 1 is the bad end; expected some of {list(RULE_FEATURES)}")
        for name, limit in self.rules.items():
            if isinstance(limit, bool) or not isinstance(limit, (int, float)) or not 0 <= limit <= 1:
                raise ValueError(f"rules.{name} must be a feature value in [0, 1], got {limit!r}")
        for name in ("max_frames", "judge_frames", "judge_image_side"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.judge_retries < 0:
            raise ValueError(f"judge_retries must be >= 0, got {self.judge_retries}")


class PrefilterStage(Stage):
    """Frame-only quality features, their rules and the VLM judgement, before any
    reconstruction; see the module docstring."""

    name = "prefilter"
    inputs = (SOURCE, "frame_indices")
    outputs = ("prefilter", "prefilter_sources", EXCLUDED)
    version = 2  # 2: motion_smoothness from the frames
    cacheable = True
    config_class: ClassVar[type] = PrefilterConfig

    def __init__(self, config: PrefilterConfig | None = None) -> None:
        super().__init__(config)
        self._judge = None

    @property
    def num_gpus(self) -> float:
        return 1 if str(self.config.judge_options.get("device", "")).startswith("cuda") else 0

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_judge": None}  # workers build their own

    def judge(self):
        """The judge's :class:`~dynamicverse.models.chat.ChatModel` (built once), or None."""
        if self.config.judge is not None and self._judge is None:
            from dynamicverse.models.chat import get_chat_model

            self._judge = get_chat_model(self.config.judge, **self.config.judge_options)
        return self._judge

    def run(self, view: SceneView) -> dict:
        cfg = self.config
        report = compute_features(load_clip(view.num_frames, view.rgb, max_frames=cfg.max_frames), FRAME_FEATURES)
        reasons = [f"{name} {report.values[name]:.2f} is above the prefilter's rule {limit:g}"
                   for name, limit in cfg.rules.items() if name in report.values and report.values[name] > limit]
        sources = quality_sources(report, None)
        if cfg.judge is not None:
            judgement = self._judgement(view)
            sources["quality.judgement"] = judgement.producer
            if not judgement.suitable:
                reasons.append(f"the VLM judged the video unsuitable: {judgement.reason}")
        out = {"prefilter": {"features": report.values, "verdict": {"keep": not reasons, "reasons": reasons}}, "prefilter_sources": sources}
        if reasons and cfg.exclude:
            out[EXCLUDED] = reasons
        return out

    def _judgement(self, view: SceneView):
        from dynamicverse.captions.model import resize_longest_side
        from dynamicverse.filtering.judge import judge_video

        cfg = self.config
        shown = sample_indices(view.num_frames, cfg.judge_frames)
        frames = [resize_longest_side(view.rgb(int(t)), cfg.judge_image_side) for t in shown]
        return judge_video(self.judge(), frames, shown, view.num_frames, retries=cfg.judge_retries, prompt_version=cfg.judge_prompt_version)


def _with_prefilter_features(clip, names, view: SceneView):
    """The :class:`~dynamicverse.filtering.features.FeatureReport` of ``names``, taking the
    features the ``prefilter`` stage measured as they are and computing only the rest."""
    measured = (view.artefacts.get("prefilter") or {}).get("features", {})
    methods = {k.removeprefix("quality.features."): v for k, v in (view.artefacts.get("prefilter_sources") or {}).items()
               if k.startswith("quality.features.")}
    report = compute_features(clip, [n for n in names if n not in measured])
    for name in names:
        if name in measured:
            report.values[name] = measured[name]
            report.missing.pop(name, None)
            if name in methods:
                report.methods[name] = methods[name]
    report.values = {n: report.values[n] for n in names if n in report.values}
    return report
