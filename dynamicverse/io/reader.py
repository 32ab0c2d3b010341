"""Open a written dataset: the catalog tables, filtering, and lazy access to frames.

>>> ds = open_dataset("out/")                       # doctest: +SKIP
>>> ds.filter(source="davis", min_frames=30)          # doctest: +SKIP
>>> frame = ds.scene("davis-blackswan")[0]            # doctest: +SKIP
"""

from __future__ import annotations

import functools
import hashlib
import os
from collections.abc import Mapping, Sequence

import numpy as np

from dynamicverse.errors import CatalogError, DynamicVerseError, SchemaError, ShardError
from dynamicverse.io import codecs, fs, layout
from dynamicverse.io import snapshot as snapshots
from dynamicverse.io.review import hide_objects, read_review
from dynamicverse.schemas import OPTIONAL_FRAME_FIELDS, Frame, SceneInfo, check_readable

#: Everything a frame can hold, in the order loaders list them.
FRAME_FIELDS = ("rgb", *OPTIONAL_FRAME_FIELDS)
#: :meth:`Dataset.read_frames` reads two members of a shard with one read when at most this
#: many bytes lie between them (tar headers, a ``camera.json`` between two frames' images) ...
JOIN_GAP_BYTES = 64 * 1024
#: ... and one read spans at most this many bytes.
MAX_READ_BYTES = 16 * 1024 * 1024


def open_dataset(path_or_url: str | os.PathLike, *, review: bool = True, version: int | None = None) -> "Dataset":
    """Open the dataset at a directory or http(s) URL, at its newest committed version or at ``version``.

    Reads the version's snapshot (:mod:`dynamicverse.io.snapshot`; refusing a newer schema
    major or catalog format), then its catalog parts, checking each one's sha256 against the
    snapshot, then the active human review (see :mod:`dynamicverse.io.review`), if any. A
    dataset written by release 0.1 (``manifest.json``, ``frames.parquet``, ``scenes.parquet``)
    opens as version 0.

    Args:
        path_or_url: dataset directory or URL.
        review: serve the reviewed dataset (edited captions, rejected captions as ``None``,
            rejected objects dropped and their pixels 0); ``False`` serves the catalog as
            stored, ignoring the review (what copying a scene's stored members needs).
        version: a committed version to open (:func:`~dynamicverse.io.snapshot.list_versions`);
            ``None``: the newest.

    Raises:
        CatalogError: no committed snapshot, an unknown version, or a catalog part that is
            missing, unreadable or does not match its sha256; or the review table does not
            match its sha256, is unreadable or names items the catalog lacks.
        SchemaVersionError: the dataset was written with a newer schema major version.
    """
    from dynamicverse.schemas.arrow import FRAMES_SCHEMA, SCENES_SCHEMA

    root = os.fspath(path_or_url)
    manifest = snapshots.read_snapshot(root, version)
    check_readable(manifest.get("schema_version", "?"), file=fs.join(root, layout.MANIFEST))
    catalog = manifest["catalog"]
    scenes = _concat([_read_part(root, part) for part in catalog["scenes"]], SCENES_SCHEMA)
    frames = _concat([_read_part(root, part) for part in catalog["frames"]], FRAMES_SCHEMA)
    dataset = Dataset(root, manifest, scenes, frames)
    if review:
        dataset.review = read_review(dataset)
    return dataset


