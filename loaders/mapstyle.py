"""Map-style PyTorch datasets with random access through the catalog's byte offsets.

- :class:`ClipDataset`: one item per clip of ``clip_len`` frames.
- :class:`FrameDataset`: one item per frame (no time dimension).
- :class:`SceneDataset`: one item per scene, all its frames (e.g. for 4D-LangSplat).

Each reads only the members of the requested modalities
(:meth:`~dynamicverse.io.reader.Dataset.read_frames`: neighbouring members of a shard with one
read), so a clip costs its decoding and little else.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np
import torch.utils.data

from dynamicverse.io.reader import as_dataset
from dynamicverse.loaders.items import TIME_KEYS, ObjectTable, build_item, fields_to_decode, resolve_modalities


class CatalogView:
    """The loaders' view of a dataset's catalog: the (reviewed) scene infos, the modalities to
    load, object tables, and item assembly.

    Args:
        source: dataset directory, URL, or an (e.g. filtered) :class:`~dynamicverse.io.reader.Dataset`;
            a directory or URL is opened serving its review.
        modalities: subset of :data:`~dynamicverse.loaders.items.MODALITIES`; default all
            that every scene has.
        transform: callable applied to each assembled item.
    """

    def __init__(self, source, modalities: Iterable[str] | None = None, transform: Callable | None = None) -> None:
        self.dataset = as_dataset(source, review=True)
        self.scene_ids = self.dataset.scene_ids
        self.infos = {s: self.dataset.scene_info(s) for s in self.scene_ids}
        self.modalities = resolve_modalities(modalities, list(self.infos.values()))
        self.fields = fields_to_decode(self.modalities)
        self.transform = transform
        self._object_tables: dict[str, ObjectTable] = {}

    def _objects(self, scene_id: str) -> ObjectTable | None:
        if "objects" not in self.modalities:
            return None
        table = self._object_tables.get(scene_id)
        if table is None:
            table = self._object_tables[scene_id] = ObjectTable.from_info(self.infos[scene_id])
        return table

    def rows(self, scene_id: str, frame_indices: np.ndarray) -> np.ndarray:
        """``frames`` table rows of the given frames of a scene."""
        return np.asarray(self.dataset.frame_rows(scene_id))[frame_indices]

    def assemble(self, scene_id: str, frame_indices: np.ndarray, decoded: dict[str, list]) -> dict:
        """The (transformed) item of ``frame_indices`` from their decoded, served members
        (:meth:`~dynamicverse.io.reader.Dataset.read_frames`)."""
        K, cam2world, timestamp = self.dataset.camera(self.rows(scene_id, frame_indices))
        info = self.infos[scene_id]
        item = build_item(info, self._objects(scene_id), frame_indices, decoded, K, cam2world, timestamp, self.modalities)
        return self.transform(item) if self.transform is not None else item

    def read(self, scene_id: str, frame_indices: np.ndarray) -> dict:
        """Random access: read and decode the members of ``frame_indices`` (T,), then assemble."""
        return self.assemble(scene_id, frame_indices, self.dataset.read_frames(scene_id, frame_indices, self.fields))


class ClipDataset(torch.utils.data.Dataset):
    """Clips of ``clip_len`` frames, ``frame_step`` apart, starting every ``stride`` frames.

    Args:
        source: dataset directory, URL, or an (e.g. filtered) :class:`~dynamicverse.io.reader.Dataset`.
        clip_len: frames per clip (T).
        stride: frames between the starts of consecutive clips of a scene (default ``clip_len``:
            clips do not overlap when ``frame_step`` is 1).
        frame_step: frames between consecutive frames of a clip (temporal subsampling).
        modalities: subset of :data:`~dynamicverse.loaders.items.MODALITIES`; default all that
            every scene has. Only these are read and decoded.
        transform: callable applied to each item (see :mod:`dynamicverse.loaders.transforms`).

    Clips never run past a scene's end; scenes shorter than one clip give no clips.
    """

    def __init__(
        self,
        source,
        clip_len: int,
        *,
        stride: int | None = None,
        frame_step: int = 1,
        modalities: Iterable[str] | None = None,
        transform: Callable | None = None,
    ) -> None:
        if clip_len < 1 or frame_step < 1 or (stride is not None and stride < 1):
            raise ValueError(f"clip_len, stride and frame_step must be >= 1, got {clip_len}, {stride}, {frame_step}")
        self.view = CatalogView(source, modalities, transform)
        self.clip_len, self.frame_step = clip_len, frame_step
        self.stride = clip_len if stride is None else stride
        scenes = [(s, info.num_frames) for s, info in self.view.infos.items()]
        self.clips = clip_index(scenes, clip_len, self.stride, frame_step)

    def __len__(self) -> int:
        return len(self.clips)

    def __getitem__(self, index: int) -> dict:
        scene_id, start = self.clips[index]
        return self.view.read(scene_id, start + self.frame_step * np.arange(self.clip_len))


def clip_index(scenes: Iterable[tuple[str, int]], clip_len: int, stride: int, frame_step: int) -> list[tuple[str, int]]:
    """``(scene_id, start_frame)`` of every clip, in scene order, for scenes of given lengths."""
    span = (clip_len - 1) * frame_step + 1
    return [(sid, start) for sid, n in scenes for start in range(0, n - span + 1, stride)]


class FrameDataset(ClipDataset):
    """One item per frame; tensors have no time dimension (``rgb`` is (3, H, W), ...)."""

    def __init__(self, source, *, modalities: Iterable[str] | None = None, transform: Callable | None = None) -> None:
        super().__init__(source, 1, stride=1, modalities=modalities, transform=transform)

    def __getitem__(self, index: int) -> dict:
        return drop_time_dim(super().__getitem__(index))


def drop_time_dim(item: dict) -> dict:
    """Squeeze the leading T = 1 dimension of a one-frame item."""
    out = {k: (v[0] if k in TIME_KEYS else v) for k, v in item.items()}
    if "objects" in out:
        out["objects"] = {**out["objects"], "visible": out["objects"]["visible"][0]}
    return out


class SceneDataset(torch.utils.data.Dataset):
    """One item per scene with all its frames (or every ``frame_step``-th, at most ``max_frames``).

    Items have the clip layout with T = number of frames of that scene, so a
    ``DataLoader`` over it normally uses ``batch_size=1`` (scenes differ in length).
    """

    def __init__(
        self,
        source,
        *,
        frame_step: int = 1,
        max_frames: int | None = None,
        modalities: Iterable[str] | None = None,
        transform: Callable | None = None,
    ) -> None:
        self.view = CatalogView(source, modalities, transform)
        self.frame_step, self.max_frames = frame_step, max_frames

    def __len__(self) -> int:
        return len(self.view.scene_ids)

    def __getitem__(self, index: int) -> dict:
        scene_id = self.view.scene_ids[index]
        frames = np.arange(0, self.view.infos[scene_id].num_frames, self.frame_step)
        return self.view.read(scene_id, frames[: self.max_frames])
