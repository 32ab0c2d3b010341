"""Mixing several datasets with sampling weights, and shard selection by brace-expanded URLs.

What the loaders accept as ``sources`` (:class:`~dynamicverse.loaders.ClipStream`,
:class:`~dynamicverse.loaders.ClipDataset`, :class:`~dynamicverse.loaders.FrameDataset`):

- one dataset: a directory or URL, an (e.g. filtered) :class:`~dynamicverse.io.reader.Dataset`,
  a shard path or URL (``"ds/shard-000003.tar"``), a brace pattern of shards
  (``"ds/shard-{000000..000099}.tar"``, expanded as webdataset does, with ``braceexpand``), or a
  list of shard paths/URLs. Shards belong to the dataset whose ``manifest.json`` lies in their
  folder, and only the shards named are read.
- several datasets: a mapping ``{source: weight}`` whose keys are any of the above except a
  list (write a brace pattern instead), e.g. ``{"ds/davis": 0.2, "ds/sav": 0.5,
  "ds/videos/shard-{000000..000009}.tar": 0.3}``. Weights are relative (they need not sum to 1).

An epoch of a mix (see docs/loaders.md, "Mixing datasets"): ``N`` items, by default the sum of
the datasets' sizes, else ``samples_per_epoch``; dataset ``i`` contributes exactly
``q_i = round(w_i N / sum(w))`` items, the rounding done by largest remainder so that the
``q_i`` sum to ``N``. Its items are the first ``q_i`` of its items in seeded epoch orders laid
end to end: fewer than its size is a subset without replacement, more repeats whole orders
then a part of one (upsampling is the only source of repeats; :func:`shares` reports it).
The items of all datasets are then interleaved by a seeded shuffle.

The anchors followed, and where this differs: webdataset's ``RandomMix`` draws the next sample
from a source chosen with probability proportional to its weight, and ``ResampledShards``
samples shards with replacement, so an epoch has no fixed length and per-source counts are
only right on average. Hugging Face's ``interleave_datasets(probabilities=...)`` likewise draws
a source per example and stops on the first or last exhausted source. MosaicML streaming's
``Stream(proportion=, repeat=, choose=)`` fixes how many samples each stream gives per epoch,
up- or down-sampling it deterministically; we do the same with relative weights, so an
epoch's composition is exact, equal on every rank, and resumable mid-epoch.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from dynamicverse.io import fs

log = logging.getLogger(__name__)

#: Keeps the random streams of a draw apart from the loaders' other ``(seed, epoch, ...)`` ones.
SALT = 0x6D6978


@dataclass(frozen=True)
class Source:
    """One dataset of a mix.

    Attributes:
        name: how items name it (``item["dataset"]``): the mapping's key as written, or the
            :class:`~dynamicverse.io.reader.Dataset`'s root (with ``[i]`` appended when two
            sources would share a name).
        source: dataset root (directory or URL) or a :class:`~dynamicverse.io.reader.Dataset`.
        shards: names of the selected shards in the root, or ``None`` for all of them.
        weight: relative sampling weight, finite and > 0.
    """

    name: str
    source: object
    shards: tuple[str, ...] | None
    weight: float


@dataclass(frozen=True)
class Share:
    """What one dataset contributes to an epoch (:func:`shares`).

    Attributes:
        name: the dataset's name.
        weight: its weight, normalised so that the weights sum to 1.
        size: its items (clips or frames) in one pass.
        items: items it contributes per epoch (all ranks together).
    """

    name: str
    weight: float
    size: int
    items: int

    @property
    def upsampled(self) -> bool:
        """Whether items repeat within an epoch (``items > size``): each then appears
        ``items // size`` or ``items // size + 1`` times."""
        return self.items > self.size


def is_shard_pattern(url: str) -> bool:
    """Whether ``url`` names shards (ends with ``.tar`` or holds a ``{...}`` brace pattern)
    rather than a dataset root."""
    return url.endswith(".tar") or ("{" in url and "}" in url)


def _folder(url: str) -> str:
    return url.rsplit("/", 1)[0] if fs.is_url(url) else os.path.dirname(url)


def split_shard_urls(urls: Iterable[str], name: str | None = None) -> tuple[str, tuple[str, ...]]:
    """Expand brace patterns in ``urls`` and return their one dataset root and shard names.

    Raises:
        ValueError: no URL, or shards in more than one folder (one dataset per folder: give
            a mapping of one pattern per dataset to mix them).
    """
    import braceexpand

    expanded = [u for url in urls for u in braceexpand.braceexpand(os.fspath(url))]
    who = f"dataset {name!r}: " if name is not None else ""
    if not expanded:
        raise ValueError(f"{who}expected at least one shard URL")
    roots = {_folder(u) for u in expanded}
    if len(roots) != 1:
        raise ValueError(
            f"{who}shard URLs must lie in one dataset directory, got {sorted(roots)}; "
            "mix several datasets with a mapping {source: weight}"
        )
    names = tuple(dict.fromkeys(u.rsplit("/", 1)[-1] for u in expanded))
    return roots.pop(), names


