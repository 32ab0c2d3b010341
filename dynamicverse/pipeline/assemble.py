"""A build's dataset from its scenes' parts (or from other datasets), committed as one version.

The scenes' stored members are copied in the given order into ``OUT`` by one
``mode="overwrite"`` write, a transaction (:mod:`dynamicverse.io.snapshot`): a reader sees
the previous version or the new one, never a mixture, and the previous version's files are
removed only after the new one is committed. Copying keeps the encoded bytes, so the same
scenes in the same order give the same shards and catalog rows however they were built.
"""

from __future__ import annotations


def assemble(out: str, scenes, *, rgb_format: str, max_shard_bytes: int):
    """Write the given ``(scene_id, dataset or its folder)`` pairs, in order, as ``out``'s dataset.

    A folder is opened when its turn comes, as stored (``review=False``): copying takes the
    catalog as written, not a human review of it, whose rejected objects would no longer
    match the copied masks; a :class:`~dynamicverse.io.reader.Dataset` passed in should be
    opened so too.

    Members are copied as stored (:meth:`~dynamicverse.io.writer.ShardWriter.copy_scene`) and
    committed as ``out``'s next version. Returns the :class:`~dynamicverse.io.writer.WriteReport`.
    """
    from dynamicverse.io.reader import as_dataset
    from dynamicverse.io.writer import ShardWriter

    with ShardWriter(out, mode="overwrite", rgb_format=rgb_format, max_shard_bytes=max_shard_bytes) as writer:
        for scene_id, dataset in scenes:
            writer.copy_scene(as_dataset(dataset, review=False), scene_id)
    return writer.report