def _read_part(root: str, part: dict):
    """One catalog part (Parquet, or an Arrow IPC file) as a pyarrow Table, its sha256 checked."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = fs.join(root, part["name"])
    try:
        data = fs.read_bytes(path)
    except FileNotFoundError:
        raise CatalogError("catalog part is missing", file=path) from None
    if part.get("sha256") != hashlib.sha256(data).hexdigest():
        raise CatalogError(f"sha256 does not match the manifest (expected {part.get('sha256')})", file=path)
    try:
        if part["name"].endswith(".arrow"):
            return pa.ipc.open_file(pa.BufferReader(data)).read_all()
        return pq.read_table(pa.BufferReader(data))
    except pa.ArrowException as err:
        raise CatalogError(f"not a readable {'Arrow IPC' if part['name'].endswith('.arrow') else 'Parquet'} file: {err}", file=path) from None


def _concat(parts: list, schema):
    """Catalog parts as one table of ``schema`` (an empty one when there is none)."""
    import pyarrow as pa

    parts = [part if part.schema.equals(schema) else part.cast(schema) for part in parts]
    if not parts:
        return schema.empty_table()
    return pa.concat_tables(parts) if len(parts) > 1 else parts[0]


def as_dataset(source: "str | os.PathLike | Dataset", *, review: bool) -> "Dataset":
    """``source`` as a :class:`Dataset`: a directory or URL is opened, a :class:`Dataset` is returned as is.

    Args:
        source: dataset directory, URL, or an (e.g. filtered) :class:`Dataset`.
        review: when opening, whether to serve the active review (:func:`open_dataset`): ``True``
            for what users read (the loaders), ``False`` for the catalog as stored (copying or
            merging stored members). Required, so that no caller gets one by default. A
            :class:`Dataset` passed in keeps the review it was opened with.
    """
    return source if isinstance(source, Dataset) else open_dataset(source, review=review)


class Dataset:
    """A dataset's catalog with lazy access to its frames.

    Attributes:
        root: the directory or URL.
        manifest: the snapshot of the version opened (the committed record that
            ``manifest.json`` copies): versions, shards, catalog parts with their sha256.
        scenes: ``scenes.parquet`` as a pyarrow Table (one row per scene), as stored.
        frames: the frames catalog (every frames part, in shard order) as a pyarrow Table (one row per frame of those scenes).
        review: the active :class:`~dynamicverse.io.review.Review`, or ``None``. With one,
            :meth:`scene_info`, :meth:`scene`, :meth:`filter`, :meth:`read_frames` and the
            loaders serve the reviewed dataset (:attr:`served_scenes`); ``scenes`` and
            :meth:`read_field` give what is stored.
    """

    def __init__(self, root: str, manifest: dict, scenes, frames, review=None) -> None:
        self.root = root
        self.manifest = manifest
        self.scenes = scenes
        self.frames = frames
        self.review = review
        self._reader = fs.RangeReader()
        self._index = _FrameIndex(frames)

    def __repr__(self) -> str:
        return f"Dataset({self.root!r}, scenes={len(self)}, frames={self.frames.num_rows})"

    def __len__(self) -> int:
        return self.scenes.num_rows

    @property
    def scene_ids(self) -> list[str]:
        """Scene ids in catalog order."""
        return self.scenes.column("scene_id").to_pylist()

    @functools.cached_property
    def _row_of_scene(self) -> dict[str, int]:
        return {sid: i for i, sid in enumerate(self.scene_ids)}

    @functools.cached_property
    def served_scenes(self):
        """``scenes`` with the review applied (same rows, same order); ``scenes`` itself without one."""
        import pyarrow as pa

        from dynamicverse.schemas.arrow import scene_info_to_row

        touched = set() if self.review is None else self.review.scenes()
        reviewed = [i for i, sid in enumerate(self.scene_ids) if sid in touched]
        if not reviewed:
            return self.scenes
        rows = [scene_info_to_row(self.scene_info(self.scene_ids[i])) for i in reviewed]
        replaced = pa.Table.from_pylist(rows, schema=self.scenes.schema)
        order = np.arange(self.scenes.num_rows)
        order[reviewed] = self.scenes.num_rows + np.arange(len(reviewed))
        return pa.concat_tables([self.scenes, replaced]).take(order)

    def hidden_objects(self, scene_id: str) -> frozenset[int]:
        """Ids of the scene's objects whose masks the review rejected: served instance masks read 0 there."""
        return frozenset() if self.review is None else self.review.hidden_objects(scene_id)

    # -- selection ----------------------------------------------------------------------

    def filter(
        self,
        expression=None,
        *,
        source: str | None = None,
        split: str | None = None,
        category: str | None = None,
        min_frames: int | None = None,
        min_quality: float | None = None,
        text: str | None = None,
    ) -> "Dataset":
        """The scenes matching all given conditions, as a new :class:`Dataset` view.

        Args:
            expression: a ``pyarrow.compute.Expression`` over ``scenes.parquet`` columns,
                e.g. ``pc.field("fps") >= 24``.
            source, split: exact match of the column.
            category: scenes with at least one object of this category.
            min_frames: scenes with at least this many frames.
            min_quality: scenes with a quality score >= this (unscored scenes are excluded).
            text: case-insensitive substring of any caption (scene, camera, summary, object).

        Conditions see the reviewed catalog (:attr:`served_scenes`).
        """
        import pyarrow as pa
        import pyarrow.compute as pc

        table = self.served_scenes
        mask = pa.array(np.ones(table.num_rows, dtype=bool))
        if expression is not None:
            mask = pc.and_(mask, _evaluate(table, expression))
        if source is not None:
            mask = pc.and_(mask, pc.equal(table["source"], source))
        if split is not None:
            mask = pc.and_(mask, pc.equal(table["split"], split))
        if min_frames is not None:
            mask = pc.and_(mask, pc.greater_equal(table["num_frames"], min_frames))
        if min_quality is not None:
            score = pc.struct_field(table["quality"], "score")
            mask = pc.and_(mask, pc.fill_null(pc.greater_equal(score, min_quality), False))
        if category is not None:
            mask = pc.and_(mask, _any_in_list(table["categories"], lambda flat: pc.equal(flat, category)))
        if text is not None:
            mask = pc.and_(mask, _caption_match(table, text))
        scenes = self.scenes.filter(mask)
        keep = pc.is_in(self.frames["scene_id"], value_set=scenes["scene_id"])
        return Dataset(self.root, self.manifest, scenes, self.frames.filter(keep), self.review)

    # -- scenes and frames --------------------------------------------------------------

    def scene_info(self, scene_id: str) -> SceneInfo:
        """The :class:`SceneInfo` of one scene (objects, captions, provenance, ...), reviewed if there is a review."""
        from dynamicverse.schemas.arrow import scene_info_from_row

        row = self._row_of_scene.get(scene_id)
        if row is None:
            raise KeyError(f"no scene {scene_id!r} in {self.root}")
        try:
            info = scene_info_from_row(self.scenes.slice(row, 1).to_pylist()[0])
        except SchemaError as err:
            raise err.with_context(file=fs.join(self.root, layout.MANIFEST), scene=scene_id)
        return info if self.review is None else self.review.apply(info)

    def scene(self, scene_id: str) -> "SceneHandle":
        """Lazy, random access to one scene's frames."""
        return SceneHandle(self, self.scene_info(scene_id))

    def frame_rows(self, scene_id: str) -> range:
        """Row numbers of ``frames`` holding the scene's frames, in frame order."""
        return self._index.rows(scene_id)

    def read_frames(
        self,
        scene_id: str,
        indices: Sequence[int] | np.ndarray,
        fields: Sequence[str],
        *,
        members: Mapping[tuple[int, str], bytes] | None = None,
    ) -> dict[str, list]:
        """Read and decode members ``fields`` of the scene's frames ``indices``, as served.

        The one read path of frames (:class:`SceneHandle` and the loaders use it). Only the
        requested members are read and decoded: in each shard in order of their offsets, members
        at most :data:`JOIN_GAP_BYTES` apart with one read (one HTTP range request for a URL).
        Instance masks are served as reviewed: pixels of objects whose masks the review rejected
        read 0 (:meth:`hidden_objects`).

        Args:
            scene_id: the scene.
            indices: frame indices in ``[0, number of frames)``, in any order, repeats allowed.
            fields: member fields (``rgb``, the optional frame fields, ``camera``).
            members: the stored bytes of these members, keyed by ``(frame index, field)``, when
                the caller has read them already (:class:`~dynamicverse.loaders.ClipStream`
                streams a shard from start to end); default: read from the shards.

        Returns:
            ``{field: [decoded member of each of indices, in that order]}``; images are checked to
            be of the scene's size (``camera`` gives a dict).

        Raises:
            IndexError: an index outside the scene.
            ShardError: a member is absent, truncated or does not decode (naming shard, scene,
                frame and field).
        """
        frame_rows = self.frame_rows(scene_id)
        positions = [int(i) for i in np.asarray(indices).reshape(-1)]
        bad = [i for i in positions if not 0 <= i < len(frame_rows)]
        if bad:
            raise IndexError(f"scene {scene_id} has {len(frame_rows)} frames, asked for {bad[0]}")
        rows = {i: frame_rows[i] for i in positions}
        if members is None:
            members = self._read_members(rows, fields)
        size = self._size_of_scene[scene_id]
        decoded = {f: {i: self._decode(rows[i], f, members[(i, f)], size) for i in rows} for f in fields}
        hidden = self.hidden_objects(scene_id)
        if hidden and "instance_mask" in decoded:
            decoded["instance_mask"] = {i: hide_objects(mask, hidden) for i, mask in decoded["instance_mask"].items()}
        return {f: [decoded[f][i] for i in positions] for f in fields}

    def read_field(self, row: int, field: str, size_hw: tuple[int, int] | None = None):
        """Read and decode one member of the frame at ``frames`` row ``row``, as stored (no review applied).

        Returns the decoded array (``camera`` gives a dict). Errors name shard, scene, frame and field.
        """
        return self._decode(row, field, self._read_member(row, field), size_hw)

    @functools.cached_property
    def _size_of_scene(self) -> dict[str, tuple[int, int]]:
        """``(height, width)`` of each scene, from ``scenes``."""
        heights, widths = self.scenes["height"].to_pylist(), self.scenes["width"].to_pylist()
        return {sid: (h, w) for sid, h, w in zip(self.scene_ids, heights, widths)}

    def _member_location(self, row: int, field: str) -> tuple[str, int, int]:
        """``(shard path, offset, size)`` of a member; :class:`ShardError` if the frame has none."""
        idx = self._index
        offset, size = int(idx.offsets[field][row]), int(idx.sizes[field][row])
        if offset < 0:
            raise ShardError(f"this frame has no {field!r} member", scene=idx.scene_ids[row], frame=int(idx.frame_index[row]),
                             field=field)
        return fs.join(self.root, idx.shard_names[idx.shard_codes[row]]), offset, size

    def _read_member(self, row: int, field: str) -> bytes:
        path, offset, size = self._member_location(row, field)
        try:
            return self._reader.read(path, offset, size)
        except DynamicVerseError as err:
            raise err.with_context(file=path, scene=self._index.scene_ids[row], frame=int(self._index.frame_index[row]), field=field)

    def _read_members(self, rows: Mapping[int, int], fields: Sequence[str]) -> dict[tuple[int, str], bytes]:
        """The stored bytes of ``fields`` of the frames at ``rows`` (frame index -> ``frames`` row),
        keyed by ``(frame index, field)``: members close together in a shard are read with one read."""
        located = sorted(
            (*self._member_location(row, field), (index, field), row)
            for index, row in rows.items()
            for field in fields
        )
        out: dict[tuple[int, str], bytes] = {}
        start = 0
        while start < len(located):
            path, first, _, _, _ = located[start]
            end, stop = start, first
            while end < len(located):
                p, offset, size, _, _ = located[end]
                if p != path or offset - stop > JOIN_GAP_BYTES or (end > start and offset + size - first > MAX_READ_BYTES):
                    break
                stop, end = max(stop, offset + size), end + 1
            run = located[start:end]
            try:
                data = self._reader.read(path, first, stop - first)
            except DynamicVerseError:
                for _, _, _, (index, field), row in run:  # one by one, so the error names the member
                    self._read_member(row, field)
                raise
            for _, offset, size, key, _ in run:
                out[key] = data[offset - first : offset - first + size]
            start = end
        return out

    def _decode(self, row: int, field: str, data: bytes, size_hw: tuple[int, int] | None):
        """Decode a member's bytes, checking an image's size; errors name shard, scene, frame and field."""
        idx = self._index
        try:
            value = codecs.DECODERS[field](data)
            if size_hw is not None and field != "camera" and value.shape[:2] != size_hw:
                raise ShardError(f"expected an image of size (H, W) = {size_hw}, got {value.shape[:2]}", field=field)
        except DynamicVerseError as err:
            path = fs.join(self.root, idx.shard_names[idx.shard_codes[row]])
            raise err.with_context(file=path, scene=idx.scene_ids[row], frame=int(idx.frame_index[row]), field=field)
        return value

    def camera(self, rows) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(K (N,3,3), cam2world (N,4,4), timestamp (N,))`` float64 of ``frames`` rows, from the catalog."""
        idx = self._index
        return idx.K[rows], idx.cam2world[rows], idx.timestamp[rows]


class SceneHandle(Sequence):
    """The frames of one scene, decoded on access (``handle[i]`` is a :class:`Frame`).

    Instance masks are served: pixels of objects whose masks the review rejected read 0.
    """

    def __init__(self, dataset: Dataset, info: SceneInfo) -> None:
        self.dataset = dataset
        self.info = info
        self._rows = dataset.frame_rows(info.id)

    def __len__(self) -> int:
        return len(self._rows)

    def __getitem__(self, index: int) -> Frame:  # type: ignore[override]
        return self.frame(index)

    def cameras(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(K (T,3,3), cam2world (T,4,4), timestamp (T,))`` float64 of all frames, from the catalog."""
        return self.dataset.camera(np.asarray(self._rows))

    def frame(self, index: int, modalities: Sequence[str] | None = None) -> Frame:
        """Frame ``index`` with the requested optional fields (default: all the scene has)."""
        return self.frames([index], modalities)[0]

    def frames(self, indices: Sequence[int], modalities: Sequence[str] | None = None) -> list[Frame]:
        """Frames ``indices`` (in that order) with the requested optional fields (default: all the
        scene has), read together (:meth:`Dataset.read_frames`)."""
        wanted = self.info.modalities if modalities is None else tuple(m for m in modalities if m in self.info.modalities)
        indices = [int(i) for i in indices]
        decoded = self.dataset.read_frames(self.info.id, indices, ("rgb", *wanted))
        K, cam2world, timestamp = self.dataset.camera(np.asarray([self._rows[i] for i in indices], dtype=np.int64))
        frames = []
        for n, index in enumerate(indices):
            fields = {name: decoded[name][n] for name in wanted}
            try:
                frames.append(Frame(index=index, timestamp=timestamp[n], rgb=decoded["rgb"][n], K=K[n], cam2world=cam2world[n], **fields))
            except SchemaError as err:
                raise err.with_context(file=fs.join(self.dataset.root, layout.MANIFEST), scene=self.info.id)
        return frames


