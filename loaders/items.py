"""Turn decoded frames of one scene into the item dicts every loader yields.

Item keys (only the requested modalities are present; see docs/loaders.md):

==================  ===================  ==================================================
key                 shape / type         meaning
==================  ===================  ==================================================
``scene_id``        str                  scene id
``frame_index``     (T,) int64           frame indices in the scene
``timestamp``       (T,) float64         seconds since the scene's first frame
``rgb``             (T, 3, H, W) uint8   RGB (channels_last memory format)
``depth``           (T, H, W) float32    metric z-depth, metres, 0 = invalid
``depth_confidence`` (T, H, W) float32   confidence in [0, 1]
``K``               (T, 3, 3) float32    intrinsics, pixels            (modality ``camera``)
``cam2world``       (T, 4, 4) float32    OpenCV camera to world, metres (modality ``camera``)
``pointmap``        (T, H, W, 3) float32 world points from depth and camera, NaN if invalid
``instance_mask``   (T, H, W) int32      object ids, 0 = background
``dynamic_mask``    (T, H, W) bool       moving pixels
``boxes3d``         (T, O, 10) float32   centre xyz, size xyz, quaternion wxyz (world, m)
``boxes3d_valid``   (T, O) bool          whether ``boxes3d[t, o]`` was measured
``objects``         dict                 ``ids`` (O,) int64, ``categories``, ``captions`` (lists),
                                         ``visible`` (T, O) bool
``captions``        dict                 ``scene``, ``camera``, ``summary``: str or None
==================  ===================  ==================================================
"""

from __future__ import annotations

import mmap
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from dynamicverse.errors import SchemaError
from dynamicverse.schemas import OPTIONAL_FRAME_FIELDS, SceneInfo

#: Modalities a loader can be asked for.
MODALITIES = ("rgb", *OPTIONAL_FRAME_FIELDS, "camera", "pointmap", "objects", "captions")

#: Item keys that have a leading time dimension (FrameDataset drops it).
TIME_KEYS = ("frame_index", "timestamp", "rgb", *OPTIONAL_FRAME_FIELDS, "K", "cam2world", "pointmap", "boxes3d", "boxes3d_valid")


def resolve_modalities(requested: Iterable[str] | None, scenes: Sequence[SceneInfo]) -> tuple[str, ...]:
    """The modalities to load: ``requested`` checked against what every scene has.

    ``None`` means everything that all scenes provide. A requested per-frame field that some
    scene lacks raises :class:`SchemaError` naming those scenes (filter the dataset first).
    """
    common = set(OPTIONAL_FRAME_FIELDS)
    for info in scenes:
        common &= set(info.modalities)
    if requested is None:
        wanted = {"rgb", "camera", "objects", "captions", *common}
        if "depth" in common:
            wanted.add("pointmap")
    else:
        wanted = set(requested)
        unknown = wanted - set(MODALITIES)
        if unknown:
            raise SchemaError(f"unknown modalities {sorted(unknown)}; expected some of {MODALITIES}", field="modalities")
        needed = (wanted & set(OPTIONAL_FRAME_FIELDS)) | ({"depth"} if "pointmap" in wanted else set())
        for info in scenes:
            missing = needed - set(info.modalities)
            if missing:
                raise SchemaError(
                    f"scene has no {sorted(missing)}; filter the dataset to scenes that have it",
                    scene=info.id,
                    field="modalities",
                )
    return tuple(m for m in MODALITIES if m in wanted)


def fields_to_decode(modalities: Sequence[str]) -> tuple[str, ...]:
    """Frame members to read for ``modalities`` (``pointmap`` needs ``depth``)."""
    fields = [m for m in ("rgb", *OPTIONAL_FRAME_FIELDS) if m in modalities]
    if "pointmap" in modalities and "depth" not in fields:
        fields.append("depth")
    return tuple(fields)


#: Tensors of at least this many bytes are allocated by :func:`empty_on_huge_pages`.
HUGE_PAGE_MIN_BYTES = 8 << 20


