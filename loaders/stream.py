"""Sequential streaming of clips from shard URLs, split over DDP ranks and DataLoader workers.

How an epoch is laid out (deterministic given ``seed``, ``epoch``, ``world_size``):

1. The shards are put in an order: shuffled with ``(seed, epoch)`` when ``shuffle``.
2. The clips of each shard (from ``frames.parquet``: clips whose frames all lie in that
   shard) are concatenated in that order into one list of ``N`` clips.
3. Rank ``r`` takes the contiguous slice ``[r*M, (r+1)*M)`` of that list, where
   ``M = ceil(N / world_size)`` with ``equalize="pad"`` (positions past the end wrap to the
   start, so at most ``world_size - 1`` clips are seen twice) or ``M = floor(N / world_size)``
   with ``equalize="drop"`` (the last ``N mod world_size`` clips of this epoch's order are left
   out; the order changes each epoch). Every rank therefore yields exactly ``M`` items, and
   when ``N`` is divisible by ``world_size`` every clip is seen exactly once.
4. A rank's slice is cut into contiguous parts, one per DataLoader worker. A worker streams
   the shards its part touches, one at a time, reading only the members it needs, and
   yields that shard's clips (in a ``(seed, epoch, rank, worker)``-shuffled order when
   ``shuffle``). Memory: one shard's selected members per worker.

Resumption: :meth:`ClipStream.state_dict` records the epoch and the number of items the
iterating process has yielded; :meth:`load_state_dict` makes the next iteration skip exactly
those (without decoding them). With ``num_workers=0`` this is exact as is; with workers use a
stateful DataLoader that snapshots per-worker dataset state (``torchdata.stateful_dataloader``).

Several datasets with weights (a mapping ``{source: weight}``, :mod:`dynamicverse.loaders.mix`)
or a fixed ``samples_per_epoch`` replace steps 1-3: the epoch has ``N`` items, ``N`` rounded
to a multiple of ``world_size`` (up with ``"pad"``, down with ``"drop"``); dataset ``i``
gives exactly its largest-remainder share ``q_i`` of them, the first ``q_i`` of its clips in
seeded epoch orders laid end to end (each order: its shards shuffled, the clips of each shard
shuffled), so fewer than its size is a subset without replacement taken mostly by whole shards
and more repeats whole orders (only upsampling repeats items). Each order's run of one shard
is a unit; the units of all datasets are shuffled together by ``(seed, epoch)`` and
concatenated into the epoch's ``N`` clips; rank ``r`` takes ``[r M, (r+1) M)`` with
``M = N / world_size``, then step 4 as above (a worker streams a shard once for each run of
that shard's clips in its part).
"""

from __future__ import annotations

import itertools
import math
import re
from collections.abc import Callable, Iterable, Iterator
from typing import NamedTuple

import numpy as np
import torch.utils.data

from dynamicverse.errors import ShardError
from dynamicverse.io import codecs, fs
from dynamicverse.loaders import mix
from dynamicverse.loaders.mapstyle import open_views

_KEY = re.compile(r"^(?P<key>.+/\d{6})\.(?P<suffix>[^/]+)$")


def _dist_defaults(rank: int | None, world_size: int | None) -> tuple[int, int]:
    import torch.distributed as dist

    initialised = dist.is_available() and dist.is_initialized()
    if rank is None:
        rank = dist.get_rank() if initialised else 0
    if world_size is None:
        world_size = dist.get_world_size() if initialised else 1
    if not 0 <= rank < world_size:
        raise ValueError(f"expected 0 <= rank < world_size, got rank={rank}, world_size={world_size}")
    return rank, world_size


class Shard(NamedTuple):
    """A shard of one of the stream's datasets: ``dataset`` is its index in ``stream.sources``."""

    dataset: int
    name: str


def _shard_runs(clips: list[tuple[Shard, str, int]]) -> list[list[tuple[Shard, str, int]]]:
    """Split ``(shard, scene_id, start)`` clips into runs of consecutive clips of one shard."""
    runs: list[list] = []
    for clip in clips:
        if runs and runs[-1][0][0] == clip[0]:
            runs[-1].append(clip)
        else:
            runs.append([clip])
    return runs


