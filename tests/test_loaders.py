"""Map-style loaders: item contents, modalities, collate, DataLoader workers."""

import numpy as np
import pytest
import torch

from conftest import toy_scene
from dynamicverse import open_dataset, write_dataset
from dynamicverse.errors import SchemaError
from dynamicverse.geometry import invert_rigid, project, transform_points
from dynamicverse.io import codecs
from dynamicverse.loaders import ClipDataset, FrameDataset, SceneDataset, collate
from dynamicverse.schemas import Scene, SceneInfo


def test_clip_items_hold_the_scene_data(dataset_dir, synthetic_scenes):
    clips = ClipDataset(dataset_dir, clip_len=3, stride=2, frame_step=2)
    # Scenes of 8, 10, 6 frames; a clip spans 5 frames; starts every 2 frames.
    assert clips.clips == [(s.info.id, start) for s, n in zip(synthetic_scenes, (8, 10, 6)) for start in range(0, n - 4, 2)]
    scene = synthetic_scenes[1]
    index = clips.clips.index((scene.info.id, 4))
    item = clips[index]
    frames = [scene.frames[i] for i in (4, 6, 8)]
    assert item["scene_id"] == scene.info.id and item["frame_index"].tolist() == [4, 6, 8]
    assert item["rgb"].shape == (3, 3, 48, 64) and item["rgb"].dtype == torch.uint8
    assert torch.equal(item["instance_mask"], torch.from_numpy(np.stack([f.instance_mask for f in frames]).astype(np.int32)))
    assert torch.equal(item["dynamic_mask"], torch.from_numpy(np.stack([f.dynamic_mask for f in frames])))
    depth = np.stack([f.depth for f in frames])
    assert np.abs(item["depth"].numpy() / depth - 1).max() <= codecs.DEPTH_RELATIVE_ERROR_BOUND + 1e-6
    assert torch.allclose(item["cam2world"], torch.tensor(np.stack([f.cam2world for f in frames]), dtype=torch.float32))
    assert item["timestamp"].tolist() == [f.timestamp for f in frames]
    # The point map re-projects onto its own pixels and holds world points.
    pts = item["pointmap"].double().reshape(3, -1, 3)
    uv, z = project(transform_points(invert_rigid(item["cam2world"].double()), pts), item["K"].double())
    assert torch.allclose(z.reshape(3, 48, 64), item["depth"].double(), rtol=1e-5)
    assert abs(uv[0, 64 * 10 + 7, 0].item() - 7) < 1e-3 and abs(uv[0, 64 * 10 + 7, 1].item() - 10) < 1e-3
    # Objects and their boxes.
    info = scene.info
    assert item["objects"]["ids"].tolist() == [o.id for o in info.objects]
    assert item["objects"]["categories"] == [o.category for o in info.objects]
    assert item["boxes3d"].shape == (3, len(info.objects), 10) and item["boxes3d_valid"].all()
    box = info.objects[0].boxes
    assert torch.allclose(item["boxes3d"][1, 0], torch.tensor(np.r_[box.center[6], box.size[6], box.rotation[6]], dtype=torch.float32))
    assert item["captions"] == {"scene": None, "camera": None, "summary": None}


def test_only_requested_modalities_are_read(dataset_dir, monkeypatch):
    calls = []
    original = codecs.DECODERS.copy()
    for name, fn in original.items():
        monkeypatch.setitem(codecs.DECODERS, name, lambda data, fn=fn, name=name: calls.append(name) or fn(data))
    item = ClipDataset(dataset_dir, 2, modalities=["depth", "camera"])[0]
    assert set(item) == {"scene_id", "frame_index", "timestamp", "depth", "K", "cam2world"}
    assert sorted(calls) == ["depth", "depth"]
    calls.clear()
    item = ClipDataset(dataset_dir, 2, modalities=["pointmap"])[0]
    assert "pointmap" in item and "depth" not in item and sorted(calls) == ["depth", "depth"]


def test_requesting_a_modality_a_scene_lacks_is_an_error(tmp_path):
    scene = toy_scene("nodepth")
    info = SceneInfo(**{**scene.info.__dict__, "modalities": ("instance_mask", "dynamic_mask")})
    frames = [type(f)(**{**f.__dict__, "depth": None}) for f in scene.frames]
    write_dataset([Scene(info, frames)], tmp_path)
    with pytest.raises(SchemaError, match="scene has no \\['depth'\\]") as err:
        ClipDataset(tmp_path, 2, modalities=["pointmap"])
    assert err.value.scene == "nodepth"
    assert "depth" not in ClipDataset(tmp_path, 2)[0] and "pointmap" not in ClipDataset(tmp_path, 2)[0]
    with pytest.raises(SchemaError, match="unknown modalities"):
        ClipDataset(tmp_path, 2, modalities=["flow"])


def test_frame_and_scene_datasets(dataset_dir):
    frames = FrameDataset(dataset_dir)
    assert len(frames) == 24
    item = frames[9]
    assert item["rgb"].shape == (3, 48, 64) and item["depth"].shape == (48, 64) and item["K"].shape == (3, 3)
    assert item["frame_index"].item() == 1 and item["objects"]["visible"].ndim == 1
    scenes = SceneDataset(dataset_dir, frame_step=3)
    assert len(scenes) == 3 and scenes[1]["frame_index"].tolist() == [0, 3, 6, 9]
    assert SceneDataset(open_dataset(dataset_dir).filter(min_frames=9))[0]["rgb"].shape[0] == 10


def test_collate_pads_objects(dataset_dir):
    clips = ClipDataset(dataset_dir, 2)
    a, b = clips[0], clips[len(clips) - 1]  # scenes with 2 and 1 objects
    batch = collate([a, b])
    assert batch["rgb"].shape == (2, 2, 3, 48, 64)
    assert batch["boxes3d"].shape == (2, 2, 2, 10) and batch["objects"]["ids"].tolist() == [[1, 2], [1, 0]]
    assert batch["objects"]["valid"].tolist() == [[True, True], [True, False]]
    assert batch["boxes3d_valid"][1, :, 1].any().item() is False
    assert batch["scene_id"] == [a["scene_id"], b["scene_id"]] and batch["captions"]["scene"] == [None, None]


def test_dataloader_with_workers_matches_in_process(dataset_dir):
    clips = ClipDataset(dataset_dir, 4, modalities=["rgb", "depth", "camera"])
    loader = torch.utils.data.DataLoader(clips, batch_size=2, num_workers=2, collate_fn=collate)
    batches = list(loader)
    assert sum(len(b["scene_id"]) for b in batches) == len(clips)
    assert torch.equal(batches[-1]["depth"][-1], clips[len(clips) - 1]["depth"])


def test_loads_over_http(dataset_dir):
    from http_server import serve

    with serve(dataset_dir) as url:
        remote = ClipDataset(url, 2, modalities=["rgb", "instance_mask"])[3]
    local = ClipDataset(dataset_dir, 2, modalities=["rgb", "instance_mask"])[3]
    assert torch.equal(remote["rgb"], local["rgb"]) and torch.equal(remote["instance_mask"], local["instance_mask"])
