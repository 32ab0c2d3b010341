"""Run the pipeline over a source: each scene into a part of its own, then one dataset.

Layout of a build's output directory ``OUT``::

    shard-*.tar, frames.parquet, scenes.parquet, manifest.json   the dataset (docs/format.md)
    failures.parquet       scenes that failed: scene, stage, error, message, traceback, time
    excluded.parquet       scenes a stage left out (the quality filter): scene, stage, reasons, time
    .dynamicverse/
        build.json         what was built: source, root, options, node, config hash, write config
        cache/<scene>/<stage>-<key>.npz   stage outputs (dynamicverse.pipeline.cache)
        parts/<scene>/     one complete single-scene dataset per scene (+ part.json: its key)

A scene is built by a worker (this process, a "spawn" process pool, or a Ray task): it loads
the scene, runs the stages (loading cached outputs where the keys match), and writes the
part under a temporary name that is renamed when complete. The dataset is then assembled
from the complete parts in sorted scene order by copying their encoded members, so the same
scenes give the same bytes however the work was split, parallelised or interrupted. Nothing
is visible under a final name before it is complete: a build killed at any moment and
resumed gives the dataset of an uninterrupted build. See docs/pipeline.md.
"""

from __future__ import annotations

import json
import os
import shutil
import time
import traceback
import uuid
import warnings
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone

from dynamicverse.errors import CatalogError, DatasetExistsError, SchemaError
from dynamicverse.io import layout
from dynamicverse.io.atomic import write_bytes_atomic, write_parquet_atomic
from dynamicverse.pipeline.cache import STATE_DIR, SceneCache, source_key, stage_keys
from dynamicverse.pipeline.artefacts import EXCLUDED

#: Executors of :func:`build`.
EXECUTORS = ("local", "ray")
#: The failures table at the root of a build's output.
FAILURES = "failures.parquet"
#: The table of scenes a stage left out of the dataset (:data:`~dynamicverse.pipeline.stages.EXCLUDED`).
EXCLUSIONS = "excluded.parquet"
PARTS = "parts"
PART_INFO = "part.json"
BUILD_INFO = "build.json"
_ASSEMBLY = "assembly"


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
    """A :data:`FAILURES` row when the scene failed."""
    excluded: dict | None = None
    """An :data:`EXCLUSIONS` row when a stage left the scene out (e.g. the quality filter)."""


@dataclass
class BuildReport:
    """What :func:`build` or :func:`merge` produced."""

    out: str
    """The output directory."""
    scenes: int = 0
    """Scenes in the dataset."""
    frames: int = 0
    """Frames in the dataset."""
    bytes: int = 0
    """Bytes of the dataset's shards."""
    built: int = 0
    """Scenes built (or tried) by this run."""
    reused: int = 0
    """Scenes whose complete part came from an earlier run."""
    failed: list[dict] = field(default_factory=list)
    """Failures of this build's scenes (rows of ``failures.parquet``), by scene id."""
    excluded: list[dict] = field(default_factory=list)
    """Scenes a stage left out (rows of ``excluded.parquet``: scene, stage, reasons, time), by scene id."""
    stage_runs: dict[str, int] = field(default_factory=dict)
    """Stage -> scenes it ran for in this run."""
    stage_cached: dict[str, int] = field(default_factory=dict)
    """Stage -> scenes whose outputs of it came from the cache."""
    stage_seconds: dict[str, float] = field(default_factory=dict)
    """Stage (and ``"load"``, ``"assemble"``) -> seconds, summed over scenes."""
    warnings: list[str] = field(default_factory=list)
    """Warnings of the scenes built."""
    seconds: float = 0.0
    """Wall-clock seconds of the whole run."""

    def add(self, outcome: SceneOutcome) -> None:
        """Count one scene's outcome."""
        self.built += 1
        for name in outcome.ran:
            self.stage_runs[name] = self.stage_runs.get(name, 0) + 1
        for name in outcome.cached:
            self.stage_cached[name] = self.stage_cached.get(name, 0) + 1
        for name, seconds in outcome.seconds.items():
            self.stage_seconds[name] = self.stage_seconds.get(name, 0.0) + seconds
        self.warnings.extend(outcome.warnings)

    def summary(self) -> str:
        """A few lines for people: counts, sizes, seconds per stage, failures."""
        lines = [
            f"{self.out}: {self.scenes} scenes, {self.frames} frames, {self.bytes / 1e6:.1f} MB "
            f"({self.built} built, {self.reused} reused, {len(self.failed)} failed) in {self.seconds:.1f} s"
        ]
        if self.stage_seconds:
            lines.append("seconds per stage: " + ", ".join(f"{name} {s:.1f}" for name, s in self.stage_seconds.items()))
        if self.stage_runs or self.stage_cached:
            names = dict.fromkeys([*self.stage_runs, *self.stage_cached])
            lines.append("stage runs (cached): " + ", ".join(f"{n} {self.stage_runs.get(n, 0)} ({self.stage_cached.get(n, 0)})" for n in names))
        if self.warnings:
            lines.append(f"{len(self.warnings)} warning(s), first: {self.warnings[0]}")
        if self.excluded:
            lines.append(f"{len(self.excluded)} scene(s) left out (see {os.path.join(self.out, EXCLUSIONS)}), first: "
                         f"{self.excluded[0]['scene']} at {self.excluded[0]['stage']}: {'; '.join(self.excluded[0]['reasons'])}")
        for row in self.failed[:10]:
            lines.append(f"failed: {row['scene']} at {row['stage']}: {row['error']}: {row['message']}")
        if len(self.failed) > 10:
            lines.append(f"... and {len(self.failed) - 10} more (see {os.path.join(self.out, FAILURES)})")
        return "\n".join(lines)