class _FrameIndex:
    """The ``frames`` table as numpy columns, for fast row lookups."""

    def __init__(self, frames) -> None:
        import pyarrow.compute as pc

        from dynamicverse.schemas.arrow import MEMBER_FIELDS

        n = frames.num_rows
        self.scene_ids = np.asarray(frames["scene_id"].to_pylist(), dtype=object)
        self.frame_index = frames["frame_index"].to_numpy()
        self.timestamp = frames["timestamp"].to_numpy()
        shards = pc.dictionary_encode(frames["shard"]).combine_chunks()
        self.shard_names = shards.dictionary.to_pylist()
        self.shard_codes = shards.indices.to_numpy(zero_copy_only=False)
        self.K = _fixed_list(frames["K"], n, (3, 3))
        self.cam2world = _fixed_list(frames["cam2world"], n, (4, 4))
        self.offsets = {f: pc.fill_null(frames[f"{f}_offset"], -1).to_numpy() for f in MEMBER_FIELDS}
        self.sizes = {f: pc.fill_null(frames[f"{f}_size"], 0).to_numpy() for f in MEMBER_FIELDS}
        self._ranges: dict[str, range] = {}
        if n:
            starts = np.flatnonzero(np.r_[True, self.scene_ids[1:] != self.scene_ids[:-1]])
            ends = np.r_[starts[1:], n]
            self._ranges = {self.scene_ids[s]: range(int(s), int(e)) for s, e in zip(starts, ends)}

    def rows(self, scene_id: str) -> range:
        try:
            return self._ranges[scene_id]
        except KeyError:
            raise KeyError(f"no frames of scene {scene_id!r} in the catalog") from None


