"""The stage contract (a leaf module): artefact names, the :class:`Stage` base and :class:`SceneView`.

A stage reads one scene through a :class:`SceneView`: the
:class:`~dynamicverse.builders.base.SourceScene` (``view.scene``) and the artefacts of earlier
stages (``view.artefacts``, a dict: name -> numpy array or small JSON-able value); its
``run(view)`` returns new artefacts. The runner makes one view per scene and passes it to
every stage in turn, adding each stage's artefacts to ``view.artefacts``, so what one stage
decodes (and keeps) the next one reuses. A stage declares

* ``name``: its config section and cache file prefix;
* ``inputs``: the artefacts it reads, :data:`SOURCE` standing for the source scene itself;
* ``outputs``: the artefacts it may produce;
* ``version``: bumped whenever its behaviour changes (a new version invalidates its cache);
* ``config``: an instance of its config dataclass (``config_class``);
* ``num_gpus``: GPUs one run needs (a Ray task of the scene requests the most of its stages);
* ``cacheable``: whether its outputs are stored in the per-scene cache.

Artefacts share names with the modalities they hold. A stage may leave an output out when
the source already carries that data and the stage keeps it (``reconstruct`` on a scene with
metric ground truth): later stages then read it from the source. Stages read through a
:class:`SceneView`, which makes that choice ("the stage's artefact if one made it, else the
source's") in one place, for the per-frame arrays, the cameras and the objects.

What a view keeps lasts for the scene: a stage keeps what it (or a later stage) reads again,
and reads a single pass with ``reader(name, keep=False)``; the ``write`` stage drops each frame
with :meth:`SceneView.forget` as it streams it. The RGB stack (:meth:`SceneView.rgb_stack`)
is built once per scene and kept until the scene is written (the ``write`` stage streams the
frames from it); a stage's per-frame artefact replaces what the view held of the source's
(the runner calls :meth:`SceneView.release`).

Stage modules import this module and their own domain modules only, never the stage graph
(:mod:`dynamicverse.pipeline.graph`) or the runner, so importing a stage (or the package that
holds it) loads neither the other stages nor the pipeline.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, is_dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Protocol, runtime_checkable

import numpy as np

from dynamicverse.errors import BuilderError, SchemaError

if TYPE_CHECKING:
    from dynamicverse.builders.base import SourceScene

__all__ = ["EXCLUDED", "PER_FRAME", "SCENE", "SOURCE", "SceneView", "Stage", "StageLike", "StageObject", "config_hash"]

#: Input name of the source scene (its facts and per-frame loaders).
SOURCE = "source"
#: Output of the last stage: the :class:`~dynamicverse.schemas.Scene` to write.
SCENE = "scene"
#: An artefact a stage returns (a non-empty list of reasons) to leave the scene out of the
#: dataset: the runner stops the scene there and records it in ``excluded.parquet``.
EXCLUDED = "excluded"
#: Per-frame arrays a stage may produce for the curated frames, or read from the source.
PER_FRAME = ("depth", "instance_mask", "dynamic_mask")


def config_hash(config) -> str:
    """16 hex digits of SHA-256 over a config dataclass's fields (stable across runs and machines).

    A stage's cache key (:mod:`dynamicverse.pipeline.cache`) and the pipeline's provenance
    hash (:func:`dynamicverse.pipeline.graph.pipeline_hash`) use it.
    """
    text = json.dumps(asdict(config) if is_dataclass(config) else config, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


# -- stages -------------------------------------------------------------------------------


@runtime_checkable
class StageLike(Protocol):
    """What the runner needs of a stage (see the module docstring); :func:`validate_graph
    <dynamicverse.pipeline.graph.validate_graph>` checks it, so any object with these members is a stage."""

    name: str
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    version: int
    num_gpus: float
    cacheable: bool
    config: Any

    def run(self, view: SceneView) -> dict:
        """New artefacts of the scene ``view.scene``, given ``view.artefacts`` (a subset of ``outputs``)."""
        ...


class Stage:
    """Base class of the package's stages: the declarations of the module docstring and the
    shared constructor (``config`` or, when ``None``, ``config_class()``).

    A subclass sets ``name``, ``inputs``, ``outputs``, ``version`` and ``config_class``
    (``num_gpus`` may be a property of the config) and implements :meth:`run`, reading the
    scene through the :class:`SceneView` it is given.
    """

    name: ClassVar[str]
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    version: ClassVar[int]
    num_gpus: float = 0
    cacheable: bool = True
    config_class: ClassVar[type]

    def __init__(self, config=None) -> None:
        self.config = config if config is not None else self.config_class()

    def run(self, view: SceneView) -> dict:
        """New artefacts of the scene ``view.scene``, given ``view.artefacts`` (a subset of ``outputs``)."""
        raise NotImplementedError


# -- reading a scene ------------------------------------------------------------------------


@dataclass(frozen=True)
class StageObject:
    """One object of a scene as the stages see it: the ``objects`` artefact's entry or the source's."""

    id: int
    """Instance id: the value of the object's pixels in the instance masks."""
    category: str
    """Category name; ``"unknown"`` when nothing names it."""
    dynamic: bool | None = None
    """True if it moves in the world, False if static, ``None`` if unknown."""

    def as_dict(self) -> dict:
        """The artefact form ``{"id", "category", "dynamic"}`` (what the ``objects`` artefact holds)."""
        return {"id": self.id, "category": self.category, "dynamic": self.dynamic}


