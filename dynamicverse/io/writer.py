"""Write scenes as size-bounded WebDataset shards plus a catalog, committed as one snapshot.

Layout of a dataset directory (docs/format.md)::

    shard-000000.tar ...              one sample per frame, key "<scene>/<frame:06d>"
    _catalog/frames-000000.arrow ...  each shard's frames: camera, offset and size of each member
    _catalog/scenes-000001.arrow      the scenes a commit added (schemas.arrow.SCENES_SCHEMA)
    _versions/00000000000000000001.json  the snapshot of each version (the commit record)
    manifest.json                     a copy of the newest snapshot
    failures.parquet                  only when scenes failed (on_error="skip"): dynamicverse.io.records

Guarantees: every write (create, append, overwrite) is one transaction: it writes new
immutable files and then commits one snapshot (:mod:`dynamicverse.io.snapshot`), so readers
see the previous version or the new one, never a part, whatever happens to the writer; an
append writes only the new scenes' shards and catalog parts; writers of one directory
exclude each other (:class:`~dynamicverse.io.snapshot.DatasetLock`). The same scenes give
the same bytes; a scene that fails half-way is cut out of the shard it was being written
to; frames are streamed, so a scene's frames never sit in memory together. :meth:`ShardWriter.copy_scene` copies a scene of another dataset with
its members' stored bytes, giving the same bytes as writing that scene from its frames.
"""

from __future__ import annotations

import os
import traceback
import warnings
from collections.abc import Iterable
from dataclasses import dataclass, field

from dynamicverse.errors import DatasetExistsError, DynamicVerseError, RemoteError, SchemaError
from dynamicverse.io import codecs, fs, layout
from dynamicverse.io import snapshot as snapshots
from dynamicverse.io.atomic import link_atomic, publish, tmp_name, write_arrow_atomic
from dynamicverse.io.catalog import write_scenes_part
from dynamicverse.io.records import failure_row, read_failures, write_failures
from dynamicverse.io.tarshard import TarShard, sha256_of
from dynamicverse.schemas import OPTIONAL_FRAME_FIELDS, SCHEMA_VERSION, Frame, Scene

#: Default bound on a shard's size in bytes (a shard closes before it would exceed it).
DEFAULT_MAX_SHARD_BYTES = 256 * 1024 * 1024
_MODES = ("create", "overwrite", "append")


@dataclass
class _Sample:
    """One frame's encoded members with the camera fields its catalog row records."""

    index: int
    timestamp: float
    K: list[float]
    """9 floats, row-major."""
    cam2world: list[float]
    """16 floats, row-major."""
    members: list[tuple[str, bytes]]
    """(field, encoded bytes) in ``MEMBER_FIELDS`` order."""
    out_of_range: int = 0
    """Valid depths stored as invalid because they lie outside the encodable range."""


@dataclass
class WriteReport:
    """What a write produced."""

    out_dir: str
    """The dataset directory."""
    scenes: int = 0
    """Scenes written by this writer."""
    frames: int = 0
    """Frames written by this writer."""
    bytes: int = 0
    """Bytes of the shards written by this writer."""
    shards: list[str] = field(default_factory=list)
    """Names of the shards written by this writer."""
    failures: list[dict] = field(default_factory=list)
    """Scenes that failed (``on_error="skip"``): rows of ``failures.parquet`` (scene, stage
    ``"write"``, error type, message, traceback, time; :func:`dynamicverse.io.records.failure_row`)."""


