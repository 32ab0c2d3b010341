"""The builder interface: a source dataset's native layout -> :class:`SourceScene` objects.

A builder knows one source's files and nothing about the pipeline. It lists its scenes
cheaply (:meth:`Builder.scene_ids`, used to partition and resume builds) and loads one scene
at a time (:meth:`Builder.load_scene`). A :class:`SourceScene` holds the scene's fixed facts
(size, frame rate, licence, objects and categories) and the source's ground truth as arrays
or per-frame loaders, already converted to the package conventions (docs/conventions.md):
OpenCV camera axes, ``cam2world`` on column vectors, metres, z-depth with 0 = invalid.
Conversions happen in named functions of the source's module, at the boundary.

The pipeline runner decides from what a scene carries which stages it needs
(:meth:`SourceScene.needs_reconstruction`): a synthetic source with exact depth and cameras
keeps them as ground truth; a real video runs the whole pipeline.

Builders are plain picklable objects (a root folder and options), so a worker process or a
Ray task can rebuild one and load a scene by id.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np

from dynamicverse.errors import BuilderError

#: Kinds of ground truth a source may provide (``Builder.provides``; ``dynamicverse build --list``),
#: named like the schema's modalities and fields (and provenance's ``modality_sources`` keys).
GROUND_TRUTH_KINDS = (
    "depth",  # metric z-depth per frame
    "K",  # intrinsics per frame
    "cam2world",  # camera poses per frame
    "instance_mask",  # per-frame instance ids
    "objects.categories",  # a category name per instance
    "dynamic_mask",  # per-frame moving-pixel masks
    "flow",  # optical flow (read by the source module; not stored in shards)
)


@dataclass
class SourceObject:
    """An object instance the source annotates."""

    id: int
    """Instance id in 1..65535: the value of the object's pixels in the instance masks."""
    category: str
    """Category name from the source's label set; ``"unknown"`` when the source has none."""
    dynamic: bool | None = None
    """True if the source says the object moves in the world, False if it says the object is
    static, ``None`` if unknown."""


@dataclass
class SourceScene:
    """One video of a source with the ground truth the source carries.

    Per-frame arrays are produced on demand by the ``load_*`` callables (frame index ->
    array) so a long video never sits in memory whole. A ``load_*`` that is ``None`` means
    the source has no such data for this scene; ``load_instance_mask`` may also return
    ``None`` for a frame the source did not annotate (see :attr:`annotated_frames`).
    """

    id: str
    """Scene id, unique within the source (``schemas.sanitize_scene_id`` of the source's name)."""
    source: str
    """Builder name, e.g. ``"davis"``."""
    num_frames: int
    """Number of frames, > 0."""
    height: int
    """Image height, pixels."""
    width: int
    """Image width, pixels."""
    fps: float
    """Frame rate, frames per second (the source's, or its documented default)."""
    load_rgb: Callable[[int], np.ndarray]
    """Frame index -> (H, W, 3) uint8 RGB."""
    split: str = "train"
    """Split name in the source dataset."""
    license: str = "unknown"
    """Licence of the source data (SPDX id or the source's own terms)."""
    K: np.ndarray | None = None
    """(T, 3, 3) float64 intrinsics, pixels; ``None`` if the source has none."""
    cam2world: np.ndarray | None = None
    """(T, 4, 4) float64 OpenCV camera-to-world poses, metres; ``None`` if the source has none."""
    load_depth: Callable[[int], np.ndarray] | None = None
    """Frame index -> (H, W) float32 metric z-depth, 0 = invalid; ``None`` if no depth."""
    load_instance_mask: Callable[[int], np.ndarray | None] | None = None
    """Frame index -> (H, W) uint16 instance ids (0 = background), or ``None`` for a frame
    without annotation; ``None`` if the source has no masks for this scene."""
    load_dynamic_mask: Callable[[int], np.ndarray] | None = None
    """Frame index -> (H, W) bool moving pixels; ``None`` if the source has none."""
    objects: list[SourceObject] = field(default_factory=list)
    """Annotated instances with their categories."""
    annotated_frames: list[int] | None = None
    """Frames that have instance masks when only some do (e.g. SA-V: every 4th); ``None``
    when every frame is annotated or there are no masks."""
    depth_is_metric: bool = True
    """False when the source's depth has an unknown global scale (e.g. a synthetic scene in
    arbitrary units); the pipeline then treats it as a prior, not as ground truth."""
    metadata: dict[str, str] = field(default_factory=dict)
    """Free-form source facts kept in provenance (original sequence name, video file, ...)."""

    def __post_init__(self) -> None:
        for name in ("num_frames", "height", "width"):
            if int(getattr(self, name)) <= 0:
                raise BuilderError(f"expected a positive {name}, got {getattr(self, name)}", scene=self.id, field=name)
        T = self.num_frames
        for name, shape in (("K", (T, 3, 3)), ("cam2world", (T, 4, 4))):
            value = getattr(self, name)
            if value is not None:
                value = np.asarray(value, dtype=np.float64)
                if value.shape != shape:
                    raise BuilderError(f"expected {name} of shape {shape}, got {value.shape}", scene=self.id, field=name)
                setattr(self, name, value)

    @property
    def has_cameras(self) -> bool:
        """True when the source gives intrinsics and poses for every frame."""
        return self.K is not None and self.cam2world is not None

    @property
    def needs_reconstruction(self) -> bool:
        """True unless the source carries metric depth, intrinsics and poses (then they are kept)."""
        return not (self.has_cameras and self.load_depth is not None and self.depth_is_metric)

    def frames_rgb(self) -> np.ndarray:
        """(T, H, W, 3) uint8: every frame, loaded (for the reconstruction stages)."""
        return np.stack([self.load_rgb(t) for t in range(self.num_frames)])


