"""The catalog at the corpus' scale: open, loader construction, first item, append, workers' memory.

A real small dataset is written with ``write_dataset`` (synthetic scenes of 136 frames, the
corpus' mean; ``--per-shard`` scenes per shard, ~800 frames a shard as with 256 MiB shards of
480p video), then its catalog is replicated to ``--frames`` frames as a writer would have made
it: each replica is one more shard with its own frames part and distinct scene ids, all
committed as one version; every ``REAL_EVERY``-th replica is a real copy of the shard with its
members renamed for those ids, the others symbolic links to it (never read: the items the
probes read are drawn from the real copies, spread over the whole catalog). Then, each
in a fresh process so that memory is its own:

- ``open``: ``open_dataset`` (seconds; RSS and USS added, MB);
- ``loader``: ``ClipDataset(ds, clip_len=16)`` with the default modalities (seconds; RSS/USS);
- ``first item``: the loader's item 0, and the median of 20 random items (ms);
- ``baseline``: reading the whole frames catalog into memory (``Dataset.frames``), what every
  open cost before catalogs were read lazily: the ratio of ``open`` against it;
- ``append``: ``write_dataset([one 100-frame scene], mode="append")`` into the big dataset (s);
- ``merge``: ``merge([big dataset, a one-scene node output], out)``: seconds, and the bytes it
  wrote (everything else is hard-linked);
- ``workers``: what the catalog costs the main process plus its DataLoader workers, 8 workers
  against 1 (``fork`` and ``spawn``), after each worker read ``ITEMS_PER_WORKER`` clips of
  different shards and the epoch ended (nothing in flight): :func:`catalog_memory_mb` of them
  all (PSS of anonymous memory and of the dataset's mapped files, dynamicverse's shared-memory
  files counted whole), minus the same with the one-shard dataset the big one was replicated
  from (the interpreter, torch and decoding buffers of each worker are not the catalog's) (MB,
  ratio; medians of ``--repeats`` runs).

Targets at 1.4x10^7 frames (issue 11): open <= 2 s and <= 300 MB; loader <= 2 s; first item
<= 100 ms; append <= 2 s; 8 workers <= 1.5x one.

Usage: python benchmarks/catalog_scale.py [--frames 1000000] [--per-shard 6] [--keep DIR] [--contexts fork spawn]
       python benchmarks/catalog_scale.py --frames 14000000      # the corpus' size (~6 GB of catalog)
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

FRAMES_PER_SCENE = 136
#: Every this many replicas is a real copy of the shard with its members renamed for the
#: replica's scene ids (the others are symbolic links, never read): the items the probes read
#: are drawn from those, spread over the whole catalog, and decode as real members.
REAL_EVERY = 256
#: Items each DataLoader worker of the memory probes reads (clips of different shards).
ITEMS_PER_WORKER = 4


def memory_mb(pid: int | str = "self") -> dict[str, float]:
    """RSS, PSS and USS (private pages) of a process, MB (``/proc/<pid>/smaps_rollup``)."""
    fields = {}
    with open(f"/proc/{pid}/smaps_rollup", encoding="ascii") as f:
        for line in f:
            parts = line.split()
            if len(parts) == 3 and parts[2] == "kB":
                fields[parts[0].rstrip(":")] = int(parts[1]) / 1024
    return {"rss": fields["Rss"], "pss": fields["Pss"], "uss": fields["Private_Clean"] + fields["Private_Dirty"]}


def catalog_memory_mb(pids, root: str) -> float:
    """What main process ``pids[0]`` and its workers ``pids[1:]`` hold that can be the catalog's, MB: the PSS of
    their anonymous memory (heap, allocator arenas, Python objects) and of the dataset's files
    they map, plus dynamicverse's ``/dev/shm`` files (the arrays and scenes table that spawned
    workers map) counted whole, once: a shared-memory file holds its pages whether mapped or
    not, and the PSS of its mapped part depends on who touched which page. Left out: shared
    libraries and Python's own files (their PSS moves with whatever other processes on the
    machine map them) and other shared memory (torch's batch buffers, semaphores)."""
    import glob

    total = 0.0
    for pid in pids:
        kind = None
        with open(f"/proc/{pid}/smaps", encoding="ascii", errors="replace") as f:
            for line in f:
                parts = line.split()
                if "-" in parts[0] and not parts[0].endswith(":"):
                    path = parts[5] if len(parts) > 5 else ""
                    kind = "anon" if not path.startswith("/") else "catalog" if path.startswith(root + os.sep) else None
                elif kind and parts[0] == "Pss:":
                    total += int(parts[1]) / 1024
    files = [f for f in glob.glob(os.path.join("/dev/shm", "dynamicverse-*")) if f"-{pids[0]}-" in os.path.basename(f)]
    return total + sum(os.path.getsize(f) for f in files) / 2**20


def write_base(root: str, scenes: int) -> None:
    """The real small dataset: ``scenes`` synthetic scenes of 136 frames in one shard."""
    from dynamicverse import write_dataset
    from dynamicverse.synthetic import make_scene

    write_dataset((make_scene(seed, FRAMES_PER_SCENE, 24, 32, num_objects=2) for seed in range(scenes)), root)


def replicate(root: str, target_frames: int) -> int:
    """Replicate ``root``'s one shard and its catalog rows until the dataset has at least
    ``target_frames`` frames, committing the result as its next version. Returns the frames."""
    import pyarrow as pa
    import pyarrow.compute as pc

    from dynamicverse.io import layout
    from dynamicverse.io import snapshot as snapshots
    from dynamicverse.io.atomic import write_arrow_atomic
    from dynamicverse.io.catalog import write_scenes_part
    from dynamicverse.io.reader import open_dataset
    from dynamicverse.io.tarshard import sha256_of

    ds = open_dataset(root, review=False)
    base = ds.manifest
    (shard,) = base["shards"]
    frames, scenes = ds.frames, ds.scenes
    replicas = -(-target_frames // frames.num_rows)
    shard_entries, frame_parts, scene_tables = [], [], []
    pristine = os.path.join(os.path.dirname(root), "base-shard.tar")
    os.replace(os.path.join(root, shard["name"]), pristine)
    for r in range(replicas):
        name = layout.shard_name(r)
        suffix = f"-r{r:06d}"
        entry = {**shard, "name": name}
        if r % REAL_EVERY == 0:
            renamed_copy(pristine, os.path.join(root, name), suffix)
            entry.update(bytes=os.path.getsize(os.path.join(root, name)), sha256=sha256_of(os.path.join(root, name)))
        else:
            os.symlink(os.path.relpath(pristine, root), os.path.join(root, name))
        ids = pc.binary_join_element_wise(frames["scene_id"], pa.scalar(suffix), "")
        keys = pc.binary_join_element_wise(ids, pc.utf8_slice_codeunits(frames["key"], -6), "/")
        part = frames.set_column(frames.schema.get_field_index("scene_id"), "scene_id", ids)
        part = part.set_column(part.schema.get_field_index("key"), "key", keys)
        part = part.set_column(part.schema.get_field_index("shard"), "shard", pa.array([name] * part.num_rows, pa.string()))
        part_name = layout.frames_part_name(name)
        write_arrow_atomic(part, os.path.join(root, part_name))
        frame_parts.append({"name": part_name, "rows": part.num_rows, "sha256": sha256_of(os.path.join(root, part_name))})
        shard_entries.append(entry)
        scene_tables.append(scenes.set_column(0, "scene_id", pc.binary_join_element_wise(scenes["scene_id"], pa.scalar(suffix), "")))
    version = base["version"] + 1
    all_scenes = pa.concat_tables(scene_tables)
    scenes_part = write_scenes_part(all_scenes, root, version)
    snapshot = {**base, "version": version, "parent": base["version"], "operation": "benchmark replication",
                "num_scenes": all_scenes.num_rows, "num_frames": replicas * frames.num_rows, "shards": shard_entries,
                "catalog": {"scenes": [scenes_part], "frames": frame_parts}}
    snapshots.commit(root, snapshot)
    for stale in snapshots.referenced_files(base) - snapshots.referenced_files(snapshot):
        os.remove(os.path.join(root, stale))
    return replicas * frames.num_rows


def renamed_copy(source: str, path: str, suffix: str) -> None:
    """Copy the tar shard ``source`` to ``path`` with each member's scene id suffixed, its
    members at the same offsets (names stay under 100 bytes: one 512-byte header each)."""
    import tarfile

    with tarfile.open(source) as src, tarfile.open(path, "w", format=tarfile.USTAR_FORMAT) as dst:
        for member in src:
            scene, rest = member.name.split("/", 1)
            renamed = tarfile.TarInfo(f"{scene}{suffix}/{rest}")
            renamed.size, renamed.mtime, renamed.mode = member.size, member.mtime, member.mode
            dst.addfile(renamed, src.extractfile(member))
    with tarfile.open(source) as a, tarfile.open(path) as b:
        if [m.offset_data for m in a] != [m.offset_data for m in b]:
            raise RuntimeError(f"renamed copy {path} moved members: the catalog offsets would not match")


def readable_clips(clips, per_shard: int):
    """Positions of the clips whose scenes lie in the real copies of the shard (``REAL_EVERY``)."""
    import numpy as np

    return np.flatnonzero((clips.indexes[0].scene // per_shard) % REAL_EVERY == 0)


PROBE = r"""
import json, os, statistics, sys, time
sys.path.insert(0, {bench!r})
from catalog_scale import memory_mb, readable_clips
import numpy as np, pyarrow, torch, dynamicverse.io.reader, dynamicverse.loaders
from dynamicverse import open_dataset
from dynamicverse.loaders import ClipDataset
out = {{}}
m0 = memory_mb()
t = time.perf_counter(); ds = open_dataset({root!r}); out["open_s"] = time.perf_counter() - t
m1 = memory_mb(); out["open_rss_mb"], out["open_uss_mb"] = m1["rss"] - m0["rss"], m1["uss"] - m0["uss"]
out["scenes"], out["frames"] = len(ds), ds.num_frames
t = time.perf_counter(); clips = ClipDataset(ds, clip_len=16); out["loader_s"] = time.perf_counter() - t
m2 = memory_mb(); out["loader_rss_mb"], out["loader_uss_mb"] = m2["rss"] - m1["rss"], m2["uss"] - m1["uss"]
out["clips"] = len(clips)
t = time.perf_counter(); clips[0]; out["first_item_ms"] = 1000 * (time.perf_counter() - t)
rng = np.random.default_rng(0); times = []
for i in rng.choice(readable_clips(clips, {per_shard}), 20):
    t = time.perf_counter(); clips[int(i)]; times.append(1000 * (time.perf_counter() - t))
out["random_item_ms"] = statistics.median(times)
if {baseline}:
    t = time.perf_counter(); ds.frames; out["baseline_s"] = time.perf_counter() - t
    out["baseline_rss_mb"] = memory_mb()["rss"] - m2["rss"]
print(json.dumps(out))
"""

WORKERS = r"""
import json, os, sys, time
sys.path.insert(0, {bench!r})
from catalog_scale import catalog_memory_mb, readable_clips
import torch
from dynamicverse.loaders import ClipDataset, collate
if __name__ == "__main__":
    clips = ClipDataset({root!r}, clip_len=16)
    readable = readable_clips(clips, {per_shard})
    items = readable[::max(1, len(readable) // (ITEMS_PER_WORKER * {workers}))][:ITEMS_PER_WORKER * {workers}].tolist()
    loader = torch.utils.data.DataLoader(clips, batch_size=1, num_workers={workers}, multiprocessing_context={context!r},
                                         collate_fn=collate, persistent_workers=True, sampler=items)
    it = iter(loader)
    assert sum(1 for _ in it) == len(items)  # the epoch read to its end: each worker read its share, none is in flight
    time.sleep(1)
    pids = [os.getpid(), *(w.pid for w in it._workers)]
    print(json.dumps({{"mb": catalog_memory_mb(pids, os.path.realpath({root!r})), "workers": len(pids) - 1}}))
""".replace("ITEMS_PER_WORKER", str(ITEMS_PER_WORKER))


def run_probe(code: str) -> dict:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    if out.returncode:
        raise SystemExit(f"probe failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=1_000_000, help="catalog size to replicate to (1.4e7: the corpus)")
    parser.add_argument("--per-shard", type=int, default=6, help="scenes of 136 frames per shard")
    parser.add_argument("--keep", help="build the dataset here and keep it (default: a temporary folder, removed)")
    parser.add_argument("--repeats", type=int, default=3, help="runs of each workers' memory probe (medians)")
    parser.add_argument("--no-workers", action="store_true", help="skip the workers' memory probes (the slow part)")
    parser.add_argument("--contexts", nargs="+", default=["fork", "spawn"], choices=["fork", "spawn", "forkserver"],
                        help="DataLoader start methods the workers' probes use")
    parser.add_argument("--no-baseline", action="store_true", help="skip reading the whole frames catalog (memory: ~0.4 KB a frame)")
    args = parser.parse_args()
    bench = os.path.dirname(os.path.abspath(__file__))
    work = args.keep or tempfile.mkdtemp(prefix="catalog_scale_")
    root = os.path.join(work, "ds")
    try:
        tick = time.perf_counter()
        if not os.path.exists(root):
            write_base(root, args.per_shard)
            replicate(root, args.frames)
        print(f"dataset: {root}, set up in {time.perf_counter() - tick:.0f} s")
        probe = run_probe(PROBE.format(bench=bench, root=root, baseline=not args.no_baseline, per_shard=args.per_shard))
        print(f"catalog: {probe['scenes']:,} scenes, {probe['frames']:,} frames, {probe['clips']:,} clips of 16")
        print(f"open_dataset:          {probe['open_s']:.2f} s, RSS +{probe['open_rss_mb']:.0f} MB, USS +{probe['open_uss_mb']:.0f} MB")
        print(f"ClipDataset(ds, 16):   {probe['loader_s']:.2f} s, RSS +{probe['loader_rss_mb']:.0f} MB, USS +{probe['loader_uss_mb']:.0f} MB")
        print(f"first item:            {probe['first_item_ms']:.0f} ms; random items: median {probe['random_item_ms']:.0f} ms")
        if "baseline_s" in probe:
            print(f"baseline (whole frames catalog in memory, as every open did before): {probe['baseline_s']:.2f} s, "
                  f"RSS +{probe['baseline_rss_mb']:.0f} MB; open is {probe['baseline_s'] / probe['open_s']:.1f}x faster")
        from dynamicverse import write_dataset
        from dynamicverse.pipeline.building import merge
        from dynamicverse.synthetic import make_scene

        appends = []
        for seed in range(3):
            scene = make_scene(10**6 + 10 * os.getpid() + seed, 100, 24, 32, num_objects=2)  # an id the dataset lacks
            tick = time.perf_counter()
            write_dataset([scene], root, mode="append")
            appends.append(time.perf_counter() - tick)
        print(f"append one 100-frame scene: median {statistics.median(appends):.2f} s of {len(appends)}")
        node, merged = os.path.join(work, "node1"), os.path.join(work, "merged")
        write_dataset([make_scene(2 * 10**6 + os.getpid(), 100, 24, 32, num_objects=2)], node, mode="overwrite")
        tick = time.perf_counter()
        merge([root, node], merged)
        merge_s = time.perf_counter() - tick
        written = sum(os.path.getsize(os.path.join(d, f)) for d, _, files in os.walk(merged) for f in files
                      if os.stat(os.path.join(d, f)).st_nlink == 1)
        print(f"merge of this dataset and a one-scene node output (nothing rewritten): {merge_s:.2f} s, "
              f"{written / 1e6:.1f} MB written (the rest hard-linked)")
        shutil.rmtree(merged)
        small = os.path.join(work, "small")
        if not os.path.exists(small):
            write_base(small, args.per_shard)
        for context in () if args.no_workers else args.contexts:
            cost = {}
            for workers in (1, 8):
                runs = [(run_probe(WORKERS.format(bench=bench, root=root, workers=workers, context=context, per_shard=args.per_shard))["mb"],
                         run_probe(WORKERS.format(bench=bench, root=small, workers=workers, context=context, per_shard=args.per_shard))["mb"])
                        for _ in range(args.repeats)]
                cost[workers] = statistics.median(big - base for big, base in runs)
                print(f"workers ({context}, {workers}): memory of main + workers (catalog_memory_mb) minus the same with the one-shard dataset, "
                      f"median of {len(runs)}: the catalog costs {cost[workers]:.0f} MB ("
                      + ", ".join(f"{big:.0f} - {base:.0f}" for big, base in runs) + ")")
            ratio = f"{cost[8] / cost[1]:.2f}x" if cost[1] > 10 else "(not measurable: the one-worker cost is within the noise)"
            print(f"workers ({context}): the catalog in 8 workers costs {ratio} what it costs in 1")
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