class ShardWriter:
    """Streams scenes into shards; :meth:`close` commits them as the dataset's next version.

    Args:
        out_dir: dataset directory, created if missing.
        mode: ``"create"`` refuses a directory holding a dataset or other files;
            ``"overwrite"`` replaces the dataset (its old files are removed only after the new
            version is committed); ``"append"`` adds scenes to an existing dataset (or
            creates one).
        max_shard_bytes: a shard is closed before adding a frame would make it larger
            (a single frame larger than the bound gets a shard of its own).
        rgb_format: ``"jpg"`` (lossy, compact) or ``"png"`` (lossless).
        jpeg_quality: JPEG quality for ``rgb_format="jpg"``.
        progress: show a progress bar per scene.
        lock_timeout: seconds to wait for another writer of the directory to finish; 0 (the
            default) refuses at once with a :class:`~dynamicverse.errors.DatasetLockedError`
            naming that writer.

    The writer holds the directory's lock from construction to :meth:`close` (or the end of
    the ``with`` block). Nothing is visible to readers until :meth:`close` commits.
    """

    def __init__(
        self,
        out_dir: str | os.PathLike,
        *,
        mode: str = "create",
        max_shard_bytes: int = DEFAULT_MAX_SHARD_BYTES,
        rgb_format: str = "jpg",
        jpeg_quality: int = 95,
        progress: bool = False,
        lock_timeout: float = 0.0,
    ) -> None:
        if mode not in _MODES:
            raise ValueError(f"mode must be one of {_MODES}, got {mode!r}")
        if fs.is_url(out_dir):
            raise RemoteError("a ShardWriter writes a local directory: write_dataset(scenes, url) stages and uploads", file=str(out_dir))
        if rgb_format not in ("jpg", "png"):
            raise ValueError(f"rgb_format must be 'jpg' or 'png', got {rgb_format!r}")
        self.out_dir = os.fspath(out_dir)
        self.mode = mode
        self.max_shard_bytes = int(max_shard_bytes)
        self.rgb_format = rgb_format
        self.jpeg_quality = jpeg_quality
        self.progress = progress
        self.report = WriteReport(out_dir=self.out_dir)
        self._parent: dict | None = None
        self._scene_rows: list[dict] = []
        self._frame_rows: dict[str, list[dict]] = {}
        self._shards: list[dict] = []
        self._frame_parts: list[dict] = []
        self._adopted_scenes: list[dict] = []
        self._scene_ids: set[str] = set()
        self._shard: TarShard | None = None
        self._shard_index = 0
        self._pending: list[TarShard] = []
        self._closed = False
        self._lock = snapshots.DatasetLock(self.out_dir, f"write_dataset(mode={mode!r})", timeout=lock_timeout)
        self._lock.__enter__()
        try:
            self._prepare(mode)
        except BaseException:
            self._release()
            raise

    # -- set-up -------------------------------------------------------------------------

    def _prepare(self, mode: str) -> None:
        """Read the version this write builds on (none for create), and number the new shards
        after every shard it references."""
        committed = snapshots.list_versions(self.out_dir)
        if mode == "create":
            # Leftovers of a write that never committed (shards, parts, temporaries) are replaced.
            foreign = snapshots.foreign_entries(self.out_dir)
            if committed or foreign:
                what = "holds a committed dataset" if committed else f"is not empty ({foreign[0]!r} and {len(foreign) - 1} more)"
                raise DatasetExistsError(f"output directory {what}; pass mode='overwrite' or mode='append'", file=self.out_dir)
            return
        if not committed:
            return
        self._parent = snapshots.read_snapshot(self.out_dir)
        shards = self._parent["shards"]
        self._shard_index = 1 + max((layout.shard_index(shard["name"]) for shard in shards), default=-1)
        if mode == "append":
            self._load_existing()

    def _load_existing(self) -> None:
        """An append keeps the parent's shards, catalog parts and review, and its scene ids."""
        from dynamicverse.io.reader import open_dataset

        parent = self._parent
        if parent["rgb_format"] != self.rgb_format:
            raise SchemaError(
                f"cannot append rgb_format={self.rgb_format!r} to a dataset written with {parent['rgb_format']!r}",
                file=self.out_dir,
                field="rgb_format",
            )
        existing = open_dataset(self.out_dir, review=False, version=parent["version"])
        self._scene_ids = set(existing.scene_ids)  # the light columns only: no scene's objects are read

    # -- writing ------------------------------------------------------------------------

    def write_scene(self, scene: Scene) -> None:
        """Write one scene's frames and record its catalog rows.

        On any error the scene's frames are removed from the shards, nothing of it reaches
        the catalog, and the error is raised with the scene (and frame) named.
        """
        info = scene.info
        frames = scene.iter_frames()
        if self.progress:
            from tqdm import tqdm

            frames = tqdm(frames, total=info.num_frames, desc=f"write {info.id}", unit="frame", leave=False)
        self._write_samples(info, (self._encode_sample(frame, info.modalities) for frame in frames))

    def copy_scene(self, dataset, scene_id: str) -> None:
        """Copy scene ``scene_id`` of another dataset (a :class:`~dynamicverse.io.reader.Dataset`)
        with its members' stored bytes: nothing is decoded or re-encoded.

        The result is byte for byte what :meth:`write_scene` gives for the same scene, with
        the same guarantees (a failure leaves nothing of the scene). Both datasets must use
        the same ``rgb_format``.
        """
        if dataset.manifest["rgb_format"] != self.rgb_format:
            raise SchemaError(
                f"cannot copy rgb_format={dataset.manifest['rgb_format']!r} members into a dataset written with {self.rgb_format!r}",
                file=str(dataset.root),
                scene=scene_id,
                field="rgb_format",
            )
        info = dataset.scene_info(scene_id)
        self._write_samples(info, _stored_samples(dataset, info))

    def adopt(self, dataset) -> None:
        """Add every scene of another committed dataset without reading or rewriting its members:
        its shards and catalog parts become this write's files by hard link (copied where the
        file system cannot link), under this dataset's next names, and this write's snapshot
        lists them. What ``merge`` does with finished per-node datasets.

        ``dataset`` is a local :class:`~dynamicverse.io.reader.Dataset` opened as stored, whole
        (not filtered), with per-shard frames parts (a release-0.1 dataset's scenes are copied
        with :meth:`copy_scene` instead). Its review is not carried over (the stored catalog is,
        as :meth:`copy_scene` does). Adopted scenes come first in the catalog: call this before
        writing or copying any scene.

        Raises:
            SchemaError: another ``rgb_format``, a scene id this write already has, or a
                dataset that cannot be adopted whole (filtered, remote, release 0.1).
        """
        root = str(dataset.root)
        if self._scene_rows or self._shard is not None or self._pending:
            raise SchemaError("adopt() must come before any scene is written or copied", file=root)
        if dataset.manifest["rgb_format"] != self.rgb_format:
            raise SchemaError(f"cannot adopt rgb_format={dataset.manifest['rgb_format']!r} shards into a dataset written with {self.rgb_format!r}",
                              file=root, field="rgb_format")
        refusal = adoption_refusal(dataset)
        if refusal:
            raise SchemaError(f"cannot adopt this dataset whole: {refusal}; copy its scenes instead", file=root)
        catalog = dataset.manifest["catalog"]
        duplicate = sorted(self._scene_ids.intersection(dataset.scene_ids))
        if duplicate:
            raise SchemaError(f"scene id {duplicate[0]!r} is already in this write ({len(duplicate)} duplicates)", file=root, scene=duplicate[0], field="id")
        shards = {shard["name"]: shard for shard in dataset.manifest["shards"]}
        for part in catalog["frames"]:
            shard = shards[layout.shard_of_frames_part(part["name"])]
            name = layout.shard_name(self._shard_index)
            self._shard_index += 1
            link_atomic(os.path.join(root, shard["name"]), os.path.join(self.out_dir, name))
            link_atomic(os.path.join(root, part["name"]), os.path.join(self.out_dir, layout.frames_part_name(name)))
            self._shards.append({**shard, "name": name})
            self._frame_parts.append({**part, "name": layout.frames_part_name(name)})
            self.report.shards.append(name)
            self.report.bytes += int(shard["bytes"])
        version = 1 + (self._parent["version"] if self._parent is not None else 0)
        for part in catalog["scenes"]:
            index = len(self._adopted_scenes)
            entry = {**part, "name": layout.scenes_part_name(version, index)}
            link_atomic(os.path.join(root, part["name"]), os.path.join(self.out_dir, entry["name"]))
            if "heavy" in part:
                entry["heavy"] = {**part["heavy"], "name": layout.scenes_objects_name(version, index)}
                link_atomic(os.path.join(root, part["heavy"]["name"]), os.path.join(self.out_dir, entry["heavy"]["name"]))
            self._adopted_scenes.append(entry)
        self._scene_ids.update(dataset.scene_ids)
        self.report.scenes += len(dataset)
        self.report.frames += dataset.num_frames

    def _write_samples(self, info, samples) -> None:
        """Write a scene's samples as one transaction (see :meth:`write_scene`)."""
        if info.id in self._scene_ids:
            raise SchemaError(f"duplicate scene id {info.id!r}: scene ids must be unique in a dataset", scene=info.id, field="id")
        start = self._checkpoint()
        rows: list[dict] = []
        out_of_range = 0
        try:
            for sample in samples:
                rows.append(self._write_sample(info, sample))
                out_of_range += sample.out_of_range
        except BaseException as err:
            self._restore(start)
            if isinstance(err, DynamicVerseError):
                raise err.with_context(scene=info.id)
            raise
        for row in rows:
            self._frame_rows.setdefault(row["shard"], []).append(row)
        self._publish_pending()
        if out_of_range:
            warnings.warn(
                f"scene {info.id}: {out_of_range} depth values outside "
                f"[{codecs.DEPTH_MIN_M}, {codecs.DEPTH_MAX_M}] m were stored as invalid (0)",
                stacklevel=3,
            )
        from dynamicverse.schemas.arrow import scene_info_to_row

        self._scene_rows.append(scene_info_to_row(info))
        self._scene_ids.add(info.id)
        self.report.scenes += 1
        self.report.frames += len(rows)

    def _encode_sample(self, frame: Frame, modalities: tuple[str, ...]) -> _Sample:
        if self.rgb_format == "jpg":
            rgb = codecs.encode_rgb_jpg(frame.rgb, self.jpeg_quality)
        else:
            rgb = codecs.encode_rgb_png(frame.rgb)
        members = [("rgb", rgb)]
        out_of_range = 0
        for name in OPTIONAL_FRAME_FIELDS:
            if name in modalities:
                value = getattr(frame, name)
                if name == "depth":
                    data, out_of_range = codecs.encode_depth(value)
                else:
                    data = codecs.ENCODERS[name](value)
                members.append((name, data))
        members.append(("camera", codecs.encode_camera(frame.K, frame.cam2world, frame.timestamp, frame.index)))
        return _Sample(
            frame.index, frame.timestamp, frame.K.reshape(-1).tolist(), frame.cam2world.reshape(-1).tolist(), members, out_of_range
        )

    def _write_sample(self, info, sample: _Sample) -> dict:
        scene_id = info.id
        key = layout.sample_key(scene_id, sample.index)
        names = [f"{key}.{codecs.member_name(name, self.rgb_format)}" for name, _ in sample.members]
        sample_bytes = sum(len(data) + 1024 for _, data in sample.members)  # data + header + padding
        # Before a scene's first frame, estimate the whole scene's size from it, so that a
        # scene that fits in a shard is not split across two (clips stay within a shard).
        needed = sample_bytes * (info.num_frames if sample.index == 0 else 1)
        shard = self._shard_for(min(needed, self.max_shard_bytes))
        row = {
            "scene_id": scene_id,
            "frame_index": sample.index,
            "timestamp": sample.timestamp,
            "shard": layout.shard_name(self._shard_index),
            "key": key,
            "K": sample.K,
            "cam2world": sample.cam2world,
        }
        for (name, data), member in zip(sample.members, names):
            row[f"{name}_offset"] = shard.add(member, data)
            row[f"{name}_size"] = len(data)
        shard.num_samples += 1
        return row

    def _shard_for(self, needed_bytes: int) -> TarShard:
        """The shard to write to, after closing the current one if ``needed_bytes`` do not fit."""
        if self._shard is not None and self._shard.num_samples and self._shard.offset + needed_bytes > self.max_shard_bytes:
            self._shard.finish()
            self._pending.append(self._shard)
            self._shard = None
            self._shard_index += 1
        if self._shard is None:
            path = os.path.join(self.out_dir, layout.shard_name(self._shard_index))
            self._shard = TarShard(tmp_name(path), self._shard_index)
        return self._shard

    # -- scene-level transactions -------------------------------------------------------

    def _checkpoint(self) -> tuple[int, int, int]:
        shard = self._shard
        return self._shard_index, (shard.offset if shard else 0), (shard.num_samples if shard else 0)

    def _restore(self, checkpoint: tuple[int, int, int]) -> None:
        """Remove everything written since ``checkpoint`` (the failed scene's frames)."""
        index, offset, num_samples = checkpoint
        keep = None
        for shard in self._pending + ([self._shard] if self._shard else []):
            if shard.index == index:
                keep = shard
            else:
                shard.discard()
        if keep is not None:
            keep.rewind(offset, num_samples)
        self._pending, self._shard, self._shard_index = [], keep, index

    def _publish_pending(self) -> None:
        """Give shards completed during the last scene their final names."""
        for shard in self._pending:
            self._publish_shard(shard)
        self._pending = []

    def _publish_shard(self, shard: TarShard) -> None:
        """Give a complete shard its final name and write its frames' catalog part beside it
        (both unreferenced until the commit)."""
        import pyarrow as pa

        from dynamicverse.schemas.arrow import FRAMES_SCHEMA

        name = layout.shard_name(shard.index)
        path = os.path.join(self.out_dir, name)
        publish(shard.tmp_path, path)
        size = os.path.getsize(path)
        self._shards.append({"name": name, "num_samples": shard.num_samples, "bytes": size, "sha256": sha256_of(path)})
        rows = self._frame_rows.pop(name)
        part = layout.frames_part_name(name)
        write_arrow_atomic(pa.Table.from_pylist(rows, schema=FRAMES_SCHEMA), os.path.join(self.out_dir, part))
        self._frame_parts.append({"name": part, "rows": len(rows), "sha256": sha256_of(os.path.join(self.out_dir, part))})
        self.report.shards.append(name)
        self.report.bytes += size

    # -- finishing ----------------------------------------------------------------------

    def close(self) -> WriteReport:
        """Finish the last shard, write this write's scenes part (and the failures table, when
        scenes failed), then commit the next version; an overwrite then removes the files only
        the version it replaced referenced. Releases the directory's lock."""
        if self._closed:
            return self.report
        self._closed = True
        try:
            if self._shard is not None:
                if self._shard.num_samples:
                    try:
                        self._shard.finish()
                    except BaseException:  # e.g. ENOSPC writing the end marker: no temporary stays
                        self._shard.discard()
                        raise
                    self._publish_shard(self._shard)
                else:
                    self._shard.discard()
                self._shard = None
            new = self._snapshot()
            self._write_failures()
            snapshots.commit(self.out_dir, new)
            if self.mode == "overwrite" and self._parent is not None:
                snapshots.remove_unreferenced(self.out_dir, self._parent, new)
        finally:
            self._release()
        return self.report

    def _snapshot(self) -> dict:
        """The next version: the parent's shards and parts (append) and this write's."""
        import pyarrow as pa

        from dynamicverse import __version__
        from dynamicverse.schemas.arrow import SCENES_SCHEMA

        parent = self._parent if self.mode == "append" else None
        version = 1 + (self._parent["version"] if self._parent is not None else 0)
        catalog = {"scenes": list(parent["catalog"]["scenes"]) if parent else [], "frames": list(parent["catalog"]["frames"]) if parent else []}
        if parent and parent["catalog"].get("review"):
            # a human review of the existing scenes stays in force for them (dynamicverse.review)
            catalog["review"] = parent["catalog"]["review"]
        catalog["scenes"].extend(self._adopted_scenes)
        if self._scene_rows or not catalog["scenes"]:
            catalog["scenes"].append(write_scenes_part(pa.Table.from_pylist(self._scene_rows, schema=SCENES_SCHEMA), self.out_dir, version))
        catalog["frames"].extend(self._frame_parts)
        shards = (list(parent["shards"]) if parent else []) + self._shards
        return {
            "format": layout.FORMAT_NAME,
            "format_version": snapshots.FORMAT_VERSION,
            "version": version,
            "parent": None if self._parent is None else self._parent["version"],
            "operation": self.mode if self._parent is not None else "create",
            "schema_version": SCHEMA_VERSION,
            "package_version": __version__,
            "rgb_format": self.rgb_format,
            "depth_encoding": codecs.depth_encoding(),
            "num_scenes": sum(part["rows"] for part in catalog["scenes"]),
            "num_frames": sum(part["rows"] for part in catalog["frames"]),
            "shards": shards,
            "catalog": catalog,
        }

    def _write_failures(self) -> None:
        """Update the failures table: this writer's failed scenes in, the scenes now in the
        dataset out (an appended dataset keeps its earlier failures)."""
        earlier = read_failures(self.out_dir) if self.mode == "append" else {}
        failures = {s: row for s, row in earlier.items() if s not in self._scene_ids}
        failures.update((row["scene"], row) for row in self.report.failures)
        write_failures(self.out_dir, failures)

    def __enter__(self) -> "ShardWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            for shard in self._pending + ([self._shard] if self._shard else []):
                shard.discard()
            self._closed = True
            self._release()

    def _release(self) -> None:
        if self._lock is not None:
            self._lock.__exit__(None, None, None)
            self._lock = None


