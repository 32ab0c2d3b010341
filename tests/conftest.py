"""Shared fixtures: tiny synthetic scenes and datasets written from them."""

from __future__ import annotations

import numpy as np
import pytest

from dynamicverse.schemas import Captions, Frame, Provenance, Quality, Scene, SceneInfo, SceneObject


@pytest.fixture(scope="session")
def synthetic_scenes():
    """Three small synthetic scenes (8, 10 and 6 frames at 48x64) with full ground truth."""
    from dynamicverse.synthetic import make_scene

    return [
        make_scene(0, 8, 48, 64, num_objects=2),
        make_scene(1, 10, 48, 64, num_objects=3, camera_motion="rotation"),
        make_scene(2, 6, 48, 64, num_objects=1, camera_motion="translation", nonrigid=False),
    ]


@pytest.fixture(scope="session")
def dataset_dir(tmp_path_factory, synthetic_scenes):
    """A dataset written from :func:`synthetic_scenes` (read-only: copy it to modify)."""
    from dynamicverse import write_dataset

    out = tmp_path_factory.mktemp("dataset")
    write_dataset(synthetic_scenes, out, mode="overwrite")
    return out


def toy_scene(scene_id: str, num_frames: int = 4, height: int = 12, width: int = 16, *, seed: int = 0,
              fail_at: int | None = None, captions: Captions | None = None, quality: float | None = None,
              category: str = "cat", source: str = "toy") -> Scene:
    """A hand-made scene with random content; ``fail_at`` makes frame generation raise there."""
    info = SceneInfo(
        id=scene_id, source=source, num_frames=num_frames, height=height, width=width, fps=10.0,
        modalities=("depth", "instance_mask", "dynamic_mask"),
        objects=[SceneObject(id=1, category=category, frames=list(range(num_frames)), caption=f"a {category}")],
        captions=captions or Captions(),
        provenance=Provenance(package_version="test", modality_sources={"depth": "test"}),
        quality=Quality(score=quality),
    )

    def frames():
        rng = np.random.default_rng(seed)
        for i in range(num_frames):
            if i == fail_at:
                raise RuntimeError(f"synthetic failure at frame {i}")
            mask = np.zeros((height, width), np.uint16)
            mask[2:6, 3:9] = 1
            yield Frame(
                index=i, timestamp=i / 10, rgb=rng.integers(0, 256, (height, width, 3), dtype=np.uint8),
                K=[[20.0, 0, (width - 1) / 2], [0, 20.0, (height - 1) / 2], [0, 0, 1]], cam2world=np.eye(4),
                depth=rng.uniform(0.5, 20, (height, width)).astype(np.float32), instance_mask=mask, dynamic_mask=mask > 0,
            )

    return Scene(info, frames())


def grown_by_appends(root, commits: int):
    """A dataset at ``root`` written by ``commits`` commits of one 2-frame toy scene each
    (``s00``, then appends): one scenes part per commit."""
    from dynamicverse import write_dataset

    write_dataset([toy_scene("s00", num_frames=2, seed=0)], root)
    for n in range(1, commits):
        write_dataset([toy_scene(f"s{n:02d}", num_frames=2, seed=n)], root, mode="append")


def edit_snapshot(root, change) -> None:
    """Rewrite a dataset's newest committed snapshot (and manifest.json, its copy) with
    ``change(snapshot)``, as someone editing the dataset by hand would."""
    import json

    newest = sorted((root / "_versions").glob("*.json"))[-1]
    snapshot = json.loads(newest.read_text())
    change(snapshot)
    for path in (newest, root / "manifest.json"):
        path.write_text(json.dumps(snapshot))
