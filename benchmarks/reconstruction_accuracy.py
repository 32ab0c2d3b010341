"""Ablation of dynamic bundle adjustment on the synthetic suite (like the paper's Table A3).

For each of the five cases of ``dynamicverse.reconstruction.suite.SUITE`` (with and without
semantic masks of the moving objects), prints the metrics after the depth prior and after each
stage, and the mean over cases, as Markdown tables (copied into docs/reconstruction.md).

Usage: python benchmarks/reconstruction_accuracy.py [--frames 24] [--height 128] [--width 224]
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np

from dynamicverse.reconstruction.suite import SUITE, ablation, build_case

COLUMNS = ["ate", "rpe_trans", "rpe_rot", "abs_rel", "delta1", "focal_error", "mask_iou"]


def table(rows: list[tuple[str, dict]]) -> str:
    lines = ["| after | ATE (m) | RPE trans (m) | RPE rot (deg) | AbsRel | δ<1.25 | focal error | mask IoU |",
             "|---|---|---|---|---|---|---|---|"]
    for name, m in rows:
        cells = ["-" if np.isnan(m[c]) else f"{m[c]:.4f}" for c in COLUMNS]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--width", type=int, default=224)
    args = parser.parse_args()
    warnings.simplefilter("ignore")
    for semantic in (True, False):
        per_case = []
        for case in SUITE:
            data = build_case(case, args.frames, args.height, args.width)
            rows, timings = ablation(data, semantic=semantic)
            per_case.append(rows)
            print(f"\n### {case.name} ({case.camera_motion} camera), semantic masks: {semantic}, {timings['total']:.1f} s\n")
            print(table(rows))
        names = [name for name, _ in per_case[0]]
        mean = [(name, {c: float(np.nanmean([rows[i][1][c] for rows in per_case])) for c in COLUMNS}) for i, name in enumerate(names)]
        print(f"\n### mean over the five cases, semantic masks: {semantic}\n")
        print(table(mean))


if __name__ == "__main__":
    main()
