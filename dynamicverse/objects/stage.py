"""The ``objects`` pipeline stage: moving-object recovery (paper section 3.3).

Three ways to the scene's moving objects, tried in this order:

1. **source annotations** (``use_source``, the default): a source with instance masks for
   every curated frame keeps them and its objects' categories (``ground_truth:<source>``);
2. **offline motion segmentation** (``backend = "offline"``, the default), category
   ``"unknown"`` (the motion says that something moves, not what it is), ``dynamic`` True:

   - ``offline = "motion"`` (the default): the flow's residual against the rigid background,
     grouped into objects by coherence over space and time and kept when confident
     (:func:`~dynamicverse.objects.motion.motion_objects`, settings in :class:`MotionConfig`);
     a source's own dynamic masks (annotations) are trusted instead and tracked as regions;
   - ``offline = "regions"`` (version 1): the dynamic masks (the source's, or epipolar masks
     computed here from flow) split into connected regions tracked through time by flow
     (:func:`~dynamicverse.objects.regions.track_regions`). On real video the epipolar masks
     fragment, and so do the objects (docs/annotations.md);
3. **models** (``backend = "model"``): a vision-language model names the moving objects on the
   motion-aware keyframes (:mod:`~dynamicverse.objects.vlm`), a text-prompted video segmenter
   (Sa2VA) masks each name over the whole video, and the masks become instances with stable
   ids (:func:`~dynamicverse.objects.segment.category_instances`).

Outputs: ``objects`` (list of ``{"id", "category", "dynamic"}``, plus ``"confidence"`` in
[0, 1] from the motion grouping), ``instance_mask`` (T, H, W)
uint16 over the curated frames (left out when the source's masks are kept: later stages read
them from the source), ``keyframes`` (K,) int64 curated-frame indices of the motion-aware
keyframes, ``moving_objects`` (the VLM's parsed answer, model backend only) and
``objects_sources`` (producer per field, for provenance).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from dynamicverse.errors import ConfigError
from dynamicverse.objects.motion_config import MotionConfig
from dynamicverse.pipeline.artefacts import SOURCE, SceneView, Stage

__all__ = ["BACKENDS", "OFFLINE_METHODS", "MotionConfig", "ObjectsConfig", "ObjectsStage"]

#: Values of ``ObjectsConfig.backend``.
BACKENDS = ("offline", "model")
#: Values of ``ObjectsConfig.offline``.
OFFLINE_METHODS = ("motion", "regions")
#: Version of the region tracking of dynamic masks recorded in provenance (``offline = "regions"``).
MOTION_SEGMENTATION = "motion_segmentation:v1"
#: Version of the motion grouping recorded in provenance (``offline = "motion"``).
MOTION_GROUPING = "motion_segmentation:v2"


@dataclass
class ObjectsConfig:
    """Moving-object recovery (paper section 3.3); see :mod:`dynamicverse.objects.stage`."""

    backend: str = "offline"
    """``"offline"``: motion segmentation (category ``"unknown"``, see ``offline``);
    ``"model"``: the vision-language model names the movers and the segmenter masks them."""
    offline: str = "motion"
    """Offline method: ``"motion"`` groups the flow's residual against the rigid background
    into objects (``motion``); ``"regions"`` tracks the dynamic masks' connected regions
    (version 1, fragments on real video)."""
    motion: MotionConfig = field(default_factory=MotionConfig)
    """Settings of ``offline = "motion"``."""
    use_source: bool = True
    """Keep the source's instance masks and categories when every curated frame has them; a
    source annotating only some frames keeps its objects and categories (without masks) and
    nothing is recovered from motion."""
    vlm: str | None = None
    """Chat model spec for ``backend = "model"`` (:func:`dynamicverse.models.chat.get_chat_model`),
    e.g. ``"openai:http://127.0.0.1:8000/v1:Qwen/Qwen2.5-VL-7B-Instruct"`` or
    ``"transformers:/models/Qwen2.5-VL-7B-Instruct"``."""
    vlm_options: dict = field(default_factory=dict)
    """Keyword arguments of the chat model's constructor (e.g. ``timeout``, ``dtype``)."""
    vlm_retries: int = 2
    """Re-asks when the VLM's reply holds no usable JSON list."""
    prompt_version: int = 1
    """Version of the prompt ``dynamicverse/prompts/moving_objects.v<N>.txt``."""
    segmenter: str | None = None
    """Segmenter spec for ``backend = "model"`` (:func:`dynamicverse.objects.segment.get_segmenter`),
    e.g. ``"sa2va:/models/Sa2VA-4B"``."""
    segmenter_options: dict = field(default_factory=dict)
    """Keyword arguments of the segmenter's constructor (e.g. ``dtype``, ``chunk_frames``)."""
    device: str = "cpu"
    """Torch device of local models (``"cuda"`` makes the stage ask for a GPU with ``backend = "model"``)."""
    keyframe_ratio: float = 0.1
    """Fraction of the curated frames chosen as keyframes, in (0, 1] (at least one)."""
    keyframe_min_gap: int = 5
    """Smallest distance between two keyframes, frames."""
    max_keyframes: int = 8
    """At most this many keyframes (the images one VLM request carries)."""
    min_region_px: int = 64
    """Region tracking (``offline = "regions"``, a source's dynamic masks, the model backend's
    masks): connected mask regions smaller than this are ignored, pixels."""
    min_track_frames: int = 3
    """Objects seen in fewer curated frames are dropped (short-lived noise); every method."""
    min_overlap: float = 0.3
    """Region tracking: a region joins a tracked object when their intersection covers this
    fraction of the smaller of the region and the object's flow-carried mask."""
    max_missing: int = 3
    """Region tracking: frames an object may go unseen (occlusion, missed mask) before its
    track ends."""
    flow_model: str = "dis"
    """Optical flow backend (``dynamicverse.models.FLOW_MODELS``) for keyframes and tracking."""
    flow_model_options: dict = field(default_factory=dict)
    """Keyword arguments of the flow model's constructor."""

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
        if self.offline not in OFFLINE_METHODS:
            raise ValueError(f"offline must be one of {OFFLINE_METHODS}, got {self.offline!r}")
        if not 0 < self.keyframe_ratio <= 1:
            raise ValueError(f"keyframe_ratio must be in (0, 1], got {self.keyframe_ratio}")
        if not 0 < self.min_overlap <= 1:
            raise ValueError(f"min_overlap must be in (0, 1], got {self.min_overlap}")
        for name in ("keyframe_min_gap", "max_keyframes", "min_region_px", "min_track_frames"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("vlm_retries", "max_missing"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


class ObjectsStage(Stage):
    """Moving-object recovery as a pipeline stage (see the module docstring).

    Args:
        config: the stage's settings.
        chat, segmenter: already built models for ``backend = "model"`` (a
            :class:`~dynamicverse.models.chat.ChatModel` and a
            :class:`~dynamicverse.objects.segment.Segmenter`), used instead of building them
            from ``config.vlm`` / ``config.segmenter``.

    Raises:
        ConfigError: ``backend = "model"`` without a chat model or a segmenter.
    """

    name = "objects"
    inputs = (SOURCE, "frame_indices")
    outputs = ("objects", "instance_mask", "keyframes", "moving_objects", "objects_sources")
    version = 4
    cacheable = True
    config_class: ClassVar[type] = ObjectsConfig

    def __init__(self, config: ObjectsConfig | None = None, *, chat=None, segmenter=None) -> None:
        super().__init__(config)
        self.chat, self.segmenter = chat, segmenter
        if self.config.backend == "model":
            for what, given, spec in (("vlm", chat, self.config.vlm), ("segmenter", segmenter, self.config.segmenter)):
                if given is None and not spec:
                    raise ConfigError(f"backend 'model' needs objects.{what} (see ObjectsConfig)", field=f"objects.{what}")

    @property
    def num_gpus(self) -> float:
        return 1 if self.config.backend == "model" and self.config.device.startswith("cuda") else 0

    def run(self, view: SceneView) -> dict:
        from dynamicverse.models import FlowCache, get_flow_model
        from dynamicverse.objects.keyframes import motion_keyframes

        cfg, scene = self.config, view.scene
        frames = view.rgb_stack()
        flow = FlowCache(get_flow_model(cfg.flow_model, **cfg.flow_model_options), frames)
        annotated = cfg.use_source and (view.has("instance_mask") or bool(scene.objects))
        if not annotated and cfg.backend == "offline" and cfg.offline == "motion" and not _trusted_dynamic_mask(view):
            # the grouping asks for every frame's flow to the next: the keyframes' scores come
            # from those flows as they pass, not from a second pass (which the cache cannot hold)
            scored = _ScoredFlow(flow, len(frames))
            out = self._grouped_objects(view, scored)
            return {**out, "keyframes": scored.keyframes(cfg)}
        keyframes = motion_keyframes(flow, len(frames), ratio=cfg.keyframe_ratio, min_gap=cfg.keyframe_min_gap, max_count=cfg.max_keyframes)
        if cfg.use_source and view.has("instance_mask"):
            out = _source_objects(view)
        elif cfg.use_source and scene.objects:
            # annotated on some frames only (SA-V, BURST, DAVIS's sparse samples): the source's
            # objects and categories stand; its sparse masks are not stored (docs/pipeline.md)
            out = {"objects_sources": {"objects.categories": f"ground_truth:{scene.source}"}}
        elif cfg.backend == "offline":
            out = self._motion_objects(view, flow)
        else:
            out = self._model_objects(frames, keyframes, flow)
        return {**out, "keyframes": keyframes}

    def _tracking(self) -> dict:
        cfg = self.config
        return {"min_region_px": cfg.min_region_px, "min_track_frames": cfg.min_track_frames, "min_overlap": cfg.min_overlap, "max_missing": cfg.max_missing}

    def _motion_objects(self, view: SceneView, flow) -> dict:
        """Offline ``regions`` (or the source's own dynamic masks with ``motion``): the dynamic
        masks' regions tracked through time, category unknown."""
        from dynamicverse.objects.regions import track_regions

        masks, origin = _dynamic_masks(view, flow)
        instance = track_regions(masks, flow, **self._tracking())
        objects = [{"id": k, "category": "unknown", "dynamic": True} for k in range(1, int(instance.max()) + 1)]
        producer = f"{MOTION_SEGMENTATION}:dynamic_mask={origin},flow={self.config.flow_model}"
        return {
            "objects": objects,
            "instance_mask": instance,
            "objects_sources": {"instance_mask": producer, "objects.categories": f"{MOTION_SEGMENTATION}:unknown", "objects.dynamic": producer},
        }

    def _grouped_objects(self, view: SceneView, flow) -> dict:
        """``offline = "motion"``: :func:`~dynamicverse.objects.motion.motion_objects`; objects
        under the confidence threshold are left out (their pixels stay in the dynamic mask
        wherever the reconstruction put them there)."""
        from dynamicverse.objects.motion import motion_objects

        cfg = self.config
        shape = view.rgb_stack().shape[:3]
        instance, candidates = motion_objects(flow, shape, cfg.motion, min_track_frames=cfg.min_track_frames, frames=view.rgb_stack())
        n = int(instance.max())
        objects = [{"id": k, "category": "unknown", "dynamic": True, "confidence": round(candidates[k - 1].confidence, 4)} for k in range(1, n + 1)]
        refined = ",refine=colour" if cfg.motion.refine else ""
        producer = f"{MOTION_GROUPING}:residual=homography{refined},flow={cfg.flow_model}"
        return {
            "objects": objects,
            "instance_mask": instance,
            "objects_sources": {"instance_mask": producer, "objects.categories": f"{MOTION_GROUPING}:unknown", "objects.dynamic": producer},
        }

    def _model_objects(self, frames: np.ndarray, keyframes: np.ndarray, flow) -> dict:
        """Model backend: the VLM names the movers on the keyframes, the segmenter masks each."""
        from dynamicverse.models.chat import get_chat_model
        from dynamicverse.objects import vlm
        from dynamicverse.objects.segment import category_instances, get_segmenter

        cfg = self.config
        chat = self.chat if self.chat is not None else get_chat_model(cfg.vlm, **_with_device(cfg.vlm, cfg.vlm_options, cfg.device))
        answer, version = vlm.ask_moving_objects(chat, frames[keyframes], keyframes.tolist(), len(frames), retries=cfg.vlm_retries, prompt_version=cfg.prompt_version)
        segmenter = self.segmenter if self.segmenter is not None else get_segmenter(cfg.segmenter, **{"device": cfg.device, **cfg.segmenter_options})
        category_masks = [(item["name"], segmenter.segment(frames, item["name"])) for item in answer]
        instance, objects = category_instances(category_masks, frames.shape[:3], flow, **self._tracking())
        named = vlm.producer(chat, version)
        return {
            "objects": objects,
            "instance_mask": instance,
            "moving_objects": answer,
            "objects_sources": {"instance_mask": f"{segmenter.name}+tracking:v1", "objects.categories": named, "objects.dynamic": named},
        }


def _trusted_dynamic_mask(view: SceneView) -> bool:
    """Whether the dynamic masks are the source's own (annotations), which the ``motion``
    method tracks as regions instead of grouping the flow."""
    return view.has("dynamic_mask") and not view.produced("dynamic_mask")


class _ScoredFlow:
    """A flow provider passing ``flow(t, t2)`` through and keeping the motion score of each
    frame's keyframe flow (:func:`~dynamicverse.objects.keyframes.motion_scores`) it sees."""

    def __init__(self, flow, num_frames: int) -> None:
        self.flow, self.num_frames, self.scores = flow, int(num_frames), {}

    def __call__(self, t: int, t2: int) -> np.ndarray:
        from dynamicverse.objects.keyframes import flow_score, score_partner

        f = self.flow(t, t2)
        if t2 == score_partner(t, self.num_frames) and t not in self.scores:
            self.scores[t] = flow_score(f)
        return f

    def keyframes(self, cfg: "ObjectsConfig") -> np.ndarray:
        """The motion-aware keyframes from the scores seen (the missing ones computed)."""
        from dynamicverse.objects.keyframes import score_partner, select_keyframes

        T = self.num_frames
        scores = np.zeros(T, dtype=np.float64)
        for t in range(T if T > 1 else 0):
            if t not in self.scores:
                self(t, score_partner(t, T))
            scores[t] = self.scores[t]
        return select_keyframes(scores, cfg.keyframe_ratio, cfg.keyframe_min_gap, cfg.max_keyframes)


def _with_device(spec: str, options: dict, device: str) -> dict:
    """Chat model options with the stage's device for a local (``transformers``) model."""
    return {"device": device, **options} if str(spec).startswith("transformers:") else dict(options)


def _dynamic_masks(view: SceneView, flow) -> tuple[np.ndarray, str]:
    """(T, H, W) bool dynamic masks of the curated frames and where they came from: an earlier
    stage's (``artefact``; in the default graph the stage runs before ``reconstruct``), the
    source's, or epipolar masks computed here from ``flow``."""
    if view.has("dynamic_mask"):
        origin = "artefact" if view.produced("dynamic_mask") else f"source:{view.scene.source}"
        read = view.reader("dynamic_mask", keep=False)
        return np.stack([np.asarray(read(t), dtype=bool) for t in range(view.num_frames)]), origin
    from dynamicverse.reconstruction.masking import epipolar_masks

    return epipolar_masks(flow, view.num_frames), "epipolar"


def _source_objects(view: SceneView) -> dict:
    """The source's objects (instance ids the masks hold but the source does not list get
    category ``"unknown"``); its masks stay where they are (no ``instance_mask`` output).

    The masks read here stay in the view: ``boxes`` and ``write`` read them again (and the
    ``write`` stage holds them all until it streams them in any case)."""
    listed = {obj.id: obj.as_dict() for obj in view.source_objects()}
    present, read = set(), view.reader("instance_mask")
    for t in range(view.num_frames):
        present.update(int(v) for v in np.unique(read(t)) if v != 0)
    for missing in sorted(present - set(listed)):
        listed[missing] = {"id": missing, "category": "unknown", "dynamic": None}
    truth = f"ground_truth:{view.scene.source}"
    return {
        "objects": [listed[k] for k in sorted(listed)],
        "objects_sources": {"instance_mask": truth, "objects.categories": truth, "objects.dynamic": truth},
    }