def adoption_refusal(dataset) -> str | None:
    """Why :meth:`ShardWriter.adopt` cannot take ``dataset`` whole, or ``None`` when it can."""
    catalog = dataset.manifest["catalog"]
    if not os.path.isdir(str(dataset.root)):
        return "not a local directory"
    if len(dataset) != sum(int(part["rows"]) for part in catalog["scenes"]):
        return "a filtered view, not the whole dataset"
    if not all(layout.shard_of_frames_part(part["name"]) for part in catalog["frames"]) or not all(
            part["name"].endswith(".arrow") for part in catalog["scenes"]):
        return "its catalog is not in per-shard parts (release 0.1)"
    return None


def _stored_samples(dataset, info):
    """The samples of scene ``info.id`` of ``dataset`` with their members' stored bytes, in frame order."""
    from dynamicverse.schemas.arrow import MEMBER_FIELDS

    expected = ["rgb", *info.modalities, "camera"]
    reader = fs.RangeReader()
    rows = dataset.frame_rows(info.id)
    try:
        for row in dataset.frames.slice(rows.start, len(rows)).to_pylist():
            path = fs.join(dataset.root, row["shard"])
            present = [name for name in MEMBER_FIELDS if row[f"{name}_offset"] is not None]
            if present != expected:
                raise SchemaError(f"expected members {expected}, the catalog lists {present}", file=path, frame=row["frame_index"])
            members = [(name, reader.read(path, row[f"{name}_offset"], row[f"{name}_size"])) for name in present]
            yield _Sample(row["frame_index"], row["timestamp"], row["K"], row["cam2world"], members)
    finally:
        reader.close()