class Builder:
    """Base class of a source dataset's builder.

    Subclasses set the class attributes, implement :meth:`scene_ids` and :meth:`load_scene`,
    and are registered with :func:`dynamicverse.builders.register`.

    Args:
        root: the source's folder in its native layout.
        options: source-specific keyword options (documented by each builder).
    """

    name: ClassVar[str] = ""
    """Builder name used by ``dynamicverse build NAME`` (the module name for built-ins)."""
    description: ClassVar[str] = ""
    """One line: the source and what it is."""
    license: ClassVar[str] = "unknown"
    """Licence of the source data."""
    provides: ClassVar[frozenset[str]] = frozenset()
    """Ground truth kinds the source carries (subset of :data:`GROUND_TRUTH_KINDS`)."""

    def __init__(self, root: str | os.PathLike, **options) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise BuilderError(f"{self.name}: source folder does not exist (expected the dataset's root)", file=str(self.root))
        self.options = options

    def scene_ids(self) -> list[str]:
        """Ids of every scene the source holds, sorted; cheap (no frame is decoded)."""
        raise NotImplementedError

    def load_scene(self, scene_id: str) -> SourceScene:
        """The scene ``scene_id`` (one of :meth:`scene_ids`); raises :class:`BuilderError` if unknown."""
        raise NotImplementedError

    def scenes(self) -> Iterator[SourceScene]:
        """Every scene, in :meth:`scene_ids` order."""
        for scene_id in self.scene_ids():
            yield self.load_scene(scene_id)

    def require(self, relative: str | os.PathLike, *, what: str) -> Path:
        """``root / relative`` if it exists, else a :class:`BuilderError` naming it and ``what`` it should hold."""
        path = self.root / relative
        if not path.exists():
            raise BuilderError(f"{self.name}: missing {what}", file=str(path))
        return path

    def unknown_scene(self, scene_id: str) -> BuilderError:
        """The error for a scene id the source does not have."""
        return BuilderError(f"{self.name}: no scene {scene_id!r} under {self.root}", scene=scene_id)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(root={str(self.root)!r}, options={self.options!r})"

    def __reduce__(self):
        return (_rebuild, (type(self), str(self.root), self.options))


def _rebuild(cls: type[Builder], root: str, options: dict) -> Builder:
    return cls(root, **options)