# -- building ---------------------------------------------------------------------------


def build(
    source: str,
    root: str | os.PathLike,
    out: str | os.PathLike,
    *,
    config=None,
    workers: int = 1,
    executor: str = "local",
    resume: bool = False,
    retry_failed: bool = False,
    num_nodes: int = 1,
    node_rank: int = 0,
    builder_options: dict | None = None,
    progress: bool = True,
) -> BuildReport:
    """Build the dataset of source ``source`` (a builder name) at ``root`` into ``out``.

    Args:
        config: a :class:`~dynamicverse.pipeline.config.PipelineConfig`, a dict of sections,
            a TOML/YAML file, or None for the defaults.
        workers: scenes built at once (``executor="local"``: 1 in this process, more in a
            "spawn" process pool; ``"ray"``: the size of a local Ray instance).
        executor: ``"local"`` or ``"ray"`` (Ray tasks; joins the cluster at ``RAY_ADDRESS``
            when that is set, else uses the running or a new local instance).
        resume: continue or update a build in a non-empty ``out``: complete parts whose key
            matches are kept, cached stages are reused, recorded failures are skipped.
        retry_failed: build only the scenes in ``out/failures.parquet`` again (implies resume).
        num_nodes, node_rank: array jobs: this node builds the sorted scene ids
            ``[node_rank::num_nodes]`` into its own ``out``; :func:`merge` joins the outputs.
        builder_options: keyword options of the builder.
        progress: show a progress bar per stage.

    Returns:
        A :class:`BuildReport`. A scene that fails is recorded and the build goes on.

    Raises:
        DatasetExistsError: ``out`` is not empty and neither ``resume`` nor ``retry_failed`` is set.
    """
    from dynamicverse.builders import get_builder
    from dynamicverse.pipeline.config import as_pipeline_config
    from dynamicverse.pipeline.stages import default_graph

    start = time.perf_counter()
    if executor not in EXECUTORS:
        raise ValueError(f"executor must be one of {EXECUTORS}, got {executor!r}")
    if workers < 1 or num_nodes < 1 or not 0 <= node_rank < num_nodes:
        raise ValueError(f"expected workers >= 1 and 0 <= node_rank < num_nodes, got {workers}, {node_rank}, {num_nodes}")
    config = as_pipeline_config(config)
    stages = default_graph(config)
    builder = get_builder(source)(root, **(builder_options or {}))
    out = os.fspath(out)
    _prepare_output(out, resume=resume or retry_failed)
    _write_json(os.path.join(out, STATE_DIR, BUILD_INFO), {
        "source": source, "root": os.path.abspath(root), "builder_options": builder.options, "num_nodes": num_nodes,
        "node_rank": node_rank, "pipeline_config_hash": stages[-1].pipeline_config_hash, "write": asdict(config.write),
    })
    selection = partition(builder.scene_ids(), num_nodes, node_rank)
    keys = {scene_id: stage_keys(stages, source_key(builder, scene_id)) for scene_id in selection}
    failures = read_failures(out)
    excluded = read_exclusions(out)
    complete = {s for s in selection if _part_key(out, s) == keys[s][stages[-1].name]}
    if retry_failed:
        todo = [s for s in selection if s in failures]
    else:
        todo = [s for s in selection if s not in complete and s not in failures]
    report = BuildReport(out=out, reused=len(complete - set(todo)))
    jobs = [SceneJob(builder, s, stages, keys[s], out) for s in todo]
    bars = _StageBars([stage.name for stage in stages], len(jobs), progress)
    live = executor == "local" and workers == 1
    try:
        for outcome in _execute(jobs, workers, executor, bars.advance if live else None):
            report.add(outcome)
            bars.scene_done(outcome, live)
            for message in outcome.warnings:
                warnings.warn(message, stacklevel=2)
            if outcome.failure is not None:
                failures[outcome.scene_id] = outcome.failure
                write_failures(out, failures)
            elif failures.pop(outcome.scene_id, None) is not None:
                write_failures(out, failures)
            if outcome.excluded is not None or excluded.pop(outcome.scene_id, None) is not None:
                if outcome.excluded is not None:
                    excluded[outcome.scene_id] = outcome.excluded
                write_exclusions(out, excluded)
    finally:
        bars.close()
    tick = time.perf_counter()
    parts = [(s, part_dir(out, s)) for s in selection if _part_key(out, s) == keys[s][stages[-1].name]]
    written = assemble(out, parts, rgb_format=config.write.rgb_format, max_shard_bytes=config.write.max_shard_bytes)
    report.stage_seconds["assemble"] = time.perf_counter() - tick
    report.scenes, report.frames, report.bytes = written.scenes, written.frames, written.bytes
    report.failed = [failures[s] for s in selection if s in failures]
    report.excluded = [excluded[s] for s in selection if s in excluded]
    report.seconds = time.perf_counter() - start
    return report


