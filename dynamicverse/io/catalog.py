"""A version's catalog, read as far as it is used: the parts of a snapshot behind two tables.

A dataset of 10^7 frames has a frames catalog of gigabytes; a process that opens it must not
read it. :class:`FrameParts` concatenates a version's frames parts (one Arrow IPC file per
shard; a release-0.1 dataset's ``frames.parquet``) virtually: a part is opened when one of
its rows is first needed, memory-mapped when local (pages shared by every process that maps
it: DataLoader workers, DDP ranks), its sha256 checked the first time, and at most
:data:`OPEN_PARTS` parts stay open. :class:`SceneParts` reads the light columns of every
scene at once (what filtering and loaders need: ids, lengths, sizes, modalities, categories,
quality, captions) and a scene's full row (objects with their per-frame boxes, provenance)
from the compressed record batch that holds it.

Rows are numbered across the parts in order; the scenes of a version are in the order of its
scenes parts, and their frames follow in the same order, so scene ``i``'s frames are the
rows ``[start_i, start_i + num_frames_i)`` (:attr:`SceneParts.frame_starts`).
"""

from __future__ import annotations

import functools
import hashlib
import os
from collections import OrderedDict

import numpy as np

from dynamicverse.errors import CatalogError, ShardError
from dynamicverse.io import checks, fs, layout
from dynamicverse.io.shared import SHARED_MEMORY, remove_quietly, shareable

#: Frames parts kept open per dataset handle (memory-mapped, their offsets and sizes decoded,
#: cameras viewed in place: ~0.3 MB mapped and ~0.1 MB decoded each for a shard of 800 frames);
#: opening one again costs about a millisecond, so a worker keeps few (what it keeps is
#: memory of its own: docs/performance.md, "Catalog at scale").
OPEN_PARTS = 2
#: Scenes parts whose objects file a handle keeps open (least recently used closed first): a
#: dataset grown by appends has one scenes part per commit, and a worker reading its scenes at
#: random must not hold a file descriptor for each.
OPEN_SCENE_FILES = 16
#: The offset :meth:`FrameParts.member` gives a member the frame does not have (null in the catalog).
ABSENT = -(1 << 62)
#: Where a pickled :class:`SceneParts` puts its light table for its copies to memory-map.
#: Scenes catalog columns read when a dataset is opened (all but the heavy nested ones).
HEAVY_SCENE_COLUMNS = ("objects", "provenance")


def _recently_used(cache: OrderedDict, key, load, limit: int):
    """``cache[key]``, loaded with ``load(key)`` when missing; the least recently used entry is
    dropped past ``limit`` entries (what it holds is closed when nothing else refers to it)."""
    if key in cache:
        cache.move_to_end(key)
        return cache[key]
    value = cache[key] = load(key)
    if len(cache) > limit:
        cache.popitem(last=False)
    return value


def _verified_source(root: str, part: dict, verified: set | None = None, mapped: bool = True):
    """A pyarrow input of a catalog part, its sha256 checked unless its name is in ``verified``
    (parts checked before; checked ones are added). A local part is memory-mapped, or with
    ``mapped=False`` read through a file handle into buffers of :func:`catalog_pool` (for a file
    read a batch at a time: a mapped page a worker touched would stay its own while mapped)."""
    import pyarrow as pa

    if not layout.is_part_name(part["name"]):  # read_snapshot checks them; a part named otherwise is refused here too
        raise CatalogError(f"expected a catalog part name of the layout, got {part['name']!r}", file=fs.join(root, layout.MANIFEST))
    path = fs.join(root, part["name"])
    expected = part.get("sha256")
    try:
        if fs.is_url(root):
            data = fs.read_bytes(path, error=CatalogError, max_bytes=fs.MAX_MEMBER_BYTES)
            digest, source = hashlib.sha256(data).hexdigest(), pa.BufferReader(data)
        elif verified is not None and part["name"] in verified:
            fs.open_regular(path, root, CatalogError).close()
            return path, _local_source(path, mapped)
        else:
            from dynamicverse.io.tarshard import sha256_of

            with fs.open_regular(path, root, CatalogError) as f:
                digest = sha256_of(f)
            source = _local_source(path, mapped)
    except FileNotFoundError:
        raise CatalogError("catalog part is missing", file=path) from None
    if digest != expected:
        raise CatalogError(f"sha256 does not match the manifest (expected {expected})", file=path)
    if verified is not None:
        verified.add(part["name"])
    return path, source