def _one_source(source, name: str | None) -> tuple[object, tuple[str, ...] | None]:
    from dynamicverse.io.reader import Dataset

    if isinstance(source, Dataset):
        return source, None
    if isinstance(source, (str, os.PathLike)):
        url = os.fspath(source)
        return split_shard_urls([url], name) if is_shard_pattern(url) else (url, None)
    if isinstance(source, (list, tuple)) and name is None:
        return split_shard_urls(source)
    what = "a list of shards (use a brace pattern as a key)" if isinstance(source, (list, tuple)) else type(source).__name__
    raise TypeError(
        f"dataset {name!r}: expected a dataset directory or URL, a shard URL or brace pattern, or a Dataset; got {what}"
        if name is not None
        else f"expected a dataset directory or URL, shard URLs, a brace pattern, a Dataset or a mapping {{source: weight}}; got {what}"
    )


def parse_sources(sources) -> tuple[list[Source], bool]:
    """The datasets of ``sources`` (module docstring) and whether it is a mix (a mapping)."""
    if not isinstance(sources, Mapping):
        source, shards = _one_source(sources, None)
        return [Source(_name_of(sources, source), source, shards, 1.0)], False
    if not sources:
        raise ValueError("expected at least one dataset in the mapping {source: weight}, got none")
    parsed = []
    for key, weight in sources.items():
        name = _name_of(key, key) if not isinstance(key, (list, tuple)) else repr(key)
        source, shards = _one_source(key, name)
        parsed.append(Source(name, source, shards, _check_weight(weight, name)))
    names = [s.name for s in parsed]
    return [
        Source(f"{s.name}[{i}]", s.source, s.shards, s.weight) if names.count(s.name) > 1 else s
        for i, s in enumerate(parsed)
    ], True


def _name_of(key, source) -> str:
    if isinstance(key, (str, os.PathLike)):
        return os.fspath(key)
    root = getattr(source, "root", None)
    return str(root) if root is not None else repr(key)


def _check_weight(weight, name: str) -> float:
    try:
        value = float(weight)
    except (TypeError, ValueError):
        raise ValueError(f"dataset {name!r}: weight must be a number > 0, got {weight!r}") from None
    if isinstance(weight, bool) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"dataset {name!r}: weight must be a finite number > 0, got {weight!r}")
    return value


def largest_remainder(weights: Sequence[float], total: int) -> np.ndarray:
    """Integers proportional to ``weights`` summing to ``total``: the floors of the exact shares,
    plus one for the largest remainders (ties to the earlier dataset).

    >>> largest_remainder([0.2, 0.5, 0.3], 7).tolist()
    [1, 4, 2]
    """
    w = np.asarray(weights, dtype=np.float64)
    exact = w / w.sum() * total
    quota = np.floor(exact).astype(np.int64)
    left = int(total - quota.sum())
    order = sorted(range(len(w)), key=lambda i: (-(exact[i] - quota[i]), i))
    quota[order[:left]] += 1
    return quota


def epoch_total(samples_per_epoch: int | None, sizes: Sequence[int], world_size: int = 1, equalize: str = "pad") -> int:
    """Items in an epoch over all ranks: ``samples_per_epoch`` (default the sum of ``sizes``),
    rounded to a multiple of ``world_size`` (up for ``"pad"``, down for ``"drop"``)."""
    n = sum(sizes) if samples_per_epoch is None else samples_per_epoch
    if isinstance(n, bool) or int(n) != n or n < 1:
        raise ValueError(f"samples_per_epoch must be an integer >= 1, got {samples_per_epoch!r}")
    n = int(n)
    m = -(-n // world_size) if equalize == "pad" else n // world_size
    if m == 0:
        raise ValueError(f"an epoch of {n} items cannot give each of {world_size} ranks one with equalize='drop'")
    return m * world_size


def check_sizes(srcs: Sequence[Source], sizes: Sequence[int], what: str) -> None:
    """Refuse a dataset that gives no items (``what`` says what an item is)."""
    for src, size in zip(srcs, sizes):
        if size == 0:
            selection = "" if src.shards is None else f" in the {len(src.shards)} shards selected"
            raise ValueError(f"dataset {src.name!r} has no {what}{selection}: nothing to sample (filter it out or change the clip settings)")


def shares(srcs: Sequence[Source], sizes: Sequence[int], total: int) -> list[Share]:
    """Each dataset's contribution to an epoch of ``total`` items."""
    weights = np.asarray([s.weight for s in srcs], dtype=np.float64)
    quota = largest_remainder(weights, total)
    return [Share(s.name, float(w), int(n), int(q)) for s, w, n, q in zip(srcs, weights / weights.sum(), sizes, quota)]


def report(found: Sequence[Share]) -> None:
    """Log the datasets an epoch upsamples or leaves out."""
    for share in found:
        if share.upsampled:
            log.info("dataset %r is upsampled: %d items per epoch from %d (each %d or %d times)",
                     share.name, share.items, share.size, share.items // share.size, share.items // share.size + 1)
        elif share.items == 0:
            log.warning("dataset %r contributes no item per epoch (weight %.3g of %d items)", share.name, share.weight, sum(s.items for s in found))


def cycled(orders, quota: int) -> np.ndarray:
    """The first ``quota`` entries of the epoch orders ``orders()`` yields, laid end to end."""
    parts, have = [], 0
    for order in orders:
        if have >= quota:
            break
        parts.append(np.asarray(order[: quota - have]))
        have += len(parts[-1])
    return np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)