def partition(scene_ids, num_nodes: int, node_rank: int) -> list[str]:
    """The sorted scene ids of node ``node_rank`` of ``num_nodes`` (round-robin)."""
    return sorted(scene_ids)[node_rank::num_nodes]


def part_dir(out: str, scene_id: str) -> str:
    """Folder of a scene's complete part."""
    return os.path.join(out, STATE_DIR, PARTS, scene_id)


def _part_key(out: str, scene_id: str) -> str | None:
    """The key a complete part was built with, or None if the scene has no complete part."""
    try:
        with open(os.path.join(part_dir(out, scene_id), PART_INFO), encoding="utf-8") as f:
            return json.load(f)["key"]
    except (FileNotFoundError, json.JSONDecodeError, KeyError):
        return None


def _prepare_output(out: str, *, resume: bool) -> None:
    """Refuse a non-empty ``out`` unless resuming; remove what an interrupted run left half-done."""
    if os.path.isdir(out) and os.listdir(out) and not resume:
        raise DatasetExistsError("output directory is not empty; pass resume=True (--resume) to continue or update the build there", file=out)
    parts = os.path.join(out, STATE_DIR, PARTS)
    os.makedirs(parts, exist_ok=True)
    for name in os.listdir(parts):
        if name.startswith("."):
            shutil.rmtree(os.path.join(parts, name), ignore_errors=True)
    shutil.rmtree(os.path.join(out, STATE_DIR, _ASSEMBLY), ignore_errors=True)


# -- one scene, in a worker ----------------------------------------------------------------