class ClipStream(torch.utils.data.IterableDataset):
    """An ``IterableDataset`` of clips streamed from shards (local paths or http(s) URLs).

    Args:
        urls: one dataset: a root (directory or URL), an (e.g. filtered)
            :class:`~dynamicverse.io.reader.Dataset`, a shard URL, a brace pattern of shards
            (``"ds/shard-{000000..000099}.tar"``) or a list of shard paths/URLs of one dataset
            (its catalog is read from beside them; only those shards are read). Or several
            datasets with sampling weights, a mapping ``{source: weight}``
            (:mod:`dynamicverse.loaders.mix`); their items carry ``item["dataset"]``, the
            source's name.
        clip_len, stride, frame_step, modalities, transform: as in :class:`ClipDataset`.
        shuffle: shuffle shard order and clips within a shard, per epoch.
        seed: base seed of the shuffles.
        rank, world_size: this process's DDP rank and the number of ranks; default from
            ``torch.distributed`` when initialised, else 0 and 1.
        equalize: ``"pad"`` or ``"drop"``: how ranks get equal counts (module docstring).
        samples_per_epoch: items per epoch over all ranks (rounded to a multiple of
            ``world_size``); default the sum of the datasets' clips. Given, or with a mapping,
            the epoch is drawn as the module docstring's mix.
    """

    def __init__(
        self,
        urls,
        clip_len: int,
        *,
        stride: int | None = None,
        frame_step: int = 1,
        modalities: Iterable[str] | None = None,
        transform: Callable | None = None,
        shuffle: bool = True,
        seed: int = 0,
        rank: int | None = None,
        world_size: int | None = None,
        equalize: str = "pad",
        samples_per_epoch: int | None = None,
    ) -> None:
        if equalize not in ("pad", "drop"):
            raise ValueError(f"equalize must be 'pad' or 'drop', got {equalize!r}")
        self.sources, self.mixed = mix.parse_sources(urls)
        self.sampled = self.mixed or samples_per_epoch is not None
        self.views = open_views(self.sources, modalities, transform)
        self.view = self.views[0]
        self.shards = [
            list(src.shards) if src.shards is not None else [s["name"] for s in view.dataset.manifest["shards"]]
            for src, view in zip(self.sources, self.views)
        ]
        self.clip_len, self.frame_step = clip_len, frame_step
        self.stride = clip_len if stride is None else stride
        self.shuffle, self.seed, self.equalize = shuffle, seed, equalize
        self.rank, self.world_size = _dist_defaults(rank, world_size)
        self.samples_per_epoch = samples_per_epoch
        self.epoch = 0
        self._consumed = 0
        self._clips = [self._index_clips(i) for i in range(len(self.sources))]
        self._clips_by_shard = {shard: clips for per in self._clips for shard, clips in per.items()}
        self._shares: list[mix.Share] = []
        if self.sampled:
            sizes = [sum(len(c) for c in per.values()) for per in self._clips]
            mix.check_sizes(self.sources, sizes, f"clips of {clip_len} frames")
            total = mix.epoch_total(samples_per_epoch, sizes, self.world_size, equalize)
            self._shares = mix.shares(self.sources, sizes, total)
            mix.report(self._shares)

    # -- planning -----------------------------------------------------------------------

    def _index_clips(self, dataset: int) -> dict[Shard, list[tuple[str, int]]]:
        """Clips ``(scene_id, start)`` of one dataset lying wholly inside each of its selected
        shards, in shard order."""
        span = (self.clip_len - 1) * self.frame_step + 1
        clips: dict[Shard, list[tuple[str, int]]] = {Shard(dataset, name): [] for name in self.shards[dataset]}
        for name, scene_id, first, last in self.views[dataset].dataset.shard_runs():
            shard = Shard(dataset, name)
            if shard not in clips:
                continue
            start = -(-first // self.stride) * self.stride
            clips[shard].extend((scene_id, s) for s in range(start, last - span + 2, self.stride))
        return clips

    def _epoch_order(self) -> list[tuple[Shard, str, int]]:
        if self.sampled:
            return self._mixed_order()
        shards = [Shard(0, name) for name in self.shards[0]]
        if self.shuffle:
            np.random.default_rng([self.seed, self.epoch]).shuffle(shards)
        return [(shard, sid, start) for shard in shards for sid, start in self._clips_by_shard[shard]]

    def _dataset_passes(self, dataset: int) -> Iterator[list[list[tuple[Shard, str, int]]]]:
        """Endless epoch orders of one dataset's clips, each as runs of one shard: shards and
        the clips of each shard shuffled by ``(seed, epoch, dataset, pass)`` when ``shuffle``."""
        shards = [shard for shard, clips in self._clips[dataset].items() if clips]
        for n in itertools.count():
            rng = np.random.default_rng([self.seed, self.epoch, mix.SALT, dataset, n])
            order = [shards[i] for i in rng.permutation(len(shards))] if self.shuffle else shards
            runs = []
            for shard in order:
                clips = self._clips_by_shard[shard]
                index = rng.permutation(len(clips)) if self.shuffle else range(len(clips))
                runs.append([(shard, *clips[i]) for i in index])
            yield runs

    def _mixed_order(self) -> list[tuple[Shard, str, int]]:
        """The epoch's clips of a mix (module docstring): every dataset's share, as shard runs,
        interleaved."""
        units: list[tuple[float, int, list]] = []
        for dataset, share in enumerate(self._shares):
            runs, left = [], share.items
            for passes in self._dataset_passes(dataset):
                if left == 0:
                    break
                for run in passes:
                    runs.append(run[:left])
                    left -= len(runs[-1])
                    if left == 0:
                        break
            # Without shuffling, spread each dataset's runs evenly over the epoch.
            units.extend(((k + 0.5) / len(runs), dataset, run) for k, run in enumerate(runs))
        if self.shuffle:
            order = np.random.default_rng([self.seed, self.epoch, mix.SALT]).permutation(len(units))
            units = [units[i] for i in order]
        else:
            units.sort(key=lambda unit: unit[:2])
        return [clip for _, _, run in units for clip in run]

    def shares(self) -> list[mix.Share]:
        """What each dataset contributes per epoch (all ranks together), including whether it
        is upsampled; empty when the stream is not drawn as a mix."""
        return list(self._shares)

    def __len__(self) -> int:
        """Items this rank yields per epoch (the same on every rank)."""
        if self.sampled:
            return sum(s.items for s in self._shares) // self.world_size
        n = sum(len(c) for c in self._clips_by_shard.values())
        return math.ceil(n / self.world_size) if self.equalize == "pad" else n // self.world_size

    def rank_clips(self) -> list[tuple[Shard, str, int]]:
        """This rank's ``(shard, scene_id, start)`` clips for the current epoch, in order
        (``shard`` is a :class:`Shard`: dataset index and shard name)."""
        order = self._epoch_order()
        if not order:
            return []
        m = len(self)
        return [order[i % len(order)] for i in range(self.rank * m, self.rank * m + m)]

    def worker_clips(self, worker: int, num_workers: int) -> list[tuple[Shard, str, int]]:
        """The contiguous part of :meth:`rank_clips` that DataLoader worker ``worker`` yields,
        shuffled within each shard run when ``shuffle``."""
        clips = self.rank_clips()
        bounds = np.linspace(0, len(clips), num_workers + 1).round().astype(int)
        part = clips[bounds[worker]: bounds[worker + 1]]
        if not self.shuffle:
            return part
        rng = np.random.default_rng([self.seed, self.epoch, self.rank, worker])
        return [run[i] for run in _shard_runs(part) for i in rng.permutation(len(run))]

    # -- iteration ----------------------------------------------------------------------

    def set_epoch(self, epoch: int) -> None:
        """Choose the epoch (for the shuffles); call before each epoch, like ``DistributedSampler``."""
        self.epoch, self._consumed = int(epoch), 0

    def _mix_key(self) -> list:
        return [[s.name, s.weight] for s in self.sources] + [self.samples_per_epoch]

    def state_dict(self) -> dict:
        """Position in the stream: epoch, seed and items yielded so far by this process (and,
        for a mix, its datasets and weights, checked on loading)."""
        state = {"epoch": self.epoch, "seed": self.seed, "consumed": self._consumed}
        if self.sampled:
            state["mix"] = self._mix_key()
        return state

    def load_state_dict(self, state: dict) -> None:
        """Resume at ``state``: the next iteration skips the items already yielded."""
        if state["seed"] != self.seed:
            raise ValueError(f"state was saved with seed {state['seed']}, this stream has seed {self.seed}")
        if self.sampled and "mix" in state and [list(x) if isinstance(x, (list, tuple)) else x for x in state["mix"]] != self._mix_key():
            raise ValueError(f"state was saved for the mix {state['mix']}, this stream mixes {self._mix_key()}")
        self.epoch, self._consumed = int(state["epoch"]), int(state["consumed"])

    def __iter__(self) -> Iterator[dict]:
        info = torch.utils.data.get_worker_info()
        worker, num_workers = (0, 1) if info is None else (info.id, info.num_workers)
        for run in _shard_runs(self.worker_clips(worker, num_workers)[self._consumed:]):
            view = self.views[run[0][0].dataset]
            members = self._read_shard(run[0][0], run)
            for shard, scene_id, start in run:
                frames = start + self.frame_step * np.arange(self.clip_len)
                decoded = {f: [members[(scene_id, int(i), f)] for i in frames] for f in view.fields}
                item = view.assemble(scene_id, frames, decoded)
                if self.mixed:
                    item["dataset"] = self.sources[shard.dataset].name
                self._consumed += 1
                yield item
        self._consumed = 0

    def _read_shard(self, shard: Shard, run: list) -> dict:
        """Stream one shard, keeping only the members of frames the clips in ``run`` use, and decode
        them (:meth:`~dynamicverse.io.reader.Dataset.read_frames`, which serves the review):
        ``{(scene_id, frame, field): decoded member}``."""
        from webdataset.gopen import gopen
        from webdataset.tariterators import tar_file_iterator

        wanted = {
            (scene_id, int(start + self.frame_step * t))
            for _, scene_id, start in run
            for t in range(self.clip_len)
        }
        view = self.views[shard.dataset]
        dataset, fields = view.dataset, view.fields
        rgb_format = dataset.manifest["rgb_format"]
        url = fs.join(dataset.root, shard.name)
        members: dict = {}
        stream = gopen(url, "rb")
        try:
            for entry in tar_file_iterator(stream, skip_meta=None):
                name = entry["fname"]
                match = _KEY.match(name)
                suffix = name.rsplit(".", 1)[-1]
                if suffix in codecs.PICKLE_EXTENSIONS:
                    raise ShardError(f"refusing pickle member {name!r}: shards are data, never code", file=url, field=suffix)
                if match is None:
                    raise ShardError(f"unexpected member {name!r} (expected '<scene>/<frame:06d>.<field>')", file=url)
                scene_id, frame_str = match["key"].rsplit("/", 1)
                field = codecs.field_of_member(match["suffix"], rgb_format)
                if (scene_id, int(frame_str)) in wanted and field in fields:
                    members[(scene_id, int(frame_str), field)] = entry["data"]
        except (OSError, EOFError, ValueError) as err:
            if isinstance(err, ShardError):
                raise
            raise ShardError(f"cannot read tar stream: {err}", file=url) from None
        finally:
            stream.close()
        missing = [(s, f) for s, f in sorted(wanted) for fld in fields if (s, f, fld) not in members]
        if missing:
            scene_id, frame = missing[0]
            raise ShardError(f"{len(missing)} members missing from the shard, first at {scene_id}/{frame:06d}", file=url, scene=scene_id, frame=frame)
        decoded: dict = {}
        for scene_id in sorted({s for s, _ in wanted}):
            frames = sorted(f for s, f in wanted if s == scene_id)
            stored = {(f, fld): members[(scene_id, f, fld)] for f in frames for fld in fields}
            served = dataset.read_frames(scene_id, frames, fields, members=stored)
            decoded.update(((scene_id, f, fld), value) for fld in fields for f, value in zip(frames, served[fld]))
        return decoded