def _fixed_list(column, n: int, shape: tuple[int, int]) -> np.ndarray:
    import pyarrow.compute as pc

    flat = pc.list_flatten(column.combine_chunks()) if n else column
    return np.asarray(flat, dtype=np.float64).reshape(n, *shape)


def _evaluate(table, expression):
    """Evaluate a pyarrow compute Expression to a boolean mask over ``table``'s rows."""
    import pyarrow as pa

    marked = table.append_column("__row", pa.array(np.arange(table.num_rows)))
    hits = marked.filter(expression)["__row"].to_numpy()
    mask = np.zeros(table.num_rows, dtype=bool)
    mask[hits] = True
    return mask


def _any_in_list(list_column, predicate):
    """Boolean mask: rows whose list holds an element for which ``predicate`` is true."""
    import pyarrow.compute as pc

    column = list_column.combine_chunks()
    flat = pc.list_flatten(column)
    parents = pc.list_parent_indices(column).to_numpy()
    hits = pc.fill_null(predicate(flat), False).to_numpy(zero_copy_only=False)
    mask = np.zeros(len(column), dtype=bool)
    mask[parents[hits]] = True
    return mask


def _caption_match(table, text: str):
    import pyarrow.compute as pc

    def match(values):
        return pc.match_substring(values, text, ignore_case=True)

    captions = table["captions"].combine_chunks()
    mask = np.zeros(table.num_rows, dtype=bool)
    for name in ("scene", "camera", "summary"):
        mask |= pc.fill_null(match(pc.struct_field(captions, name)), False).to_numpy(zero_copy_only=False)
    return mask | _any_in_list(table["objects"], lambda objects: match(pc.struct_field(objects, "caption")))
