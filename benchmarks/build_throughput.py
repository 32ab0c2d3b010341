"""Build throughput of the pipeline runner with the offline backends (not a test).

The same synthetic videos (the ``synthetic`` builder with ``as_video`` and a corrupted depth
prior, as in the demo: every scene runs all five stages of dynamic bundle adjustment and the
semantic stages) are built three times into fresh folders: in this process (1 worker), with 2
local worker processes, and as Ray tasks on a local 2-CPU Ray instance. Prints frames per second of each (median of
``--repeats``), the ratios against 1 worker, and checks that the three datasets are identical.

Usage: python benchmarks/build_throughput.py [--scenes 4] [--frames 24] [--size 128x224] [--repeats 1]
"""

from __future__ import annotations

import argparse
import hashlib
import os
import statistics
import tempfile
import time
import warnings


def dataset_digest(out: str) -> str:
    """sha256 over the dataset's shards, catalog parts and snapshots (not the per-scene tables,
    whose rows carry times, nor the build's working folders)."""
    from dynamicverse.io.records import EXCLUSIONS, FAILURES
    from dynamicverse.io.snapshot import dataset_entries

    h = hashlib.sha256()
    for name in dataset_entries(out):
        if name not in (FAILURES, EXCLUSIONS):
            with open(os.path.join(out, name), "rb") as f:
                h.update(name.encode() + f.read())
    return h.hexdigest()


def timed_build(source: str, root: str, out: str, options: dict, **kwargs) -> tuple[float, int, str]:
    """Seconds, frames and dataset digest of one build from scratch."""
    from dynamicverse.pipeline import build

    start = time.perf_counter()
    report = build(source, root, out, builder_options=options, progress=False, **kwargs)
    seconds = time.perf_counter() - start
    if report.failed:
        raise SystemExit(f"build failed: {report.failed}")
    return seconds, report.frames, dataset_digest(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--size", default="128x224")
    parser.add_argument("--repeats", type=int, default=1)
    args = parser.parse_args()
    warnings.simplefilter("ignore")
    from dynamicverse.builders.synthetic import write_scene_list
    from dynamicverse.cli.demo import demo_scenes

    height, width = (int(v) for v in args.size.split("x"))
    options = {"as_video": True, "depth_prior": "corrupted"}
    runs = {"1 worker": {"workers": 1}, "2 workers": {"workers": 2}, "ray, 2 CPUs": {"workers": 2, "executor": "ray"}}
    with tempfile.TemporaryDirectory() as tmp:
        root = os.path.join(tmp, "source")
        write_scene_list(root, demo_scenes(args.scenes, args.frames, height, width))
        results = {}
        for name, kwargs in runs.items():
            times, digests = [], set()
            for r in range(args.repeats):
                seconds, frames, digest = timed_build("synthetic", root, os.path.join(tmp, f"out-{len(results)}-{r}"), options, **kwargs)
                times.append(seconds)
                digests.add(digest)
            results[name] = (statistics.median(times), frames, digests)
    print(f"{args.scenes} synthetic videos x {args.frames} frames at {height}x{width}, all five reconstruction stages, "
          f"median of {args.repeats}:")
    base = results["1 worker"][0]
    for name, (seconds, frames, _) in results.items():
        print(f"  {name:<12} {seconds:7.1f} s  {frames / seconds:6.2f} frames/s  {base / seconds:5.2f}x")
    identical = len(set.union(*(d for _, _, d in results.values()))) == 1
    print(f"  datasets identical across executors: {identical}")


if __name__ == "__main__":
    main()
