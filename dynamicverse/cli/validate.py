"""``dynamicverse validate PATH``: decode everything, check schema and checksums; exit 1 on problems."""

from __future__ import annotations

import sys


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("validate", help="decode every sample and check schema and checksums (exit 1 on problems)")
    parser.add_argument("path", help="dataset directory or URL")
    parser.set_defaults(run=run)


def run(args) -> int:
    from dynamicverse.io.validate import validate_dataset

    report = validate_dataset(args.path, progress=sys.stderr.isatty())
    for problem in report.problems:
        print(f"problem: {problem}")
    status = "OK" if report.ok else f"{len(report.problems)} problem(s)"
    print(f"{args.path}: {report.scenes} scenes, {report.frames} frames, {report.shards} shards checked: {status}")
    return 0 if report.ok else 1
