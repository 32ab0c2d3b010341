"""Moving-object masks before bundle adjustment: the reconstruction of unannotated video with
and without the ``objects`` stage's masks as Stage I's semantic masks (paper section 3.1).

For each case of the synthetic suite (``dynamicverse.reconstruction.suite.SUITE``: frames, a
depth prior corrupted like a real one, no annotations), runs the ``objects`` stage's offline
default (``objects.offline = "motion"``: :func:`dynamicverse.objects.motion.motion_objects`
on DIS flow, its default :class:`~dynamicverse.objects.motion_config.MotionConfig`) on the
frames, then :func:`dynamicverse.reconstruct` three times: without semantic masks (the
pipeline before the stage order changed), with the objects' masks (the pipeline now), and
with the true moving pixels (an oracle, for reference). Prints per case and as means: the
objects found, the IoU of the objects' masks with the true moving pixels, and for each run
the IoU of the stored dynamic mask with them, ATE (Sim(3), m), RPE rotation (deg, delta 1),
depth AbsRel and the time; then the ratio "with objects / without" of the means.

Usage: python benchmarks/object_masks_ba.py [--frames 24] [--height 128] [--width 224] [--cases NAME ...]
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

RUNS = ("none", "objects", "truth")
COLUMNS = ("mask_iou", "ate", "rpe_rot", "abs_rel", "seconds")


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two (T, H, W) bool masks over the whole video (1.0 when both are empty)."""
    union = (a | b).sum()
    return float((a & b).sum() / union) if union else 1.0


def object_masks(frames: np.ndarray) -> tuple[np.ndarray, int]:
    """``((T, H, W) bool pixels of the moving objects, number of objects)`` as the ``objects``
    stage's offline default finds them on ``frames`` (T, H, W, 3) uint8."""
    from dynamicverse.models import FlowCache, get_flow_model
    from dynamicverse.objects.motion import motion_objects
    from dynamicverse.objects.stage import ObjectsConfig

    cfg = ObjectsConfig()
    flow = FlowCache(get_flow_model(cfg.flow_model, **cfg.flow_model_options), frames)
    instance, _ = motion_objects(flow, frames.shape[:3], cfg.motion, min_track_frames=cfg.min_track_frames, frames=frames)
    return instance > 0, int(instance.max())


def run_case(case, frames: int, height: int, width: int) -> dict:
    """The three reconstructions of one case and their scores."""
    from dynamicverse.reconstruction.api import reconstruct
    from dynamicverse.reconstruction.suite import build_case, evaluate

    data = build_case(case, frames, height, width)
    found, count = object_masks(data.frames)
    out = {"found": count, "found_iou": iou(found, data.dynamic_mask)}
    for run, masks in zip(RUNS, (None, found, data.dynamic_mask)):
        tick = time.perf_counter()
        result = reconstruct(data.frames, depth_prior=data.depth_prior, K_prior=data.K_prior, masks=masks)
        seconds = time.perf_counter() - tick
        m = evaluate(data, K=result.K[0], cam2world=result.cam2world, depth=result.depth, dynamic_mask=result.dynamic_mask)
        out[run] = {**{k: m[k] for k in ("mask_iou", "ate", "rpe_rot", "abs_rel")}, "seconds": seconds}
    return out


def row(name: str, r: dict) -> str:
    cells = [name, str(r["found"]), f"{r['found_iou']:.3f}"]
    for run in RUNS:
        cells += [f"{r[run]['mask_iou']:.3f}", f"{r[run]['ate']:.4f}", f"{r[run]['rpe_rot']:.3f}", f"{r[run]['abs_rel']:.4f}", f"{r[run]['seconds']:.1f}"]
    return "| " + " | ".join(cells) + " |"


def main() -> None:
    from dynamicverse.reconstruction.suite import SUITE

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--width", type=int, default=224)
    parser.add_argument("--cases", nargs="+", help="suite case names (default: all five)")
    args = parser.parse_args()
    warnings.simplefilter("ignore")
    cases = [c for c in SUITE if not args.cases or c.name in args.cases]
    header = ["case", "objects", "objects IoU"] + [f"{c} ({run})" for run in RUNS for c in ("mask IoU", "ATE m", "RPE-rot deg", "AbsRel", "s")]
    print(f"{args.frames} frames at {args.height} x {args.width}; semantic masks: none / the objects stage's / the true moving pixels\n")
    print("| " + " | ".join(header) + " |\n|" + "---|" * len(header), flush=True)
    results = {}
    for case in cases:
        results[case.name] = run_case(case, args.frames, args.height, args.width)
        print(row(case.name, results[case.name]), flush=True)
    mean = {"found": f"{np.mean([r['found'] for r in results.values()]):.1f}", "found_iou": float(np.mean([r["found_iou"] for r in results.values()]))}
    for run in RUNS:
        mean[run] = {k: float(np.mean([r[run][k] for r in results.values()])) for k in COLUMNS}
    print(row("mean", mean))
    ratios = ", ".join(f"{k} {mean['objects'][k] / mean['none'][k]:.2f}x" for k in ("ate", "rpe_rot", "abs_rel", "seconds"))
    print(f"\nwith the objects' masks / without (means): {ratios}; dynamic-mask IoU {mean['none']['mask_iou']:.3f} -> {mean['objects']['mask_iou']:.3f}")


if __name__ == "__main__":
    main()
