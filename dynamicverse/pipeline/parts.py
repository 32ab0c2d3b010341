"""One scene of a build, in a worker: its stages run (or loaded from the cache) and the scene
written into a part of its own, a complete one-scene dataset under ``OUT/.dynamicverse/parts/<scene>/``.

A part is written under a temporary name and renamed when complete, with ``part.json``
holding the key it was built with (the last stage's cache key), so a build resumed after
any interruption keeps exactly the parts whose key still matches. :func:`run_scene` is what
every executor runs (:mod:`dynamicverse.pipeline.executors`); it passes one
:class:`~dynamicverse.pipeline.artefacts.SceneView` of the scene to every stage (so a frame one
stage decodes and keeps is not decoded again by the next), catches the scene's errors and
describes them in its :class:`SceneOutcome`.
"""

from __future__ import annotations

import json
import os
import shutil
import time
import traceback
import uuid
import warnings
from dataclasses import dataclass, field

from dynamicverse.io.atomic import write_bytes_atomic
from dynamicverse.io.records import exclusion_row, failure_row
from dynamicverse.pipeline.artefacts import EXCLUDED, PER_FRAME, SceneView
from dynamicverse.pipeline.cache import STATE_DIR, SceneCache

PARTS = "parts"
PART_INFO = "part.json"


@dataclass
class SceneJob:
    """Everything a worker needs to build one scene (picklable)."""

    builder: object
    scene_id: str
    stages: list
    keys: dict[str, str]
    """Stage name -> cache key; the last stage's key is the part's."""
    out: str


@dataclass
class SceneOutcome:
    """What building one scene did."""

    scene_id: str
    frames: int = 0
    """Frames written to the part."""
    bytes: int = 0
    """Bytes of the part's shards."""
    seconds: dict[str, float] = field(default_factory=dict)
    """Seconds per stage (and ``"load"``), cached stages included."""
    ran: list[str] = field(default_factory=list)
    """Stages that ran."""
    cached: list[str] = field(default_factory=list)
    """Stages whose outputs came from the cache."""
    warnings: list[str] = field(default_factory=list)
    """Warnings of the scene's stages (also those of cached runs)."""
    failure: dict | None = None
    """A ``failures.parquet`` row (:func:`~dynamicverse.io.records.failure_row`) when the scene failed."""
    excluded: dict | None = None
    """An ``excluded.parquet`` row when a stage left the scene out (e.g. the quality filter)."""


def run_scene(job: SceneJob, on_stage=None) -> SceneOutcome:
    """Build one scene into its part; failures are caught and described in the outcome.

    Every stage runs on one :class:`~dynamicverse.pipeline.artefacts.SceneView` of the scene,
    whose ``artefacts`` gain each stage's outputs (run or loaded from the cache); a per-frame
    artefact releases what the view held of the source's. ``on_stage(name)`` is called after
    each stage (for progress in this process).
    """
    outcome = SceneOutcome(job.scene_id)
    current = "load"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            tick = time.perf_counter()
            scene = job.builder.load_scene(job.scene_id)
            outcome.seconds["load"] = time.perf_counter() - tick
            outcome.warnings.extend(f"scene {job.scene_id}: load: {message}" for message in _messages(caught))
            cache = SceneCache(job.out, job.scene_id)
            artefacts: dict = {}
            view = SceneView(scene, artefacts)
            for stage in job.stages:
                current, tick, seen = stage.name, time.perf_counter(), len(caught)
                key = job.keys[stage.name]
                stored = cache.load(stage.name, key) if stage.cacheable else None
                if stored is None:
                    new = stage.run(view)
                    undeclared = sorted(set(new) - set(stage.outputs))
                    if undeclared:
                        raise ValueError(f"stage {stage.name!r} returned {undeclared}, which are not among its outputs {stage.outputs}")
                    if not stage.cacheable:
                        outcome.frames, outcome.bytes = _write_part(job, new["scene"], stage.config)
                    stage_warnings = _messages(caught[seen:])
                    if stage.cacheable:
                        cache.save(stage.name, key, new, stage_warnings)
                    outcome.ran.append(stage.name)
                else:
                    new, stage_warnings = stored
                    outcome.cached.append(stage.name)
                outcome.warnings.extend(f"scene {job.scene_id}: {stage.name}: {message}" for message in stage_warnings)
                artefacts.update(new)
                view.release(*(name for name in new if name in PER_FRAME))
                outcome.seconds[stage.name] = time.perf_counter() - tick
                if on_stage is not None:
                    on_stage(stage.name)
                if new.get(EXCLUDED):
                    outcome.excluded = exclusion_row(job.scene_id, stage.name, new[EXCLUDED])
                    break
        except Exception as err:
            outcome.failure = failure_row(job.scene_id, current, err, traceback.format_exc())
    return outcome


def _messages(caught) -> list[str]:
    """The texts of recorded warnings, leaving out libraries' deprecation notices."""
    return [str(w.message) for w in caught if not issubclass(w.category, (DeprecationWarning, PendingDeprecationWarning, FutureWarning))]


def part_dir(out: str, scene_id: str) -> str:
    """Folder of a scene's complete part."""
    return os.path.join(out, STATE_DIR, PARTS, scene_id)


def part_key(out: str, scene_id: str) -> str | None:
    """The key a complete part was built with, or None if the scene has no complete part."""
    try:
        with open(os.path.join(part_dir(out, scene_id), PART_INFO), encoding="utf-8") as f:
            return json.load(f)["key"]
    except (FileNotFoundError, json.JSONDecodeError, KeyError):
        return None


def remove_unfinished_parts(out: str) -> None:
    """Remove what an interrupted run left of parts it was writing (their temporary folders)."""
    parts = os.path.join(out, STATE_DIR, PARTS)
    os.makedirs(parts, exist_ok=True)
    for name in os.listdir(parts):
        if name.startswith("."):
            shutil.rmtree(os.path.join(parts, name), ignore_errors=True)


def _write_part(job: SceneJob, scene, write_config) -> tuple[int, int]:
    """Stream ``scene`` into its part: a temporary folder renamed when complete. Returns (frames, bytes)."""
    from dynamicverse.io.writer import write_dataset

    final = part_dir(job.out, job.scene_id)
    tmp = os.path.join(os.path.dirname(final), f".{job.scene_id}.tmp-{uuid.uuid4().hex[:8]}")
    try:
        report = write_dataset([scene], tmp, rgb_format=write_config.rgb_format, jpeg_quality=write_config.jpeg_quality,
                               max_shard_bytes=write_config.max_shard_bytes)
        write_json(os.path.join(tmp, PART_INFO), {"scene": job.scene_id, "key": job.keys[job.stages[-1].name]})
        _replace_folder(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return report.frames, report.bytes


def _replace_folder(tmp: str, final: str) -> None:
    """Rename ``tmp`` to ``final``, moving an existing ``final`` out of the way first."""
    old = None
    if os.path.exists(final):
        old = os.path.join(os.path.dirname(final), f".{os.path.basename(final)}.old-{uuid.uuid4().hex[:8]}")
        os.rename(final, old)
    os.rename(tmp, final)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def write_json(path: str, value: dict) -> None:
    """Write ``value`` as indented JSON with sorted keys, atomically (``part.json``, ``build.json``)."""
    write_bytes_atomic(path, (json.dumps(value, indent=2, sort_keys=True, default=str) + "\n").encode())