def _local_source(path: str, mapped: bool):
    """A local part memory-mapped, or (``mapped=False``) read through a file handle into :func:`catalog_pool`."""
    import pyarrow as pa

    return pa.memory_map(path) if mapped else pa.OSFile(path, memory_pool=catalog_pool())


@functools.cache
def catalog_pool():
    """The allocator of what reading the catalog allocates (a decompressed batch of scenes, a
    frames part's columns, a batch read from a file): Arrow's jemalloc, which gives what a read
    frees back to the system at once (its dirty-page decay is 0), so that a DataLoader worker does
    not hold the high-water mark of its catalog reads. Arrow's default, mimalloc, keeps freed
    pages (~6 MB a spawned worker at 1.4x10^7 frames); glibc's malloc, the fallback where pyarrow
    has no jemalloc (e.g. on Windows), keeps ~1 MB a worker more than jemalloc (docs/performance.md)."""
    import pyarrow as pa

    try:
        return pa.jemalloc_memory_pool()
    except NotImplementedError:
        return pa.system_memory_pool()


class FrameParts:
    """The frames catalog of one version (see the module docstring).

    Args:
        root: dataset directory or URL.
        parts: the snapshot's ``catalog.frames`` entries (``name``, ``rows``, ``sha256``), in order.
        schema: the frames schema every part is read as.
        rgb_format: the dataset's RGB member suffix (``jpg`` or ``png``), which the members'
            names, hence their tar header lengths, depend on.
        short_names: every member name of the dataset fits one tar header block
            (:func:`names_fit_one_block`): then no part's scene ids are read to size headers.
    """

    def __init__(self, root: str, parts: list[dict], schema, rgb_format: str, short_names: bool = False) -> None:
        self.root, self.schema, self.rgb_format, self.short_names = root, schema, rgb_format, short_names
        # The entries as arrays, not a dict per part: a pickled copy (a spawned worker's) of a
        # catalog of 10^5 parts stays small, and their pages are shared (dynamicverse.io.shared).
        self._names = shareable(np.array([p["name"] for p in parts], dtype=np.bytes_))
        self._sha256 = shareable(np.array([p.get("sha256") or "" for p in parts], dtype="S64"))
        #: (P + 1,) int64 first row of each part, then the number of rows
        self.starts = shareable(np.cumsum([0, *[int(p["rows"]) for p in parts]], dtype=np.int64))
        self._open: OrderedDict[int, dict] = OrderedDict()
        self._verified: set[str] = set()

    def __len__(self) -> int:
        """Number of parts."""
        return len(self._names)

    @property
    def num_rows(self) -> int:
        return int(self.starts[-1])

    def names(self) -> list[str]:
        """Every part's name, in order."""
        return [name.decode() for name in self._names.tolist()]

    def entry(self, part: int) -> dict:
        """Part ``part``'s snapshot entry (``name``, ``rows``, ``sha256``)."""
        return {"name": self._names[part].decode(), "rows": int(self.starts[part + 1] - self.starts[part]),
                "sha256": self._sha256[part].decode() or None}

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_open": OrderedDict()}  # a process maps the parts it reads itself

    def table(self, part: int):
        """Part ``part`` as a pyarrow Table (zero-copy over the memory map when local)."""
        return self._columns(part)["table"]

    def _columns(self, part: int) -> dict:
        return _recently_used(self._open, part, self._load, OPEN_PARTS)

    def _load(self, part: int) -> dict:
        import pyarrow as pa
        import pyarrow.compute as pc
        import pyarrow.parquet as pq

        from dynamicverse.schemas.arrow import MEMBER_FIELDS

        entry = self.entry(part)
        path, source = _verified_source(self.root, entry, self._verified)
        try:
            pool = catalog_pool()
            table = pa.ipc.open_file(source, memory_pool=pool).read_all() if entry["name"].endswith(".arrow") else pq.read_table(source)
        except pa.ArrowException as err:
            kind = "Arrow IPC" if entry["name"].endswith(".arrow") else "Parquet"
            raise CatalogError(f"not a readable {kind} file: {err}", file=path) from None
        if not table.schema.equals(self.schema):
            table = table.cast(self.schema)
        if table.num_rows != self.starts[part + 1] - self.starts[part]:
            raise CatalogError(f"expected {self.starts[part + 1] - self.starts[part]} rows (the manifest), found {table.num_rows}", file=path)
        n = table.num_rows
        shard = layout.shard_of_frames_part(entry["name"])
        if shard is not None and pc.unique(table["shard"], memory_pool=pool).to_pylist() != [shard]:
            # A shard's own part lists that shard's frames whatever name they were written
            # under: a merge links another dataset's shard and part under new names.
            table = table.set_column(table.schema.get_field_index("shard"), "shard", pa.repeat(pa.scalar(shard, pa.string()), n))
        shards = pc.dictionary_encode(table["shard"].combine_chunks(memory_pool=pool), memory_pool=pool)
        for name in shards.dictionary.to_pylist():  # a few names per part: no per-row work
            if not layout.is_shard_name(name):
                raise CatalogError(f"expected shard names of the layout (plain names at the root ending .tar), got {name!r}", file=path, field="shard")
        K, cam2world, timestamp = _fixed_list(table["K"], n, (3, 3)), _fixed_list(table["cam2world"], n, (4, 4)), table["timestamp"].to_numpy()
        offsets = {f: pc.coalesce(table[f"{f}_offset"], ABSENT, memory_pool=pool).to_numpy() for f in MEMBER_FIELDS}
        sizes = {f: pc.coalesce(table[f"{f}_size"], 0, memory_pool=pool).to_numpy() for f in MEMBER_FIELDS}
        frame_index = table["frame_index"].to_numpy()
        headers = ({f: np.full(n, checks.TAR_BLOCK, dtype=np.int64) for f in sizes} if self.short_names
                   else _header_lengths(table["scene_id"], frame_index, sizes, self.rgb_format))
        shard_codes = shards.indices.to_numpy()
        ends, tiling = checks.tiling_problems(shard_codes, offsets, sizes, headers, ABSENT, fs.MAX_MEMBER_BYTES)
        return {
            "table": table,
            "path": path,
            "scene_id": table["scene_id"],
            "frame_index": frame_index,
            "timestamp": timestamp,
            "K": K,
            "cam2world": cam2world,
            "camera_problems": _camera_problems(table, K, cam2world, timestamp),
            "shard_codes": shard_codes,
            "shard_names": shards.dictionary.to_pylist(),
            "offsets": offsets,
            "sizes": sizes,
            "archive_ends": ends,
            "tiling_problems": tiling,
        }

    def locate(self, rows) -> tuple[np.ndarray, np.ndarray]:
        """``(part, row within the part)`` of global rows (arrays of the same shape)."""
        rows = np.asarray(rows, dtype=np.int64)
        if rows.size and (rows.min() < 0 or rows.max() >= self.num_rows):
            raise IndexError(f"frames catalog rows must be in [0, {self.num_rows}), got {rows.min()}..{rows.max()}")
        part = np.searchsorted(self.starts, rows, side="right") - 1
        return part, rows - self.starts[part]

    def member(self, row: int, field: str) -> tuple[str, int, int, str, int]:
        """``(shard name, offset, size, scene id, frame index)`` of a frame's member (offset
        :data:`ABSENT`: the frame has none).

        Raises:
            CatalogError: a negative offset or size (naming the part, scene, frame and field).
        """
        (part,), (local,) = self.locate([row])
        c = self._columns(int(part))
        offset, size = int(c["offsets"][field][local]), int(c["sizes"][field][local])
        scene_id, frame = c["scene_id"][int(local)].as_py(), int(c["frame_index"][local])
        if offset != ABSENT and (offset < 0 or size < 0):
            raise CatalogError(f"expected a member offset and size >= 0, got offset {offset} size {size}",
                               file=c["path"], scene=scene_id, frame=frame, field=field)
        return c["shard_names"][c["shard_codes"][local]], offset, size, scene_id, frame

    def archive_end(self, row: int) -> int:
        """The byte of the shard of global ``row`` where its last member ends and its
        end-of-archive marker starts (:func:`~dynamicverse.io.checks.tiling_problems`).

        Raises:
            ShardError: the shard's rows do not tile it (a duplicate or unlisted member, a row
                aimed into another member, an impossible size), naming the shard and the first
                member out of place.
        """
        (part,), (local,) = self.locate([row])
        c = self._columns(int(part))
        code = int(c["shard_codes"][local])
        problem = c["tiling_problems"].get(code)
        if problem is not None:
            message = problem.message
            if problem.other is not None:
                row, field = problem.other
                message += f" (the other: {layout.sample_key(c['scene_id'][row].as_py(), int(c['frame_index'][row]))} field {field})"
            raise ShardError(message, file=fs.join(self.root, c["shard_names"][code]),
                               scene=c["scene_id"][problem.row].as_py(), frame=int(c["frame_index"][problem.row]), field=problem.field)
        return int(c["archive_ends"][code])

    def camera_problem(self, rows) -> tuple[int, "object"] | None:
        """The first of global ``rows`` whose camera fails the loaders' rule
        (:func:`~dynamicverse.io.checks.all_camera_problems`, checked once per part when it is
        read, vectorised) as ``(position in rows, CameraProblem)``, or ``None``. A timestamp is
        compared with its neighbours within the part (the caller compares across parts)."""
        parts, local = self.locate(np.reshape(rows, -1))
        for position, (part, row) in enumerate(zip(parts.tolist(), local.tolist())):
            problem = self._columns(part)["camera_problems"].get(row)
            if problem is not None:
                return position, problem
        return None

    def path_of(self, row: int) -> str:
        """The file of the part holding global row ``row`` (for error messages; reads nothing)."""
        (part,), _ = self.locate([row])
        return fs.join(self.root, self._names[int(part)].decode())

    def gather(self, rows, name: str) -> np.ndarray:
        """Column ``name`` (``frame_index``, ``timestamp``, ``K``, ``cam2world``) at global rows
        (any shape; the result has that shape followed by the column's)."""
        shape = np.shape(rows)
        parts, local = self.locate(np.reshape(rows, -1))
        sample = self._columns(0)[name] if len(self) else np.zeros((0,))
        out = np.empty((len(parts), *sample.shape[1:]), dtype=sample.dtype)
        for part in np.unique(parts):
            hit = parts == part
            out[hit] = self._columns(int(part))[name][local[hit]]
        return out.reshape(tuple(shape) + sample.shape[1:])

    def slice(self, start: int, stop: int):
        """Rows ``[start, stop)`` as one pyarrow Table (zero-copy slices of the parts)."""
        import pyarrow as pa

        if stop <= start:
            return self.schema.empty_table()
        first, last = (int(p) for p in self.locate([start, stop - 1])[0])
        pieces = []
        for part in range(first, last + 1):
            lo = max(start, int(self.starts[part])) - int(self.starts[part])
            hi = min(stop, int(self.starts[part + 1])) - int(self.starts[part])
            pieces.append(self.table(part).slice(lo, hi - lo))
        return pieces[0] if len(pieces) == 1 else pa.concat_tables(pieces)

    def take(self, ranges: list[tuple[int, int]]):
        """The rows of several ``[start, stop)`` ranges, in order, as one Table."""
        import pyarrow as pa

        pieces = [self.slice(a, b) for a, b in ranges if b > a]
        if not pieces:
            return self.schema.empty_table()
        return pa.concat_tables(pieces).combine_chunks()


