"""Quality features and scores of a written dataset, and their place in its catalog.

:func:`dataset_features` computes every scene's features from its stored frames, cameras,
depth and dynamic masks; :func:`write_quality` puts scores and features into the ``quality``
field of the scenes catalog (and their producers into each scene's provenance): a new scenes
part committed as the dataset's next version (:mod:`dynamicverse.io.snapshot`), so that
readers see the old catalog or the new one, never a mixture. Users filter on the result with ``open_dataset(path).filter(min_quality=...)``.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence

from dynamicverse.errors import CatalogError
from dynamicverse.filtering.features import FEATURE_NAMES, FEATURES_VERSION, FeatureReport, VideoClip, clip_facts, compute_features, load_clip


def scene_clip(dataset, scene_id: str, max_frames: int) -> VideoClip:
    """The :class:`VideoClip` of a stored scene: ``max_frames`` evenly sampled frames with their
    depth and dynamic masks (when the scene has them) and the cameras of every frame."""
    handle = dataset.scene(scene_id)
    info = handle.info
    K, cam2world, _ = handle.cameras()
    wanted = tuple(m for m in ("depth", "dynamic_mask") if m in info.modalities)
    frames: dict[int, object] = {}

    def frame(t: int):
        if t not in frames:
            frames.clear()
            frames[t] = handle.frame(t, modalities=wanted)
        return frames[t]

    return load_clip(
        info.num_frames,
        lambda t: frame(t).rgb,
        max_frames=max_frames,
        cam2world=cam2world,
        K=K,
        load_depth=(lambda t: frame(t).depth) if "depth" in wanted else None,
        load_dynamic_mask=(lambda t: frame(t).dynamic_mask) if "dynamic_mask" in wanted else None,
        **clip_facts(info.provenance.modality_sources),
    )


def iter_scene_features(dataset, *, names: Sequence[str] = FEATURE_NAMES, max_frames: int = 32, flow_model=None, progress: bool = False):
    """Yield ``(scene id, FeatureReport)`` for every scene of an open
    :class:`~dynamicverse.io.reader.Dataset`, in catalog order."""
    scene_ids = dataset.scene_ids
    if progress:
        from tqdm import tqdm

        scene_ids = tqdm(scene_ids, desc="quality features", unit="scene")
    for scene_id in scene_ids:
        yield scene_id, compute_features(scene_clip(dataset, scene_id, max_frames), names, flow_model=flow_model)


def dataset_features(path: str | os.PathLike, **options) -> dict[str, FeatureReport]:
    """{scene id: :class:`FeatureReport`} of every scene of the dataset at ``path`` (options of
    :func:`iter_scene_features`)."""
    from dynamicverse.io.reader import open_dataset

    return dict(iter_scene_features(open_dataset(path), **options))


def quality_sources(report: FeatureReport, model_name: str | None) -> dict[str, str]:
    """Provenance entries of a scene's quality: ``quality.features`` (the definitions' version),
    ``quality.features.<name>`` (how each was computed, or ``unavailable: <why>``) and
    ``quality.score`` (the model)."""
    sources = {"quality.features": f"dynamicverse.filtering.features:v{FEATURES_VERSION}"}
    sources.update({f"quality.features.{name}": method for name, method in report.methods.items()})
    sources.update({f"quality.features.{name}": f"unavailable: {why}" for name, why in report.missing.items()})
    if model_name is not None:
        sources["quality.score"] = model_name
    return sources


def write_quality(path: str | os.PathLike, updates: dict[str, tuple[float | None, dict[str, float], dict[str, str]]]) -> None:
    """Set the quality of scenes of the local dataset at ``path``.

    Args:
        updates: {scene id: (score in [0, 5] or None, {feature: value}, {provenance key: producer})};
            the scene's quality is replaced, its provenance entries ``quality.*`` replaced by
            the given ones. Scenes not named keep theirs.

    Raises:
        CatalogError: the dataset is not a local directory, or ``updates`` names scenes it lacks.
    """
    import pyarrow as pa

    from dynamicverse.io import fs, layout
    from dynamicverse.io import snapshot as snapshots
    from dynamicverse.io.catalog import write_scenes_part
    from dynamicverse.io.reader import open_dataset
    from dynamicverse.schemas import Quality
    from dynamicverse.schemas.arrow import SCENES_SCHEMA, scene_info_from_row, scene_info_to_row

    root = os.fspath(path)
    if fs.is_url(root):
        raise CatalogError("quality can only be written into a local dataset directory", file=root)
    with snapshots.DatasetLock(root, "filter score"):
        dataset = open_dataset(root, review=False)  # the catalog as stored; a review stays listed beside it
        unknown = sorted(set(updates) - set(dataset.scene_ids))
        if unknown:
            raise CatalogError(f"no scenes {unknown[:5]} in the catalog", file=os.path.join(root, layout.MANIFEST))
        rows = []
        for row in dataset.scenes.to_pylist():
            if row["scene_id"] in updates:
                info = scene_info_from_row(row)
                score, features, sources = updates[row["scene_id"]]
                info.quality = Quality(score=None if score is None else float(score), features=dict(features))
                kept = {k: v for k, v in info.provenance.modality_sources.items() if not k.startswith("quality.")}
                info.provenance.modality_sources = {**kept, **sources}
                row = scene_info_to_row(info)
            rows.append(row)

        def with_scenes(snapshot: dict, version: int) -> dict:
            snapshot["catalog"]["scenes"] = [write_scenes_part(pa.Table.from_pylist(rows, schema=SCENES_SCHEMA), root, version)]
            return snapshot

        snapshots.commit_change(root, "filter score", with_scenes)


def score_dataset(
    path: str | os.PathLike,
    model=None,
    *,
    max_frames: int = 32,
    flow_model=None,
    progress: bool = False,
    on_scene: Callable[[str, float | None, FeatureReport], None] | None = None,
) -> dict[str, tuple[float | None, FeatureReport]]:
    """Compute every scene's features, score them with ``model`` (a
    :class:`~dynamicverse.filtering.model.QualityModel`, or None: score None) and write both
    into the catalog (:func:`write_quality`).

    Args:
        on_scene: called with (scene id, score, report) as each scene is done.

    Returns:
        {scene id: (score, report)}.
    """
    from dynamicverse.io.reader import open_dataset

    names = FEATURE_NAMES if model is None else model.features
    results: dict[str, tuple[float | None, FeatureReport]] = {}
    for scene_id, report in iter_scene_features(open_dataset(path), names=names, max_frames=max_frames, flow_model=flow_model, progress=progress):
        score = None if model is None else float(model.predict([report.values])[0])
        results[scene_id] = (score, report)
        if on_scene is not None:
            on_scene(scene_id, score, report)
    model_name = None if model is None else model.name
    write_quality(path, {sid: (score, report.values, quality_sources(report, model_name)) for sid, (score, report) in results.items()})
    return results