def run_scene(job: SceneJob, on_stage=None) -> SceneOutcome:
    """Build one scene into its part; failures are caught and described in the outcome.

    ``on_stage(name)`` is called after each stage (for progress in this process).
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
            for stage in job.stages:
                current, tick, seen = stage.name, time.perf_counter(), len(caught)
                key = job.keys[stage.name]
                stored = cache.load(stage.name, key) if stage.cacheable else None
                if stored is None:
                    new = stage.run(scene, artefacts)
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
                outcome.seconds[stage.name] = time.perf_counter() - tick
                if on_stage is not None:
                    on_stage(stage.name)
                if new.get(EXCLUDED):
                    outcome.excluded = {"scene": job.scene_id, "stage": stage.name, "reasons": list(new[EXCLUDED]),
                                        "time": datetime.now(timezone.utc)}
                    break
        except Exception as err:
            outcome.failure = failure_row(job.scene_id, current, err, traceback.format_exc())
    return outcome


def _messages(caught) -> list[str]:
    """The texts of recorded warnings, leaving out libraries' deprecation notices."""
    return [str(w.message) for w in caught if not issubclass(w.category, (DeprecationWarning, PendingDeprecationWarning, FutureWarning))]


def failure_row(scene_id: str, stage: str, err: BaseException, trace: str) -> dict:
    """A row of the failures table."""
    return {"scene": scene_id, "stage": stage, "error": type(err).__name__, "message": str(err), "traceback": trace,
            "time": datetime.now(timezone.utc)}


def _write_part(job: SceneJob, scene, write_config) -> tuple[int, int]:
    """Stream ``scene`` into its part: a temporary folder renamed when complete. Returns (frames, bytes)."""
    from dynamicverse.io.writer import write_dataset

    final = part_dir(job.out, job.scene_id)
    tmp = os.path.join(os.path.dirname(final), f".{job.scene_id}.tmp-{uuid.uuid4().hex[:8]}")
    try:
        report = write_dataset([scene], tmp, rgb_format=write_config.rgb_format, jpeg_quality=write_config.jpeg_quality,
                               max_shard_bytes=write_config.max_shard_bytes)
        _write_json(os.path.join(tmp, PART_INFO), {"scene": job.scene_id, "key": job.keys[job.stages[-1].name]})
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


# -- executors --------------------------------------------------------------------------


def _execute(jobs: list[SceneJob], workers: int, executor: str, on_stage):
    """Yield each job's :class:`SceneOutcome` as it completes."""
    if executor == "ray":
        yield from _execute_ray(jobs, workers)
    elif workers == 1:
        for job in jobs:
            yield run_scene(job, on_stage)
    else:
        yield from _execute_processes(jobs, workers)


def _execute_processes(jobs: list[SceneJob], workers: int):
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {pool.submit(run_scene, job): job for job in jobs}
        for future in as_completed(futures):
            try:
                yield future.result()
            except Exception as err:  # the worker process died (e.g. killed for memory)
                yield _lost(futures[future], err)


def _execute_ray(jobs: list[SceneJob], workers: int):
    """One Ray task per scene, asking for the most GPUs any of its stages needs."""
    import ray

    started = not ray.is_initialized()
    if started:
        if os.environ.get("RAY_ADDRESS"):
            ray.init(address="auto")
        else:
            ray.init(num_cpus=workers, include_dashboard=False)
    try:
        task = ray.remote(run_scene)
        refs = {task.options(num_cpus=1, num_gpus=max(s.num_gpus for s in job.stages)).remote(job): job for job in jobs}
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            try:
                yield ray.get(done[0])
            except Exception as err:  # the worker died
                yield _lost(refs[done[0]], err)
    finally:
        if started:
            ray.shutdown()


def _lost(job: SceneJob, err: BaseException) -> SceneOutcome:
    outcome = SceneOutcome(job.scene_id)
    outcome.failure = failure_row(job.scene_id, "worker", err, "".join(traceback.format_exception(err)))
    return outcome


class _StageBars:
    """One tqdm bar per stage counting scenes through it (the last one shows failures)."""

    def __init__(self, names: list[str], total: int, enabled: bool) -> None:
        from tqdm import tqdm

        self.bars = {name: tqdm(total=total, desc=f"{name:<12}", unit="scene", position=i, disable=not enabled or not total)
                     for i, name in enumerate(names)}
        self.failed = 0

    def advance(self, name: str) -> None:
        self.bars[name].update(1)

    def scene_done(self, outcome: SceneOutcome, live: bool) -> None:
        if not live:
            for name in [*outcome.cached, *outcome.ran]:
                self.advance(name)
        if outcome.failure is not None:
            self.failed += 1
            list(self.bars.values())[-1].set_postfix(failed=self.failed)

    def close(self) -> None:
        for bar in self.bars.values():
            bar.close()