def _header_lengths(scene_id, frame_index: np.ndarray, sizes: dict, rgb_format: str) -> dict:
    """Per field, (N,) int64 bytes of each row's member header
    (:func:`~dynamicverse.io.tarshard.header_length` of ``<scene>/<frame:06d>.<member>``):
    one block, computed per row only for names a pax header carries (long or not ASCII)."""
    import pyarrow.compute as pc

    from dynamicverse.io import codecs
    from dynamicverse.io.tarshard import NAME_CHARS, header_length

    pool = catalog_pool()
    chars = pc.utf8_length(scene_id, memory_pool=pool).to_numpy(zero_copy_only=False).astype(np.int64)
    ascii_ = pc.string_is_ascii(scene_id, memory_pool=pool).to_numpy(zero_copy_only=False)
    digits = np.maximum(6, np.floor(np.log10(np.maximum(frame_index, 1))).astype(np.int64) + 1)
    out = {}
    for field, size in sizes.items():
        member = codecs.member_name(field, rgb_format)
        lengths = np.full(len(size), checks.TAR_BLOCK, dtype=np.int64)
        for row in np.flatnonzero((chars + digits + 2 + len(member) > NAME_CHARS) | ~ascii_).tolist():
            name = f"{layout.sample_key(scene_id[row].as_py(), int(frame_index[row]))}.{member}"
            lengths[row] = header_length(name, int(size[row]))
        out[field] = lengths
    return out