class SceneView:
    """What a stage reads of one scene: the source scene and the artefacts of earlier stages.

    The runner makes one view per scene and passes it to every stage (``stage.run(view)``).
    Per-frame data is indexed by curated frame ``t`` (``0 .. num_frames - 1``); the source
    frame is ``frame_indices[t]``. For each of :data:`PER_FRAME` the view gives a stage's
    artefact when one produced it, else the source's. What the view decodes it keeps, so a
    source frame is decoded at most once per view, that is per scene (the arrays are shared
    by the stages: do not modify them); a single pass over the frames reads through
    ``reader(name, keep=False)`` instead, and a stage streaming the frames drops each one
    with :meth:`forget`. The view reads ``artefacts`` as it is at each call, so the stages
    that run one after another see each other's artefacts.

    Args:
        scene: the source scene.
        artefacts: the artefacts so far (the runner adds each stage's); needs
            ``frame_indices`` (the ``curate`` stage's) for the per-frame data.
    """

    def __init__(self, scene: SourceScene, artefacts: Mapping[str, Any]) -> None:
        self.scene = scene
        self.artefacts = artefacts
        self._frames: dict[str, dict[int, np.ndarray]] = {}
        self._stacks: dict[str, np.ndarray] = {}
        self._source_masks: bool | None = None

    # -- the curated frames --

    @property
    def frame_indices(self) -> np.ndarray:
        """(T,) int64 source frame index of each curated frame."""
        return self.artefacts["frame_indices"]

    @property
    def num_frames(self) -> int:
        """T, the number of curated frames."""
        return len(self.frame_indices)

    @property
    def timestamps(self) -> np.ndarray:
        """(T,) float64 seconds since the first curated frame."""
        return self.artefacts["timestamps"]

    @property
    def fps(self) -> float:
        """Frame rate of the curated frames, frames per second."""
        return float(self.artefacts["fps"])

    def produced(self, name: str) -> bool:
        """Whether an earlier stage produced the artefact ``name`` (rather than the source holding it)."""
        return name in self.artefacts

    def rgb(self, t: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of curated frame ``t`` (decoded once)."""
        return self._frame("rgb", t)

    def rgb_stack(self) -> np.ndarray:
        """(T, H, W, 3) uint8 RGB of every curated frame (stacked once)."""
        return self.stack("rgb")

    def depth(self, t: int) -> np.ndarray:
        """(H, W) float32 z-depth of curated frame ``t``, metres (0 = invalid)."""
        return self._frame("depth", t)

    def instance_mask(self, t: int) -> np.ndarray:
        """(H, W) uint16 instance ids of curated frame ``t`` (0 = background)."""
        return self._frame("instance_mask", t)

    def dynamic_mask(self, t: int) -> np.ndarray:
        """(H, W) bool moving pixels of curated frame ``t``."""
        return self._frame("dynamic_mask", t)

    def has(self, name: str) -> bool:
        """Whether ``name`` (one of :data:`PER_FRAME`) exists for every curated frame: a stage
        produced it, or the source has it (instance masks: on every curated frame)."""
        if name in self.artefacts:
            return True
        if name == "depth":
            return self.scene.load_depth is not None
        if name == "dynamic_mask":
            return self.scene.load_dynamic_mask is not None
        if name == "instance_mask":
            return self.has_source_instance_masks()
        raise KeyError(f"no per-frame data called {name!r}; expected one of {PER_FRAME}")

    def has_source_instance_masks(self) -> bool:
        """Whether the source annotates every curated frame with instance masks."""
        if self._source_masks is None:
            scene = self.scene
            annotated = scene.annotated_frames
            self._source_masks = scene.load_instance_mask is not None and (
                annotated is None or set(self.frame_indices.tolist()) <= set(annotated)
            )
        return self._source_masks

    def reader(self, name: str, *, keep: bool = True) -> Callable[[int], np.ndarray] | None:
        """Curated frame ``t`` -> its ``name`` array (see :meth:`has`), or ``None`` when the
        scene lacks it (for functions that take a frame loader). ``keep=False`` does not keep
        what it decodes, for a single pass over the frames (memory stays flat); what the view
        already holds is still reused."""
        if not self.has(name):
            return None
        return lambda t: self._frame(name, t, keep)

    def stack(self, name: str) -> np.ndarray:
        """(T, ...) every curated frame's ``name`` array (``"rgb"`` or one of :data:`PER_FRAME`),
        stacked once (a stage's artefact is returned as it is)."""
        if name in self.artefacts and name != "rgb":
            return self.artefacts[name]
        if name not in self._stacks:
            self._stacks[name] = np.stack([self._frame(name, t, keep=False) for t in range(self.num_frames)])
            self._frames.pop(name, None)
        return self._stacks[name]

    def forget(self, t: int) -> None:
        """Drop the decoded arrays of curated frame ``t`` (a stage streaming the frames keeps memory flat)."""
        for frames in self._frames.values():
            frames.pop(t, None)

    def release(self, *names: str) -> None:
        """Drop what the view holds of the source's ``names`` (its decoded frames and stacks),
        decoded again if read. The runner releases each per-frame artefact a stage produces,
        which replaces the source's from then on."""
        for name in names:
            self._frames.pop(name, None)
            self._stacks.pop(name, None)

    def _frame(self, name: str, t: int, keep: bool = True) -> np.ndarray:
        if name in self.artefacts and name != "rgb":
            return self.artefacts[name][t]
        if name in self._stacks:
            return self._stacks[name][t]
        frames = self._frames.setdefault(name, {})
        if t in frames:
            return frames[t]
        array = self._load(name, t)
        if keep:
            frames[t] = array
        return array

    def _load(self, name: str, t: int) -> np.ndarray:
        """Decode the source's ``name`` at curated frame ``t``."""
        scene, index = self.scene, int(self.frame_indices[t])
        if name == "rgb":
            return scene.load_rgb(index)
        if not self.has(name):
            raise SchemaError(f"no {name}: the source has none and no stage produced it", scene=scene.id, frame=index, field=name)
        if name == "depth":
            return scene.load_depth(index)
        if name == "dynamic_mask":
            return scene.load_dynamic_mask(index)
        mask = scene.load_instance_mask(index)
        if mask is None:
            raise BuilderError("the source gave no instance mask for a frame it annotates", scene=scene.id, frame=index, field="instance_mask")
        return mask

    # -- the scene as a whole --

    def cameras(self) -> tuple[np.ndarray, np.ndarray]:
        """``(K (T, 3, 3), cam2world (T, 4, 4))`` of the curated frames: a stage's, else the source's.

        Raises:
            SchemaError: neither a stage nor the source has them.
        """
        scene, indices = self.scene, self.frame_indices
        K = self.artefacts["K"] if "K" in self.artefacts else None if scene.K is None else scene.K[indices]
        cam2world = self.artefacts["cam2world"] if "cam2world" in self.artefacts else None if scene.cam2world is None else scene.cam2world[indices]
        if K is None or cam2world is None:
            raise SchemaError("no cameras: the source has none and no stage produced them", scene=scene.id, field="K" if K is None else "cam2world")
        return K, cam2world

    def objects(self) -> list[StageObject]:
        """The scene's objects: the ``objects`` artefact (moving-object recovery) when a stage
        produced it, else the source's (:meth:`source_objects`)."""
        listed = self.artefacts.get("objects")
        if listed is None:
            return self.source_objects()
        return [StageObject(int(obj["id"]), obj["category"], obj.get("dynamic")) for obj in listed]

    def source_objects(self) -> list[StageObject]:
        """The objects the source annotates, with their categories."""
        return [StageObject(int(obj.id), obj.category, obj.dynamic) for obj in self.scene.objects]

    @property
    def geometry_metric(self) -> bool:
        """Whether the cameras and depth have a metric scale: the ``geometry_metric`` artefact of
        the ``reconstruct`` stage (False after a reconstruction without a depth prior); True
        when no stage made one (the source's own geometry)."""
        return bool(self.artefacts.get("geometry_metric", True))
