"""The shards load with Hugging Face ``datasets``' webdataset builder, offline, depth kept 16-bit."""

import numpy as np

from dynamicverse import open_dataset
from dynamicverse.io import codecs


def test_load_dataset_webdataset(dataset_dir, tmp_path, monkeypatch, synthetic_scenes):
    monkeypatch.setenv("HF_DATASETS_OFFLINE", "1")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    import datasets

    shards = [str(dataset_dir / s["name"]) for s in open_dataset(dataset_dir).manifest["shards"]]
    hf = datasets.load_dataset("webdataset", data_files={"train": shards}, split="train", cache_dir=str(tmp_path))
    assert len(hf) == 24
    assert {"rgb.jpg", "depth.png", "mask.png", "dynamic.png", "camera.json", "__key__"} <= set(hf.features)
    sample = hf[9]
    assert sample["__key__"] == f"{synthetic_scenes[1].info.id}/000001"
    levels = np.array(sample["depth.png"])
    assert levels.dtype == np.uint16  # not cast to 8 bits
    truth = synthetic_scenes[1].frames[1]
    depth = codecs.decode_depth_levels(levels)
    assert np.abs(depth / truth.depth - 1).max() <= codecs.DEPTH_RELATIVE_ERROR_BOUND + 1e-6
    assert np.array_equal(np.array(sample["mask.png"]), truth.instance_mask)
    assert np.array_equal(np.asarray(sample["camera.json"]["cam2world"]), truth.cam2world)