def write_dataset(
    scenes: Iterable[Scene],
    out_dir: str | os.PathLike,
    *,
    on_error: str = "raise",
    **writer_options,
) -> WriteReport:
    """Write ``scenes`` to ``out_dir`` (see :class:`ShardWriter` for the options).

    Args:
        scenes: scenes to write, consumed one at a time.
        out_dir: dataset directory, or an empty prefix of a bucket (``s3://bucket/ds``,
            ``gs://...``): the dataset is written in a local temporary directory, then uploaded,
            ``manifest.json`` last (:func:`dynamicverse.io.upload.staged`; mode ``"create"`` only).
        on_error: ``"raise"`` stops at the first failing scene (nothing is published);
            ``"skip"`` records the failure (in the report and ``failures.parquet``) and goes on.

    Returns:
        A :class:`WriteReport`.
    """
    if on_error not in ("raise", "skip"):
        raise ValueError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
    if fs.is_url(out_dir):
        from dynamicverse.io import upload

        with upload.staged(str(out_dir), writer_options.pop("mode", "create")) as stage:
            report = write_dataset(scenes, stage, on_error=on_error, **writer_options)
        report.out_dir = str(out_dir)
        return report
    writer = ShardWriter(out_dir, **writer_options)
    with writer:
        for scene in scenes:
            try:
                writer.write_scene(scene)
            except DynamicVerseError as err:
                if on_error == "raise":
                    raise
                writer.report.failures.append(failure_row(scene.info.id, "write", err, traceback.format_exc()))
    return writer.report


