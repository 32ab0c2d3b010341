"""``dynamicverse info PATH``: what a dataset holds."""

from __future__ import annotations


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("info", help="summarise a dataset: scenes, frames, objects, categories, bytes")
    parser.add_argument("path", help="dataset directory or URL")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.set_defaults(run=run)


def summarize(path: str) -> dict:
    """Counts of a dataset, as printed by ``dynamicverse info``."""
    from collections import Counter

    from dynamicverse.io.reader import open_dataset

    ds = open_dataset(path)
    scenes = ds.scenes.to_pylist()
    categories = Counter(obj["category"] for row in scenes for obj in row["objects"])
    return {
        "path": str(path),
        "schema_version": ds.manifest["schema_version"],
        "scenes": len(scenes),
        "frames": ds.frames.num_rows,
        "objects": sum(categories.values()),
        "categories": dict(sorted(categories.items())),
        "sources": dict(sorted(Counter(row["source"] for row in scenes).items())),
        "shards": len(ds.manifest["shards"]),
        "bytes": sum(s["bytes"] for s in ds.manifest["shards"]),
    }


def run(args) -> int:
    import json

    summary = summarize(args.path)
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print(f"{summary['path']}  (schema {summary['schema_version']})")
    print(f"  scenes      {summary['scenes']}")
    print(f"  frames      {summary['frames']}")
    print(f"  objects     {summary['objects']}")
    print(f"  shards      {summary['shards']}  ({summary['bytes'] / 1e6:.1f} MB)")
    print("  sources     " + (", ".join(f"{k} ({v})" for k, v in summary["sources"].items()) or "-"))
    print("  categories  " + (", ".join(f"{k} ({v})" for k, v in summary["categories"].items()) or "-"))
    return 0