def empty_on_huge_pages(shape: Sequence[int], dtype: torch.dtype) -> torch.Tensor:
    """An uninitialised CPU tensor, on transparent huge pages where the kernel offers them.

    A fresh item tensor is written once, and at 480 x 854 most of the cost of writing a point
    map for the first time is the kernel's page faults (about 2 ms of 4 per frame on this
    machine: one fault per 4 kB page). Anonymous memory advised ``MADV_HUGEPAGE`` faults per
    2 MB (0.8 ms per frame). The memory is returned to the system when the tensor is freed.
    Falls back to :func:`torch.empty` for small tensors and where ``madvise`` or huge pages
    are not available (the tensor is the same either way).
    """
    numel = 1
    for size in shape:
        numel *= int(size)
    nbytes = numel * torch.empty((), dtype=dtype).element_size()
    advice = getattr(mmap, "MADV_HUGEPAGE", None)
    if nbytes < HUGE_PAGE_MIN_BYTES or advice is None:
        return torch.empty(tuple(shape), dtype=dtype)
    try:
        buffer = mmap.mmap(-1, nbytes, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
        buffer.madvise(advice)
    except (OSError, ValueError, AttributeError):
        return torch.empty(tuple(shape), dtype=dtype)
    return torch.frombuffer(buffer, dtype=dtype).view(tuple(shape))


@dataclass
class ObjectTable:
    """A scene's objects as dense per-frame arrays, built once per scene."""

    ids: np.ndarray
    categories: list[str]
    captions: list[str | None]
    boxes: np.ndarray  # (N_frames, O, 10) float32
    boxes_valid: np.ndarray  # (N_frames, O) bool
    visible: np.ndarray  # (N_frames, O) bool

    @classmethod
    def from_info(cls, info: SceneInfo) -> "ObjectTable":
        O, N = len(info.objects), info.num_frames
        boxes = np.zeros((N, O, 10), dtype=np.float32)
        valid = np.zeros((N, O), dtype=bool)
        visible = np.zeros((N, O), dtype=bool)
        for o, obj in enumerate(info.objects):
            visible[obj.frames, o] = True
            if obj.boxes is not None:
                f = obj.boxes.frames
                boxes[f, o] = np.concatenate([obj.boxes.center, obj.boxes.size, obj.boxes.rotation], axis=1)
                valid[f, o] = True
        return cls(
            ids=np.array([obj.id for obj in info.objects], dtype=np.int64),
            categories=[obj.category for obj in info.objects],
            captions=[obj.caption for obj in info.objects],
            boxes=boxes,
            boxes_valid=valid,
            visible=visible,
        )


def build_item(
    info: SceneInfo,
    objects: ObjectTable | None,
    frame_indices: np.ndarray,
    decoded: dict[str, list[np.ndarray]],
    K: np.ndarray,
    cam2world: np.ndarray,
    timestamp: np.ndarray,
    modalities: Sequence[str],
) -> dict:
    """Assemble one item from per-frame decoded arrays (lists of length T) and cameras (T, ...).

    ``pointmap`` is unprojected from the float32 depth with
    :func:`~dynamicverse.geometry.depth_to_pointmap_fast` (the geometry of
    :func:`~dynamicverse.geometry.depth_to_pointmap`, from the catalog's float64 cameras) into a
    tensor from :func:`empty_on_huge_pages`.
    """
    from dynamicverse.geometry import depth_to_pointmap_fast

    item: dict = {
        "scene_id": info.id,
        "frame_index": torch.as_tensor(frame_indices, dtype=torch.int64),
        "timestamp": torch.as_tensor(timestamp, dtype=torch.float64),
    }
    if "rgb" in decoded:
        # (T, H, W, 3) in memory, viewed as (T, 3, H, W): torch's channels_last layout, which
        # saves a strided copy per frame; torch.stack / .contiguous() give the classic layout.
        item["rgb"] = torch.from_numpy(np.stack(decoded["rgb"])).permute(0, 3, 1, 2)
    depth = None
    if "depth" in decoded and ("depth" in modalities or "pointmap" in modalities):
        depth = torch.from_numpy(np.stack(decoded["depth"]))
    for name in OPTIONAL_FRAME_FIELDS:
        if name in decoded and name in modalities:
            if name == "depth":
                item[name] = depth
                continue
            stacked = np.stack(decoded[name])
            item[name] = torch.from_numpy(stacked.astype(np.int32) if name == "instance_mask" else stacked)
    K_t = torch.as_tensor(K, dtype=torch.float32)
    c2w_t = torch.as_tensor(cam2world, dtype=torch.float32)
    if "camera" in modalities:
        item["K"], item["cam2world"] = K_t, c2w_t
    if "pointmap" in modalities:
        out = empty_on_huge_pages((*depth.shape, 3), depth.dtype)
        item["pointmap"] = depth_to_pointmap_fast(depth, torch.as_tensor(K), torch.as_tensor(cam2world), out=out)
    if "objects" in modalities and objects is not None:
        item["boxes3d"] = torch.from_numpy(objects.boxes[frame_indices])
        item["boxes3d_valid"] = torch.from_numpy(objects.boxes_valid[frame_indices])
        item["objects"] = {
            "ids": torch.from_numpy(objects.ids),
            "categories": list(objects.categories),
            "captions": list(objects.captions),
            "visible": torch.from_numpy(objects.visible[frame_indices]),
        }
    if "captions" in modalities:
        item["captions"] = {"scene": info.captions.scene, "camera": info.captions.camera, "summary": info.captions.summary}
    return item