def names_fit_one_block(scene_ids, num_frames: np.ndarray, rgb_format: str) -> bool:
    """Whether every member name ``<scene>/<frame:06d>.<member>`` of a dataset is ASCII and at
    most 100 characters (one tar header block, no pax header), from its scenes catalog:
    ``scene_ids`` (S,) pyarrow strings and ``num_frames`` (S,) int. One pass over the scenes at
    open, so that loading a frames part (in every DataLoader worker) never reads its scene ids
    to size the headers."""
    import pyarrow.compute as pc

    from dynamicverse.io import codecs
    from dynamicverse.io.tarshard import NAME_CHARS
    from dynamicverse.schemas.arrow import MEMBER_FIELDS

    if not len(num_frames):
        return True
    pool = catalog_pool()
    longest_id = int(pc.max(pc.utf8_length(scene_ids, memory_pool=pool)).as_py() or 0)
    digits = max(6, len(str(max(int(num_frames.max()) - 1, 0))))
    longest_member = max(len(codecs.member_name(f, rgb_format)) for f in MEMBER_FIELDS)
    return bool(pc.all(pc.string_is_ascii(scene_ids, memory_pool=pool)).as_py()) and longest_id + digits + 2 + longest_member <= NAME_CHARS


def _camera_problems(table, K: np.ndarray, cam2world: np.ndarray, timestamp: np.ndarray) -> dict:
    """``{row: CameraProblem}`` of a part's rows whose camera fails the loaders' rule (empty for a
    clean part: no per-row object), the timestamps compared with those of the rows before and
    after that are the same scene's previous and next frames."""
    import pyarrow.compute as pc

    from dynamicverse.io import checks

    n = len(timestamp)
    if not n:
        return {}
    scene = pc.dictionary_encode(table["scene_id"].combine_chunks()).indices.to_numpy()
    frame = table["frame_index"].to_numpy()
    follows = (scene[1:] == scene[:-1]) & (frame[1:] == frame[:-1] + 1)
    before = np.r_[-np.inf, np.where(follows, timestamp[:-1], -np.inf)]
    after = np.r_[np.where(follows, timestamp[1:], np.inf), np.inf]
    return {p.position: p for p in checks.all_camera_problems(K, cam2world, timestamp, before, after)}