# -- failures table ---------------------------------------------------------------------


def _failures_schema():
    import pyarrow as pa

    return pa.schema([("scene", pa.string()), ("stage", pa.string()), ("error", pa.string()), ("message", pa.string()),
                      ("traceback", pa.string()), ("time", pa.timestamp("us", tz="UTC"))])


def _exclusions_schema():
    import pyarrow as pa

    return pa.schema([("scene", pa.string()), ("stage", pa.string()), ("reasons", pa.list_(pa.string())),
                      ("time", pa.timestamp("us", tz="UTC"))])


def _read_scene_table(out: str, name: str) -> dict[str, dict]:
    """Scene id -> row of the per-scene table ``out/name`` (empty if there is none)."""
    import pyarrow.parquet as pq

    path = os.path.join(out, name)
    return {row["scene"]: row for row in pq.read_table(path).to_pylist()} if os.path.exists(path) else {}


def _write_scene_table(out: str, name: str, rows: dict[str, dict], schema) -> None:
    """Write a per-scene table sorted by scene id (atomically), or remove it when empty."""
    import pyarrow as pa

    path = os.path.join(out, name)
    if not rows:
        if os.path.exists(path):
            os.remove(path)
        return
    write_parquet_atomic(pa.Table.from_pylist([rows[s] for s in sorted(rows)], schema=schema), path)


def read_failures(out: str) -> dict[str, dict]:
    """Scene id -> row of ``out/failures.parquet`` (empty if there is none)."""
    return _read_scene_table(out, FAILURES)


def write_failures(out: str, failures: dict[str, dict]) -> None:
    """Write the failures table sorted by scene id (atomically), or remove it when empty."""
    _write_scene_table(out, FAILURES, failures, _failures_schema())


def read_exclusions(out: str) -> dict[str, dict]:
    """Scene id -> row of ``out/excluded.parquet`` (empty if there is none)."""
    return _read_scene_table(out, EXCLUSIONS)


def write_exclusions(out: str, excluded: dict[str, dict]) -> None:
    """Write the exclusions table sorted by scene id (atomically), or remove it when empty."""
    _write_scene_table(out, EXCLUSIONS, excluded, _exclusions_schema())


# -- the dataset from parts; merging nodes ----------------------------------------------------


def assemble(out: str, scenes, *, rgb_format: str, max_shard_bytes: int):
    """Write the given ``(scene_id, dataset or its folder)`` pairs, in order, as ``out``'s dataset.

    Members are copied as stored (:meth:`~dynamicverse.io.writer.ShardWriter.copy_scene`) into
    a staging folder, which is then installed: the old manifest goes first and the new one
    comes last, so readers see the old dataset, none, or the new one. Returns the
    :class:`~dynamicverse.io.writer.WriteReport`.
    """
    from dynamicverse.io.writer import ShardWriter

    staging = os.path.join(out, STATE_DIR, _ASSEMBLY)
    shutil.rmtree(staging, ignore_errors=True)
    with ShardWriter(staging, rgb_format=rgb_format, max_shard_bytes=max_shard_bytes) as writer:
        for scene_id, dataset in scenes:
            writer.copy_scene(_as_dataset(dataset), scene_id)
    _install(staging, out)
    return writer.report


def _as_dataset(dataset_or_folder):
    """An opened :class:`~dynamicverse.io.reader.Dataset` (opening a folder), as stored: merging and
    copying take the catalog as written, not a human review of it (whose rejected objects would
    no longer match the copied masks)."""
    from dynamicverse.io.reader import Dataset, open_dataset

    return dataset_or_folder if isinstance(dataset_or_folder, Dataset) else open_dataset(dataset_or_folder, review=False)


def _install(staging: str, out: str) -> None:
    """Move a staged dataset's files into ``out``, manifest last, removing shards it no longer has."""
    names = os.listdir(staging)
    manifest = os.path.join(out, layout.MANIFEST)
    if os.path.exists(manifest):
        os.remove(manifest)
    for name in os.listdir(out):
        if name.startswith("shard-") and name not in names:
            os.remove(os.path.join(out, name))
    for name in sorted(names):
        if name != layout.MANIFEST:
            os.replace(os.path.join(staging, name), os.path.join(out, name))
    os.replace(os.path.join(staging, layout.MANIFEST), manifest)
    os.rmdir(staging)


