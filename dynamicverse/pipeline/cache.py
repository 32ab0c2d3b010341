"""Per-scene cache of stage outputs: ``OUT/.dynamicverse/cache/<scene>/<stage>-<key>.npz``.

A stage's key hashes its name, version and config with the keys of whatever produced its
inputs (the source's key for :data:`~dynamicverse.pipeline.artefacts.SOURCE`), so changing one
stage's config changes the keys of that stage and of the stages that read from it, and only
those run again. Keys depend on names and configs only, never on data: they are known before
a scene is loaded. The source key covers the builder, its root folder, its options and the
scene id, not the source files' contents (delete the cache after editing a source in place).

Entries are written under a temporary name and renamed when complete, so an interrupted
build leaves no partial entry; an unreadable entry counts as a miss.
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile

import numpy as np

from dynamicverse.io.atomic import publish, tmp_name
from dynamicverse.pipeline.artefacts import SOURCE, config_hash

#: Folder of a build's own files inside its output directory.
STATE_DIR = ".dynamicverse"
_META = "__meta__"


#: zlib level of the cache's ``.npz`` members: 1, about 1.5x faster to write than
#: ``np.savez_compressed``'s 6 at the same size on depth and masks (their float noise does not
#: compress further), which ``np.load`` reads as any ``.npz``.
COMPRESS_LEVEL = 1


def _write_npz(path: str, arrays: dict[str, np.ndarray]) -> None:
    """``arrays`` as an ``.npz`` file at ``path`` (members deflated at :data:`COMPRESS_LEVEL`)."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=COMPRESS_LEVEL) as archive:
        for name, array in arrays.items():
            with archive.open(f"{name}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.asanyarray(array), allow_pickle=False)


def _digest(value) -> str:
    return hashlib.sha256(json.dumps(value, sort_keys=True, default=str).encode()).hexdigest()[:16]


def source_key(builder, scene_id: str) -> str:
    """Key of one scene of a source: builder name, absolute root, options, scene id."""
    return _digest({"builder": builder.name, "root": os.path.abspath(builder.root), "options": builder.options, "scene": scene_id})


def stage_keys(stages, source: str) -> dict[str, str]:
    """Stage name -> cache key, for a validated stage list and the scene's :func:`source_key`."""
    producer = {SOURCE: source}
    keys: dict[str, str] = {}
    for stage in stages:
        inputs = {name: producer[name] for name in stage.inputs}
        keys[stage.name] = _digest({"stage": stage.name, "version": stage.version, "config": config_hash(stage.config), "inputs": inputs})
        producer.update({name: keys[stage.name] for name in stage.outputs})
    return keys


_ARRAY_TAG = "__ndarray__"


def _encode_array(value):
    """JSON form of an array nested in a dict artefact (floats keep every bit through ``repr``)."""
    if isinstance(value, np.ndarray | np.generic):
        array = np.asarray(value)
        return {_ARRAY_TAG: array.tolist(), "dtype": array.dtype.str, "shape": list(array.shape)}
    raise TypeError(f"cannot store a {type(value).__name__} in the stage cache (expected arrays, dicts, lists, numbers, strings)")


def _decode(value):
    """Inverse of :func:`_encode_array` over nested dicts and lists."""
    if isinstance(value, dict):
        if _ARRAY_TAG in value:
            return np.asarray(value[_ARRAY_TAG], dtype=np.dtype(value["dtype"])).reshape(value["shape"])
        return {k: _decode(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_decode(v) for v in value]
    return value


class SceneCache:
    """The cache entries of one scene under ``out``."""

    def __init__(self, out: str | os.PathLike, scene_id: str) -> None:
        self.folder = os.path.join(os.fspath(out), STATE_DIR, "cache", scene_id)

    def path(self, stage: str, key: str) -> str:
        """Where the outputs of ``stage`` with ``key`` are stored."""
        return os.path.join(self.folder, f"{stage}-{key}.npz")

    def load(self, stage: str, key: str) -> tuple[dict, list[str]] | None:
        """``(artefacts, warnings)`` of a stored run, or ``None`` if there is none (or it is unreadable)."""
        path = self.path(stage, key)
        if not os.path.exists(path):
            return None
        try:
            with np.load(path, allow_pickle=False) as stored:
                arrays = {name: stored[name] for name in stored.files if name != _META}
                meta = json.loads(bytes(stored[_META]).decode())
        except (OSError, ValueError, KeyError, zipfile.BadZipFile):
            return None
        return {**arrays, **_decode(meta["values"])}, meta["warnings"]

    def save(self, stage: str, key: str, artefacts: dict, warnings: list[str]) -> None:
        """Store a stage's outputs: arrays as they are, anything else as JSON (dicts, numbers,
        strings; arrays nested in them as tagged lists, restored with their dtype and shape)."""
        arrays = {name: value for name, value in artefacts.items() if isinstance(value, np.ndarray | np.generic)}
        values = {name: value for name, value in artefacts.items() if name not in arrays}
        meta = json.dumps({"values": values, "warnings": list(warnings)}, default=_encode_array).encode()
        os.makedirs(self.folder, exist_ok=True)
        path = self.path(stage, key)
        tmp = tmp_name(path)
        try:
            _write_npz(tmp, {**arrays, _META: np.frombuffer(meta, dtype=np.uint8)})
            publish(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.remove(tmp)
            raise