def _fixed_list(column, n: int, shape: tuple[int, ...]) -> np.ndarray:
    import pyarrow.compute as pc

    if not n:
        return np.zeros((0, *shape))
    if column.num_chunks == 1:  # a part written as one batch: a view of the mapped file, no copy
        flat = pc.list_flatten(column.chunk(0))
    else:
        pool = catalog_pool()
        flat = pc.list_flatten(column.combine_chunks(memory_pool=pool), memory_pool=pool)
    return np.asarray(flat, dtype=np.float64).reshape(n, *shape)


def write_scenes_part(table, root: str, version: int) -> dict:
    """Write the scenes ``table`` as the scenes part of commit ``version`` of the dataset at
    ``root``; returns its snapshot entry (``name``, ``rows``, ``sha256``, ``heavy``).

    Two Arrow IPC files, zstd-compressed: the light columns in one batch
    (:func:`~dynamicverse.io.layout.scenes_part_name`: what opening reads) and the heavy ones,
    :data:`HEAVY_SCENE_COLUMNS`, in batches of :data:`~dynamicverse.io.layout.SCENES_BATCH`
    scenes (:func:`~dynamicverse.io.layout.scenes_objects_name`: reading one scene
    decompresses one batch). Both footers are only their batches' offsets, so a process that
    reads them parses next to nothing."""
    from dynamicverse.io.atomic import write_arrow_atomic
    from dynamicverse.io.tarshard import sha256_of

    table = table.combine_chunks()
    heavy = [name for name in table.column_names if name in HEAVY_SCENE_COLUMNS]
    light_name, heavy_name = layout.scenes_part_name(version), layout.scenes_objects_name(version)
    write_arrow_atomic(table.drop_columns(heavy), os.path.join(root, light_name), batch_rows=max(1, table.num_rows), compression="zstd")
    write_arrow_atomic(table.select(heavy), os.path.join(root, heavy_name), batch_rows=layout.SCENES_BATCH, compression="zstd")
    return {"name": light_name, "rows": table.num_rows, "sha256": sha256_of(os.path.join(root, light_name)),
            "heavy": {"name": heavy_name, "sha256": sha256_of(os.path.join(root, heavy_name))}}