def merge(outs, out: str | os.PathLike, *, max_shard_bytes: int | None = None) -> BuildReport:
    """Join the outputs of array-job nodes (or any datasets) into one dataset at ``out``.

    Each input is a finished dataset (its scenes are copied), or a build output without one
    (a node stopped before assembling: its complete parts are copied). Scenes are written in
    sorted id order, so merging the nodes of a build gives the bytes of a single-node build.
    Failures tables are joined. ``max_shard_bytes`` defaults to the one the inputs were
    built with (``.dynamicverse/build.json``).

    Raises:
        SchemaError: two inputs hold the same scene id.
        CatalogError: an input is neither a dataset nor a build output.
        DatasetExistsError: ``out`` is not empty.
    """
    from dynamicverse.io.writer import DEFAULT_MAX_SHARD_BYTES

    start = time.perf_counter()
    out = os.fspath(out)
    if os.path.isdir(out) and os.listdir(out):
        raise DatasetExistsError("output directory is not empty", file=out)
    inputs = [os.fspath(path) for path in outs]
    scenes: dict[str, tuple[str, object]] = {}
    for path in inputs:
        for scene_id, dataset in _scenes_of(path):
            if scene_id in scenes:
                raise SchemaError(f"scene id {scene_id!r} is in both {scenes[scene_id][0]} and {path}; merged outputs must hold different scenes",
                                  scene=scene_id, field="id")
            scenes[scene_id] = (path, dataset)
    ordered = [(s, scenes[s][1]) for s in sorted(scenes)]
    if max_shard_bytes is None:
        max_shard_bytes = _built_write_option(inputs, "max_shard_bytes", DEFAULT_MAX_SHARD_BYTES)
    rgb_format = _as_dataset(ordered[0][1]).manifest["rgb_format"] if ordered else "jpg"
    os.makedirs(os.path.join(out, STATE_DIR), exist_ok=True)
    written = assemble(out, ordered, rgb_format=rgb_format, max_shard_bytes=max_shard_bytes)
    failures = {scene: row for path in inputs for scene, row in read_failures(path).items() if scene not in scenes}
    write_failures(out, failures)
    excluded = {scene: row for path in inputs for scene, row in read_exclusions(path).items() if scene not in scenes}
    write_exclusions(out, excluded)
    return BuildReport(out=out, scenes=written.scenes, frames=written.frames, bytes=written.bytes,
                       failed=[failures[s] for s in sorted(failures)], excluded=[excluded[s] for s in sorted(excluded)],
                       seconds=time.perf_counter() - start)


def _scenes_of(path: str) -> list[tuple[str, object]]:
    """``(scene_id, dataset or part folder)`` of one merge input."""
    from dynamicverse.io.reader import open_dataset

    if os.path.exists(os.path.join(path, layout.MANIFEST)):
        dataset = open_dataset(path, review=False)  # as stored (see _as_dataset)
        return [(scene_id, dataset) for scene_id in dataset.scene_ids]
    parts = os.path.join(path, STATE_DIR, PARTS)
    if not os.path.isdir(parts):
        raise CatalogError("neither a dataset (manifest.json) nor a build output (.dynamicverse/parts)", file=path)
    return [(name, os.path.join(parts, name)) for name in sorted(os.listdir(parts))
            if not name.startswith(".") and os.path.exists(os.path.join(parts, name, PART_INFO))]


def _built_write_option(inputs: list[str], name: str, default):
    """A write option the inputs were built with (from their build.json), the same for all; else ``default``."""
    values = set()
    for path in inputs:
        try:
            with open(os.path.join(path, STATE_DIR, BUILD_INFO), encoding="utf-8") as f:
                values.add(json.load(f)["write"][name])
        except (FileNotFoundError, json.JSONDecodeError, KeyError):
            continue
    if len(values) > 1:
        raise SchemaError(f"the inputs were built with different write.{name} values {sorted(values)}; pass it explicitly", field=name)
    return values.pop() if values else default


def _write_json(path: str, value: dict) -> None:
    write_bytes_atomic(path, (json.dumps(value, indent=2, sort_keys=True, default=str) + "\n").encode())
