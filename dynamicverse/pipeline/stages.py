"""The stages of DynamicGen (paper section 3) and the stage graph that runs them per scene.

A stage reads a :class:`~dynamicverse.builders.base.SourceScene` and the artefacts of earlier
stages, and returns new artefacts (numpy arrays, or small JSON-able dicts). It declares

* ``name``: its config section and cache file prefix;
* ``inputs``: the artefacts it reads, :data:`SOURCE` standing for the source scene itself;
* ``outputs``: the artefacts it may produce;
* ``version``: bumped whenever its behaviour changes (a new version invalidates its cache);
* ``config``: an instance of its config dataclass (``config_class``);
* ``num_gpus``: GPUs one run needs (a Ray task of the scene requests the most of its stages);
* ``cacheable``: whether its outputs are stored in the per-scene cache.

Artefacts share names with the modalities they hold. A stage may leave an output out when
the source already carries that data and the stage keeps it (``reconstruct`` on a scene with
metric ground truth): later stages and the writer then read it from the source, through
:func:`frame_reader` and :func:`cameras`.

The graph (:func:`default_graph`) is ``curate -> reconstruct -> filter -> objects -> boxes ->
captions -> write``: the semantic stages of the paper (quality filtering, moving-object
recovery, 3D boxes, captions; their classes live in :mod:`dynamicverse.filtering`,
:mod:`dynamicverse.objects`, :mod:`dynamicverse.boxes`, :mod:`dynamicverse.captions`) run
between the reconstruction and the writer. A new stage needs a class, a config dataclass, a
section of :class:`~dynamicverse.pipeline.config.PipelineConfig`, and a place in :func:`default_graph`.
The writer takes every artefact named ``*_sources`` (a dict modality -> producer) into the
scene's provenance; the names it turns into scene fields are listed in :class:`Write`.
"""

from __future__ import annotations

import hashlib
import json
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, is_dataclass
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np

from dynamicverse.builders.base import SourceScene
from dynamicverse.errors import BuilderError, SchemaError
from dynamicverse.io.writer import DEFAULT_MAX_SHARD_BYTES
from dynamicverse.pipeline.artefacts import EXCLUDED, SCENE, SOURCE  # noqa: F401  (re-exported until the stages move)
from dynamicverse.reconstruction.config import ReconstructionConfig

@runtime_checkable
class Stage(Protocol):
    """What the runner needs of a stage (see the module docstring)."""

    name: str
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    version: int
    num_gpus: float
    cacheable: bool
    config: Any

    def run(self, scene: SourceScene, artefacts: dict) -> dict:
        """New artefacts of ``scene``, given those of earlier stages (a subset of ``outputs``)."""
        ...