class SceneParts:
    """The scenes catalog of one version (see the module docstring).

    Parts are pairs of Arrow IPC files (:func:`write_scenes_part`), or, in a release-0.1
    dataset, one Parquet table (read whole). A part of an older schema is read as this one's
    (:func:`~dynamicverse.schemas.arrow.upgrade_scenes_table`: schema 1.0's map columns as
    lists of ``{key, value}`` structs).

    Args:
        root: dataset directory or URL.
        parts: the snapshot's ``catalog.scenes`` entries, in order.
        schema: the scenes schema.
    """

    def __init__(self, root: str, parts: list[dict], schema) -> None:
        import pyarrow as pa

        self.root, self.parts, self.schema = root, parts, schema
        self.light_names = [name for name in schema.names if name not in HEAVY_SCENE_COLUMNS]
        self._files: OrderedDict[int, tuple] = OrderedDict()
        self._verified: set[str] = set()
        tables = [self._light(i) for i in range(len(parts))]
        if not fs.is_url(root):  # check the local objects files now (a streamed hash), so that no item pays for it
            for entry in parts:
                if "heavy" in entry:
                    _verified_source(root, entry["heavy"], self._verified)
        light_schema = pa.schema([schema.field(name) for name in self.light_names])
        light = pa.concat_tables(tables) if len(tables) > 1 else tables[0] if tables else light_schema.empty_table()
        self.light = light.combine_chunks()  # one chunk: cheap to index and to share
        self.starts = np.cumsum([0, *[t.num_rows for t in tables]], dtype=np.int64)
        #: (S,) int64 number of frames of each scene, and (S,) the first frames row of each
        self.num_frames = shareable(np.asarray(self.light["num_frames"].combine_chunks(), dtype=np.int64))
        self.frame_starts = shareable(np.concatenate([[0], np.cumsum(self.num_frames)[:-1]]).astype(np.int64) if len(self.num_frames) else np.zeros(0, np.int64))

    def __getstate__(self) -> dict:
        """Pickled (for a spawned DataLoader worker) without open files, and with the light
        table as the path of a shared-memory Arrow file that the copy memory-maps, so that
        spawned workers share one copy of it as forked ones do."""
        return {**self.__dict__, "_files": OrderedDict(), "light": self._shared_light() or self.light}

    def __setstate__(self, state: dict) -> None:
        import pyarrow as pa

        if isinstance(state["light"], str):
            with pa.memory_map(state["light"]) as source:
                state["light"] = pa.ipc.open_file(source).read_all()
        self.__dict__.update(state)

    def _shared_light(self) -> str | None:
        """The light table written once to ``/dev/shm`` (removed when this object is), or
        ``None`` where there is no shared memory file system."""
        path = self.__dict__.get("_light_path")
        if path is None and os.path.isdir(SHARED_MEMORY):
            import weakref

            from dynamicverse.io.atomic import write_arrow_atomic

            path = os.path.join(SHARED_MEMORY, f"dynamicverse-scenes-{os.getpid()}-{id(self):x}.arrow")
            write_arrow_atomic(self.light, path, batch_rows=max(1, self.light.num_rows))
            weakref.finalize(self, remove_quietly, path)
            self._light_path = path
        return path

    def _read(self, entry: dict, what: str):
        """A part's file read whole: an IPC file (``"light"``), the heavy file's reader
        (``"heavy"``), or a release-0.1 Parquet table."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        from dynamicverse.schemas.arrow import upgrade_scenes_table

        path, source = _verified_source(self.root, entry, self._verified, mapped=what != "heavy")
        try:
            if not entry["name"].endswith(".arrow"):
                return path, upgrade_scenes_table(pq.read_table(source).combine_chunks())
            reader = pa.ipc.open_file(source, memory_pool=catalog_pool())
            return path, reader if what == "heavy" else upgrade_scenes_table(reader.read_all())
        except pa.ArrowException as err:
            raise CatalogError(f"not a readable scenes table: {err}", file=path) from None

    def _light(self, part: int):
        """The light columns of part ``part`` (a release-0.1 Parquet part, read whole, is kept
        for :meth:`_heavy`, so that it is read once)."""
        import pyarrow as pa

        path, table = self._read(self.parts[part], "light")
        if "heavy" not in self.parts[part] and isinstance(table, pa.Table):
            self._files[part] = (path, table, np.array([0, table.num_rows], dtype=np.int64))
        return table.select(self.light_names)

    def _heavy(self, part: int) -> tuple:
        """``(path, IPC reader, first row of each batch)`` of a part's heavy file, kept open for
        the next rows (at most :data:`OPEN_SCENE_FILES`; ``reader`` is the whole table for a
        release-0.1 Parquet part)."""
        return _recently_used(self._files, part, self._open_heavy, OPEN_SCENE_FILES)

    def _open_heavy(self, part: int) -> tuple:
        import pyarrow as pa

        entry = self.parts[part]
        path, reader = self._read(entry.get("heavy", entry), "heavy")
        if isinstance(reader, pa.Table):  # a release-0.1 part, its whole table
            return path, reader, np.array([0, reader.num_rows], dtype=np.int64)
        # write_scenes_part writes full batches of SCENES_BATCH rows, then the rest
        rows = [min(layout.SCENES_BATCH, int(entry["rows"]) - i * layout.SCENES_BATCH) for i in range(reader.num_record_batches)]
        return path, reader, np.cumsum([0, *rows], dtype=np.int64)

    def full_row(self, position: int) -> dict:
        """Every column of the scene at ``position`` (catalog order)."""
        import pyarrow as pa

        from dynamicverse.schemas.arrow import upgrade_scenes_table

        part = int(np.searchsorted(self.starts, position, side="right") - 1)
        local = position - int(self.starts[part])
        path, reader, starts = self._heavy(part)
        try:
            if isinstance(reader, pa.Table):
                heavy = reader.slice(local, 1)
            else:
                batch = int(np.searchsorted(starts, local, side="right") - 1)
                heavy = upgrade_scenes_table(pa.Table.from_batches([reader.get_batch(batch).slice(local - int(starts[batch]), 1)]))
        except pa.ArrowException as err:
            raise CatalogError(f"not a readable scenes table: {err}", file=path) from None
        row = {**self.light.slice(position, 1).to_pylist()[0], **{name: heavy.column(name)[0].as_py() for name in HEAVY_SCENE_COLUMNS}}
        return {name: row[name] for name in self.schema.names}

    def full_table(self):
        """Every column of every scene (decompresses the heavy columns of every part)."""
        import pyarrow as pa

        from dynamicverse.schemas.arrow import upgrade_scenes_table

        tables = []
        for part in range(len(self.parts)):
            path, reader, _ = self._heavy(part)
            try:
                heavy = reader if isinstance(reader, pa.Table) else upgrade_scenes_table(reader.read_all())
            except pa.ArrowException as err:
                raise CatalogError(f"not a readable scenes table: {err}", file=path) from None
            light = self.light.slice(int(self.starts[part]), int(self.starts[part + 1] - self.starts[part]))
            columns = {**{n: light.column(n) for n in light.column_names}, **{n: heavy.column(n) for n in HEAVY_SCENE_COLUMNS}}
            tables.append(pa.table([columns[n] for n in self.schema.names], schema=self.schema))
        return pa.concat_tables(tables) if len(tables) > 1 else tables[0] if tables else self.schema.empty_table()