def compact_scenes(path: str | os.PathLike, *, lock_timeout: float = 0.0) -> dict:
    """Rewrite a local dataset's scenes catalog as one scenes part, committed as its next version.

    Every commit adds a scenes part (an append: one), and opening a dataset or appending to it
    reads every part (~1 ms each: a dataset grown by 10^4 appends opens in ~10 s). This rewrites
    them as one, in the same scene order, so the frames parts, the shards and the rows they
    number are unchanged; older versions keep their parts until :func:`~dynamicverse.io.snapshot.vacuum`
    removes them (as the table formats' compaction does). Returns the committed snapshot.

    Raises:
        CatalogError: ``path`` is a URL (a catalog is rewritten locally, then uploaded).
        DatasetLockedError: another writer holds the dataset's lock past ``lock_timeout`` seconds.
    """
    from dynamicverse.errors import CatalogError
    from dynamicverse.io.reader import open_dataset

    root = os.fspath(path)
    if fs.is_url(root):
        raise CatalogError("the scenes catalog can only be compacted in a local dataset directory", file=root)
    with snapshots.DatasetLock(root, "compact", timeout=lock_timeout):
        table = open_dataset(root, review=False).scenes  # every scene, every column, catalog order

        def one_part(snapshot: dict, version: int) -> dict:
            snapshot["catalog"]["scenes"] = [write_scenes_part(table, root, version)]
            return snapshot

        return snapshots.commit_change(root, "compact", one_part)
