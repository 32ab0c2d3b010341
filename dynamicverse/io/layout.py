"""File names of a dataset directory (see docs/format.md)."""

from __future__ import annotations

MANIFEST = "manifest.json"
SCENES = "scenes.parquet"
FRAMES = "frames.parquet"
FAILURES = "failures.parquet"
#: Where package 0.1.0 wrote ``write_dataset``'s failures (read, never written: dynamicverse.io.records).
LEGACY_FAILURES = "failures.json"
EXCLUSIONS = "excluded.parquet"
REVIEW = "review.parquet"
FORMAT_NAME = "dynamicverse"


def shard_name(index: int) -> str:
    """``shard-000042.tar``."""
    return f"shard-{index:06d}.tar"


def sample_key(scene_id: str, frame_index: int) -> str:
    """WebDataset key of a frame: ``<scene>/<frame:06d>`` (scene ids hold no dots)."""
    return f"{scene_id}/{frame_index:06d}"
