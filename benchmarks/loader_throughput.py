"""Loader throughput on synthetic 480x854 scenes (not a timed test: prints figures and ratios).

Measures, on the same shards, in one process:
  * ClipDataset clips/s (T=16, rgb + depth + camera + masks), DataLoader with 0 and 2 workers;
  * the floor: a hand-written loop reading the same tar members with webdataset's tar
    iterator and decoding them with OpenCV (no catalog, no item assembly);
  * Hugging Face ``datasets``' webdataset loader over the same shards;
  * random-access clip latency (p50, p95), bytes per frame, write throughput.

Usage: python benchmarks/loader_throughput.py [--scenes 4] [--frames 48] [--repeats 3]
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import statistics
import tempfile
import time

import cv2
import numpy as np
import torch

from dynamicverse import open_dataset, write_dataset
from dynamicverse.io import codecs
from dynamicverse.loaders import ClipDataset
from dynamicverse.schemas import Scene
from dynamicverse.synthetic import make_scene

CLIP = 16
MODALITIES = ["rgb", "depth", "camera", "instance_mask", "dynamic_mask"]


def median_rate(fn, count: int, repeats: int) -> float:
    """Median over ``repeats`` runs of ``count / seconds``."""
    rates = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        rates.append(count / (time.perf_counter() - start))
    return statistics.median(rates)


def floor_loop(shards: list[str]) -> int:
    """Read every member with webdataset's tar iterator, decode with OpenCV, group into clips."""
    from webdataset.tariterators import tar_file_iterator

    clips, frames = 0, []
    for shard in shards:
        with open(shard, "rb") as stream:
            sample: dict = {}
            for entry in tar_file_iterator(stream):
                key, suffix = entry["fname"].split(".", 1)
                buf = np.frombuffer(entry["data"], np.uint8)
                if suffix == "rgb.jpg":
                    sample["rgb"] = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].transpose(2, 0, 1).copy()
                elif suffix == "depth.png":
                    sample["depth"] = codecs.decode_depth_levels(cv2.imdecode(buf, cv2.IMREAD_UNCHANGED))
                elif suffix in ("mask.png", "dynamic.png"):
                    sample[suffix] = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
                elif suffix == "camera.json":
                    sample["camera"] = json.loads(entry["data"])
                    frames.append(sample)
                    sample = {}
                    if len(frames) == CLIP:
                        np.stack([f["rgb"] for f in frames]), np.stack([f["depth"] for f in frames])
                        clips, frames = clips + 1, []
    return clips


def hf_loop(hf_dataset) -> int:
    clips, frames = 0, []
    for sample in hf_dataset:
        rgb = np.asarray(sample["rgb.jpg"]).transpose(2, 0, 1)
        depth = codecs.decode_depth_levels(np.asarray(sample["depth.png"]))
        np.asarray(sample["mask.png"]), np.asarray(sample["dynamic.png"])
        frames.append((rgb, depth))
        if len(frames) == CLIP:
            np.stack([f[0] for f in frames]), np.stack([f[1] for f in frames])
            clips, frames = clips + 1, []
    return clips


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--frames", type=int, default=48, help="frames per scene (a multiple of 16)")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    out = tempfile.mkdtemp(prefix="dv-bench-")
    root = os.path.join(out, "ds")

    print(f"rendering {args.scenes} synthetic scenes of {args.frames} frames at 480x854 ...")
    rendered = [make_scene(seed, args.frames, 480, 854, num_objects=3) for seed in range(args.scenes)]
    frames = [list(s.frames) for s in rendered]
    raw_bytes = sum(f.rgb.nbytes + f.depth.nbytes + f.instance_mask.nbytes + f.dynamic_mask.nbytes for fs in frames for f in fs)

    start = time.perf_counter()
    report = write_dataset([Scene(s.info, fs) for s, fs in zip(rendered, frames)], root)
    write_s = time.perf_counter() - start
    n_frames = report.frames
    ds = open_dataset(root)
    member_bytes = {f: float(np.mean(ds.frames[f"{f}_size"].to_numpy())) for f in ("rgb", "depth", "instance_mask", "dynamic_mask", "camera")}
    shards = sorted(glob.glob(os.path.join(root, "shard-*.tar")))

    clips = ClipDataset(root, CLIP, modalities=MODALITIES)
    n_clips = len(clips)

    def run_loader(workers: int):
        def go():
            # Items, not batches, like the two baselines (batch_size=None: no collate copy).
            loader = torch.utils.data.DataLoader(clips, batch_size=None, num_workers=workers)
            for _ in loader:
                pass
        return go

    print(f"measuring ({args.repeats} repeats, medians) ...")
    floor = median_rate(lambda: floor_loop(shards), n_clips, args.repeats)
    ours0 = median_rate(run_loader(0), n_clips, args.repeats)
    ours2 = median_rate(run_loader(2), n_clips, args.repeats)

    os.environ["HF_DATASETS_OFFLINE"] = "1"
    import datasets

    datasets.disable_progress_bars()
    start = time.perf_counter()
    hf = datasets.load_dataset("webdataset", data_files={"train": shards}, split="train", cache_dir=os.path.join(out, "hf"))
    hf_prepare_s = time.perf_counter() - start
    hf_rate = median_rate(lambda: hf_loop(hf), n_clips, args.repeats)

    random_access = ClipDataset(root, CLIP, stride=1, modalities=MODALITIES)
    rng = np.random.default_rng(0)
    latencies = []
    for index in rng.integers(0, len(random_access), 30):
        start = time.perf_counter()
        random_access[int(index)]
        latencies.append((time.perf_counter() - start) * 1000)

    print()
    print(f"dataset: {n_frames} frames 480x854 in {len(shards)} shard(s), {n_clips} clips of T={CLIP}")
    print(f"bytes per frame: {report.bytes / n_frames / 1e3:.1f} kB  (" + ", ".join(f"{k} {v / 1e3:.1f} kB" for k, v in member_bytes.items()) + ")")
    print(f"write: {raw_bytes / write_s / 1e6:.1f} MB/s of raw arrays, {report.bytes / write_s / 1e6:.1f} MB/s of shards, {n_frames / write_s:.1f} frames/s")
    print(f"{'loader':<44}{'clips/s':>9}{'vs floor':>10}")
    rows = [
        ("floor: webdataset tar iterator + OpenCV", floor),
        ("ClipDataset, DataLoader num_workers=0", ours0),
        ("ClipDataset, DataLoader num_workers=2", ours2),
        ("datasets webdataset loader (after prepare)", hf_rate),
    ]
    for name, rate in rows:
        print(f"{name:<44}{rate:>9.2f}{rate / floor:>9.2f}x")
    print(f"datasets prepare (tar -> Arrow cache): {hf_prepare_s:.1f} s")
    print(f"ClipDataset (0 workers) vs datasets: {ours0 / hf_rate:.2f}x")
    print(f"random-access clip latency: p50 {np.percentile(latencies, 50):.0f} ms, p95 {np.percentile(latencies, 95):.0f} ms")


if __name__ == "__main__":
    main()