def config_hash(config) -> str:
    """16 hex digits of SHA-256 over a config dataclass's fields (stable across runs and machines)."""
    text = json.dumps(asdict(config) if is_dataclass(config) else config, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def pipeline_hash(stages) -> str:
    """16 hex digits of SHA-256 over every stage's name, version and config hash, in order."""
    text = json.dumps([[s.name, s.version, config_hash(s.config)] for s in stages])
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def validate_graph(stages) -> None:
    """Check a stage list: unique names; each input produced by the source or an earlier stage;
    only the last stage is uncached and it alone produces :data:`SCENE`.

    Raises:
        ValueError: naming the stage and the input that nothing produces.
    """
    if not stages:
        raise ValueError("the stage graph is empty")
    available, names = {SOURCE}, set()
    for i, stage in enumerate(stages):
        if not isinstance(stage, Stage):
            raise ValueError(f"stage {i} ({stage!r}) lacks part of the Stage protocol (name, inputs, outputs, version, num_gpus, cacheable, config, run)")
        if stage.name in names:
            raise ValueError(f"two stages are named {stage.name!r}")
        names.add(stage.name)
        missing = [name for name in stage.inputs if name not in available]
        if missing:
            raise ValueError(f"stage {stage.name!r} reads {missing}, which neither the source nor an earlier stage produces")
        last = i == len(stages) - 1
        if (SCENE in stage.outputs) != last or stage.cacheable == last:
            raise ValueError(f"stage {stage.name!r}: only the last stage produces {SCENE!r}, and it is the only one not cached")
        available.update(stage.outputs)


# -- reading the current data of a scene ------------------------------------------------


def frame_reader(scene: SourceScene, artefacts: dict, name: str) -> Callable[[int], np.ndarray] | None:
    """Curated frame ``t`` -> its ``name`` array (``depth``, ``dynamic_mask``, ``instance_mask``):
    a stage's artefact when one produced it, else the source's at the source frame index;
    ``None`` when neither has it for every curated frame."""
    if name in artefacts:
        return lambda t: artefacts[name][t]
    indices = artefacts["frame_indices"]
    if name == "depth":
        return None if scene.load_depth is None else lambda t: scene.load_depth(int(indices[t]))
    if name == "dynamic_mask":
        return None if scene.load_dynamic_mask is None else lambda t: scene.load_dynamic_mask(int(indices[t]))
    if name == "instance_mask":
        return _source_instance_masks(scene, indices)
    raise KeyError(f"no per-frame data called {name!r}")


def _source_instance_masks(scene: SourceScene, indices: np.ndarray):
    """The source's instance masks at the curated frames, when every one of them is annotated."""
    if scene.load_instance_mask is None:
        return None
    if scene.annotated_frames is not None and not set(indices.tolist()) <= set(scene.annotated_frames):
        return None

    def load(t: int) -> np.ndarray:
        mask = scene.load_instance_mask(int(indices[t]))
        if mask is None:
            raise BuilderError("the source gave no instance mask for a frame it annotates", scene=scene.id, frame=int(indices[t]), field="instance_mask")
        return mask

    return load


def cameras(scene: SourceScene, artefacts: dict) -> tuple[np.ndarray, np.ndarray]:
    """``(K (T, 3, 3), cam2world (T, 4, 4))`` of the curated frames: a stage's, else the source's."""
    indices = artefacts["frame_indices"]
    K = artefacts["K"] if "K" in artefacts else None if scene.K is None else scene.K[indices]
    cam2world = artefacts["cam2world"] if "cam2world" in artefacts else None if scene.cam2world is None else scene.cam2world[indices]
    if K is None or cam2world is None:
        raise SchemaError("no cameras: the source has none and no stage produced them", scene=scene.id, field="K" if K is None else "cam2world")
    return K, cam2world


# -- curate -------------------------------------------------------------------------------


@dataclass
class CurateConfig:
    """Frame selection (paper section 3.1). Long videos are split by the builders' options."""

    fps: float | None = None
    """Target frame rate: every ``round(source fps / fps)``-th frame is kept (at least every
    frame); ``None`` keeps the source's rate."""
    max_frames: int | None = None
    """Keep at most this many frames (the first ones after subsampling); ``None``: all."""

    def __post_init__(self) -> None:
        if self.fps is not None and not (np.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"fps must be positive, got {self.fps}")
        if self.max_frames is not None and self.max_frames < 1:
            raise ValueError(f"max_frames must be >= 1, got {self.max_frames}")


class Curate:
    """Selects the frames the rest of the pipeline sees.

    Outputs ``frame_indices`` (T,) int64 source frame indices, ``timestamps`` (T,) float64
    seconds since the first kept frame, and ``fps`` (0-d float64), the kept frames' rate.
    """

    name = "curate"
    inputs = (SOURCE,)
    outputs = ("frame_indices", "timestamps", "fps")
    version = 1
    num_gpus = 0
    cacheable = True
    config_class: ClassVar[type] = CurateConfig

    def __init__(self, config: CurateConfig | None = None) -> None:
        self.config = config or CurateConfig()

    def run(self, scene: SourceScene, artefacts: dict) -> dict:
        step = 1 if self.config.fps is None else max(1, round(scene.fps / self.config.fps))
        indices = np.arange(0, scene.num_frames, step, dtype=np.int64)[: self.config.max_frames]
        fps = scene.fps / step
        return {"frame_indices": indices, "timestamps": np.arange(len(indices)) / fps, "fps": np.float64(fps)}


# -- reconstruct --------------------------------------------------------------------------


@dataclass
class ReconstructStageConfig(ReconstructionConfig):
    """Dynamic bundle adjustment (paper section 3.4): every field of
    :class:`~dynamicverse.reconstruction.config.ReconstructionConfig` plus the backends."""

    depth_model: str = "constant"
    """Depth prior for videos without source depth (``dynamicverse.models.DEPTH_MODELS``);
    ``"constant"`` has no metric scale and warns. A source's own (non-metric) depth is used
    through the ``"given"`` backend instead."""
    depth_model_options: dict = field(default_factory=dict)
    """Keyword arguments of the depth model's constructor."""
    tracker: str = "lucas_kanade"
    """Point tracker (``dynamicverse.models.TRACKERS``)."""
    tracker_options: dict = field(default_factory=dict)
    """Keyword arguments of the tracker's constructor."""
    flow_model: str = "dis"
    """Optical flow backend (``dynamicverse.models.FLOW_MODELS``)."""
    flow_model_options: dict = field(default_factory=dict)
    """Keyword arguments of the flow model's constructor."""
    device: str = "cpu"
    """Where residuals are evaluated: ``"cpu"`` or ``"cuda"`` (which makes the stage ask for a GPU)."""


class Reconstruct:
    """Cameras, metric depth and dynamic masks of the curated frames.

    A scene with metric depth, intrinsics and poses keeps them (provenance ``ground_truth``)
    and the stage outputs only ``geometry_sources``. Otherwise :func:`dynamicverse.reconstruct`
    runs with the source's depth as prior when it has some (backend ``"given"``), else the
    configured depth model; the source's intrinsics (if any) are the focal-length guess, and
    its instance masks the semantic masks when every curated frame is annotated. Outputs
    ``K`` (T, 3, 3), ``cam2world`` (T, 4, 4), ``depth`` (T, H, W) float32, ``dynamic_mask``
    (T, H, W) bool and ``geometry_sources``.
    """

    name = "reconstruct"
    inputs = (SOURCE, "frame_indices")
    outputs = ("K", "cam2world", "depth", "dynamic_mask", "geometry_sources")
    version = 1
    cacheable = True
    config_class: ClassVar[type] = ReconstructStageConfig

    def __init__(self, config: ReconstructStageConfig | None = None) -> None:
        self.config = config or ReconstructStageConfig()

    @property
    def num_gpus(self) -> float:
        return 1 if self.config.device.startswith("cuda") else 0

    def run(self, scene: SourceScene, artefacts: dict) -> dict:
        if not scene.needs_reconstruction:
            kept = ("K", "cam2world", "depth") + (("dynamic_mask",) if scene.load_dynamic_mask is not None else ())
            return {"geometry_sources": {name: f"ground_truth:{scene.source}" for name in kept}}
        from dynamicverse.models import get_depth_model, get_flow_model, get_tracker
        from dynamicverse.reconstruction.api import reconstruct

        cfg = self.config
        indices = artefacts["frame_indices"]
        frames = np.stack([scene.load_rgb(int(i)) for i in indices])
        if scene.load_depth is not None:
            depth = np.stack([scene.load_depth(int(i)) for i in indices])
            depth_model = get_depth_model("given", depth=depth, source=f"source:{scene.source}")
        else:
            depth_model = get_depth_model(cfg.depth_model, **cfg.depth_model_options)
            if cfg.depth_model == "constant":
                warnings.warn(
                    "no depth prior (depth_model='constant'): cameras are recovered up to an "
                    "unknown scale and depth is not metric; configure reconstruct.depth_model for metric results",
                    stacklevel=2,
                )
        masks = _semantic_masks(scene, indices)
        result = reconstruct(
            frames,
            K_prior=None if scene.K is None else scene.K[indices[0]],
            masks=masks,
            config=cfg,
            tracker=get_tracker(cfg.tracker, **cfg.tracker_options),
            flow_model=get_flow_model(cfg.flow_model, **cfg.flow_model_options),
            depth_model=depth_model,
            device=cfg.device,
        )
        p = result.provenance
        producer = f"dynamic_ba:depth_prior={p['depth_prior']},tracker={p['tracker']},flow={p['flow']},masks={'source' if masks is not None else 'none'}"
        return {
            "K": result.K,
            "cam2world": result.cam2world,
            "depth": result.depth.astype(np.float32),
            "dynamic_mask": result.dynamic_mask.astype(bool),
            "geometry_sources": {name: producer for name in ("K", "cam2world", "depth", "dynamic_mask")},
        }


def _semantic_masks(scene: SourceScene, indices: np.ndarray) -> np.ndarray | None:
    """(T, H, W) bool: annotated instances of the curated frames, when every one is annotated."""
    load = _source_instance_masks(scene, indices)
    return None if load is None else np.stack([load(t) > 0 for t in range(len(indices))])


# -- write --------------------------------------------------------------------------------


@dataclass
class WriteConfig:
    """Encoding of the shards (see :class:`~dynamicverse.io.writer.ShardWriter`)."""

    rgb_format: str = "jpg"
    """``"jpg"`` (lossy, compact) or ``"png"`` (lossless)."""
    jpeg_quality: int = 95
    """JPEG quality for ``rgb_format="jpg"``."""
    max_shard_bytes: int = DEFAULT_MAX_SHARD_BYTES
    """Bound on a shard's size, bytes."""

    def __post_init__(self) -> None:
        if self.rgb_format not in ("jpg", "png"):
            raise ValueError(f"rgb_format must be 'jpg' or 'png', got {self.rgb_format!r}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in 1..100, got {self.jpeg_quality}")
        if self.max_shard_bytes < 1:
            raise ValueError(f"max_shard_bytes must be positive, got {self.max_shard_bytes}")


class Write:
    """Assembles the :class:`~dynamicverse.schemas.Scene` to store: RGB, cameras, depth,
    instance and dynamic masks of the curated frames, the objects with their categories and
    the frames they appear in, and the provenance (pipeline config hash, producer per modality).

    Its inputs are everything the stages before it produce, so its cache key (the key of the
    scene's part) changes with any of their configs. The runner streams the scene into the
    part; the writer's options are this stage's config.
    """

    name = "write"
    outputs = (SCENE,)
    version = 1
    num_gpus = 0
    cacheable = False
    config_class: ClassVar[type] = WriteConfig

    def __init__(self, config: WriteConfig | None = None, *, inputs: tuple[str, ...] = (SOURCE,), pipeline_config_hash: str | None = None) -> None:
        self.config = config or WriteConfig()
        self.inputs = tuple(inputs)
        self.pipeline_config_hash = pipeline_config_hash

    def run(self, scene: SourceScene, artefacts: dict) -> dict:
        from dynamicverse import __version__
        from dynamicverse.schemas import Captions, Frame, Provenance, Quality, Scene, SceneInfo

        T = len(artefacts["frame_indices"])
        K, cam2world = cameras(scene, artefacts)
        readers = {name: frame_reader(scene, artefacts, name) for name in ("depth", "instance_mask", "dynamic_mask")}
        readers = {name: read for name, read in readers.items() if read is not None}
        sources = {"rgb": f"source:{scene.source}"}
        if "instance_mask" in readers and "instance_mask" not in artefacts:
            sources["instance_mask"] = f"ground_truth:{scene.source}"
        if scene.objects and "objects" not in artefacts:
            sources["objects.categories"] = f"ground_truth:{scene.source}"
        for name in sorted(artefacts):
            if name.endswith("_sources"):
                sources.update(artefacts[name])
        captions = artefacts.get("captions", {})
        info = SceneInfo(
            id=scene.id,
            source=scene.source,
            num_frames=T,
            height=scene.height,
            width=scene.width,
            fps=float(artefacts["fps"]),
            split=scene.split,
            license=scene.license,
            modalities=tuple(readers),
            objects=_scene_objects(scene, artefacts, readers.get("instance_mask"), T),
            captions=Captions(**{k: captions.get(k) for k in ("scene", "camera", "summary")}),
            quality=Quality(**artefacts.get("quality", {})),
            provenance=Provenance(package_version=__version__, pipeline_config_hash=self.pipeline_config_hash, modality_sources=sources),
        )
        indices, timestamps = artefacts["frame_indices"], artefacts["timestamps"]

        def frames():
            for t in range(T):
                yield Frame(
                    index=t,
                    timestamp=float(timestamps[t]),
                    rgb=scene.load_rgb(int(indices[t])),
                    K=K[t],
                    cam2world=cam2world[t],
                    **{name: read(t) for name, read in readers.items()},
                )

        return {SCENE: Scene(info, frames())}


def _scene_objects(scene: SourceScene, artefacts: dict, read_mask, num_frames: int) -> list:
    """The scene's objects: the ``objects`` artefact (moving-object recovery) or else the
    source's, each with the curated frames where its id appears in the masks, its caption
    (``captions["objects"]``) and its 3D boxes (``boxes``), keyed by the object id as a string."""
    from dynamicverse.schemas import Boxes3D, SceneObject

    listed = artefacts.get("objects")
    if listed is None:
        listed = [{"id": obj.id, "category": obj.category, "dynamic": obj.dynamic} for obj in scene.objects]
    visible: dict[int, list[int]] = {int(obj["id"]): [] for obj in listed}
    if read_mask is not None:
        for t in range(num_frames):
            for value in np.unique(read_mask(t)).tolist():
                if value in visible:
                    visible[value].append(t)
    captions = artefacts.get("captions", {}).get("objects", {})
    boxes = artefacts.get("boxes", {})
    return [
        SceneObject(
            id=int(obj["id"]), category=obj["category"], frames=visible[int(obj["id"])], dynamic=obj.get("dynamic"),
            caption=captions.get(str(obj["id"])),
            boxes=Boxes3D(**boxes[str(obj["id"])]) if str(obj["id"]) in boxes else None,
        )
        for obj in listed
    ]


# -- the graph ----------------------------------------------------------------------------


def default_graph(config=None) -> list:
    """The stages of a :class:`~dynamicverse.pipeline.config.PipelineConfig`, validated."""
    from dynamicverse.pipeline.config import PipelineConfig

    from dynamicverse.boxes import Boxes
    from dynamicverse.captions.stage import Captions
    from dynamicverse.filtering.stage import Filter
    from dynamicverse.objects.stage import Objects

    config = config or PipelineConfig()
    stages = [
        Curate(config.curate), Reconstruct(config.reconstruct), Filter(config.filter), Objects(config.objects),
        Boxes(config.boxes), Captions(config.captions),
    ]
    upstream = tuple(dict.fromkeys([SOURCE, *(name for stage in stages for name in stage.outputs)]))
    write = Write(config.write, inputs=upstream)
    write.pipeline_config_hash = pipeline_hash([*stages, write])
    stages.append(write)
    validate_graph(stages)
    return stages
