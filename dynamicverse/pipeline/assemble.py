"""A build's dataset from its scenes' parts (or from other datasets): staged, then installed.

The scenes' stored members are copied in the given order into a staging folder
(``OUT/.dynamicverse/assembly``), which is then installed into ``OUT`` with the old manifest
removed first and the new one written last, so a reader sees the old dataset, none, or the
new one, never a mixture. Copying keeps the encoded bytes, so the same scenes in the same
order give the same dataset however they were built.
"""

from __future__ import annotations

import os
import shutil

from dynamicverse.io import layout
from dynamicverse.pipeline.cache import STATE_DIR

ASSEMBLY = "assembly"


def staging_dir(out: str) -> str:
    """The folder a dataset is assembled in before it is installed into ``out``."""
    return os.path.join(out, STATE_DIR, ASSEMBLY)


def assemble(out: str, scenes, *, rgb_format: str, max_shard_bytes: int):
    """Write the given ``(scene_id, dataset or its folder)`` pairs, in order, as ``out``'s dataset.

    A folder is opened when its turn comes, as stored (``review=False``): copying takes the
    catalog as written, not a human review of it, whose rejected objects would no longer
    match the copied masks; a :class:`~dynamicverse.io.reader.Dataset` passed in should be
    opened so too.

    Members are copied as stored (:meth:`~dynamicverse.io.writer.ShardWriter.copy_scene`) into
    a staging folder, which is then installed. Returns the
    :class:`~dynamicverse.io.writer.WriteReport`.
    """
    from dynamicverse.io.reader import as_dataset
    from dynamicverse.io.writer import ShardWriter

    staging = staging_dir(out)
    shutil.rmtree(staging, ignore_errors=True)
    with ShardWriter(staging, rgb_format=rgb_format, max_shard_bytes=max_shard_bytes) as writer:
        for scene_id, dataset in scenes:
            writer.copy_scene(as_dataset(dataset, review=False), scene_id)
    install(staging, out)
    return writer.report


def install(staging: str, out: str) -> None:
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
