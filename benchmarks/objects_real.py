"""Offline moving-object recovery on real footage (the ``objects`` stage, docs/annotations.md).

Each DAVIS 2016 sequence of the shared sample (``../shared/data/davis2016``) is given to the
pipeline as a user's plain frames would be: the ``videos`` builder on a folder that holds only
its JPEG frames (annotations withheld), the ``curate`` stage, then the ``objects`` stage with
its offline defaults (no ``dynamic_mask`` artefact: the stage computes the epipolar masks
itself exactly as the ``reconstruct`` stage's masking step does, which only the ``regions``
method reads). Per sequence it prints the number of objects found and the IoU of the best
matching object with the annotated mover (per-frame IoU, mean over all frames; a frame where
the object is missing counts 0), for the default method (``offline = "motion"``) and, with
``--before``, the version-1 region tracking (``offline = "regions"``, slow: minutes per
sequence); without ``--before`` the figures measured for it at the start of this work are
printed; with ``--unrefined``, the default method once more without its appearance
refinement (``motion.refine = false``, the masks as grouped) and the ratio of the two's
seconds (``--repeat N``: medians of N runs each). The other real clips there (DAVIS 2017
``judo``, annotated on 4 frames; the KITTI frames; the first seconds of "Tears of Steel") get
object counts (and best IoU per judo instance on its annotated frames).

``--timing SEQ`` also times the ``boxes`` and ``captions`` stages on one sequence with the
objects of each method, and the ``boxes`` stage once more as it lifted points before (the whole
frame through ``depth_to_pointmap``, normals over the whole frame, rather than each object's
region) for the ratio. They need cameras and depth, which the offline reconstruction would
take minutes to make; a stand-in geometry (default intrinsics, a fixed camera, a constant 3 m
depth) is used instead: it leaves their work per object and frame unchanged, and the boxes
themselves are not scored here.

Usage: python benchmarks/objects_real.py [--data ../shared/data] [--sequences blackswan ...]
                                         [--before] [--unrefined] [--repeat N] [--timing car-shadow]
                                         [--no-others]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
import warnings
from pathlib import Path

import cv2
import numpy as np

from dynamicverse.builders.videos import VideosBuilder
from dynamicverse.objects.stage import MotionConfig, ObjectsConfig, ObjectsStage
from dynamicverse.pipeline.artefacts import SceneView
from dynamicverse.pipeline.stages import CurateStage

DAVIS16 = ("blackswan", "breakdance", "car-shadow", "horsejump-high", "kite-surf", "motocross-jump")
#: offline = "regions" (version 1) at commit 9e4462c, measured with this protocol: objects, best IoU.
BEFORE = {
    "blackswan": (140, 0.044), "breakdance": (179, 0.179), "car-shadow": (118, 0.073),
    "horsejump-high": (155, 0.355), "kite-surf": (376, 0.138), "motocross-jump": (101, 0.371),
}


def plain_frames(folder: Path, name: str, tmp: Path, **options):
    """The ``videos`` builder's scene for a folder of images (or a video file) given alone."""
    root = tmp / name
    root.mkdir()
    os.symlink(folder, root / folder.name)
    builder = VideosBuilder(root, **options)
    (scene_id,) = builder.scene_ids()
    return builder.load_scene(scene_id)


def recover(scene, offline: str, refine: bool = True) -> tuple[dict, SceneView, float]:
    """The objects stage's output on ``scene`` with method ``offline`` (``motion``: with or
    without the appearance refinement), its view and seconds."""
    view = SceneView(scene, CurateStage().run(SceneView(scene, {})))
    view.rgb_stack()  # decoding is not the stage's cost
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the epipolar masking reports its fallbacks
        out = ObjectsStage(ObjectsConfig(offline=offline, motion=MotionConfig(refine=refine))).run(view)
    return out, view, time.perf_counter() - start


def best_iou(instance: np.ndarray, truth: np.ndarray, frames=None) -> float:
    """Best over predicted ids of the per-frame IoU with ``truth`` (T, H, W) bool, mean over
    ``frames`` (all by default); frames where both are empty count 1."""
    frames = range(len(truth)) if frames is None else frames
    best = 0.0
    for k in range(1, int(instance.max()) + 1):
        ious = []
        for t in frames:
            m, g = instance[t] == k, truth[t]
            union = np.count_nonzero(m | g)
            ious.append(np.count_nonzero(m & g) / union if union else 1.0)
        best = max(best, float(np.mean(ious)))
    return best


def davis16(data: Path, sequences, before: bool, unrefined: bool, tmp: Path, repeat: int = 1) -> dict:
    rows = {}
    runs = [("motion", True)] + [("motion", False)] * unrefined + [("regions", True)] * before
    for seq in sequences:
        scene = plain_frames(data / "davis2016" / "JPEGImages" / "480p" / seq, f"d16-{seq}", tmp)
        files = sorted((data / "davis2016" / "Annotations" / "480p" / seq).glob("*.png"))
        truth = np.stack([cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) > 127 for f in files])
        row = {"frames": len(truth)}
        for offline, refine in runs:
            timed = [recover(scene, offline, refine) for _ in range(repeat)]
            out, seconds = timed[-1][0], float(np.median([r[2] for r in timed]))
            instance = out["instance_mask"]
            assert instance.shape == truth.shape, (instance.shape, truth.shape)
            row[offline if refine else "unrefined"] = (len(out["objects"]), best_iou(instance, truth), seconds)
        if not before:
            row["regions"] = (*BEFORE[seq], None)
        rows[seq] = row
        cells = [row["regions"]] + [row["unrefined"]] * unrefined + [row["motion"]]
        text = " | ".join(f"{n} | {iou:.3f} | {'-' if s is None else f'{s:.1f}'}" for n, iou, s in cells)
        ratio = f" (refined / unrefined seconds: {row['motion'][2] / row['unrefined'][2]:.2f}x)" if unrefined else ""
        print(f"| {seq} | {row['frames']} | {text} |{ratio}", flush=True)
    for key in ["regions"] + ["unrefined"] * unrefined + ["motion"]:
        print(f"mean best IoU ({key}): {np.mean([r[key][1] for r in rows.values()]):.3f}")
    return rows


def others(data: Path, tmp: Path) -> None:
    judo = data / "davis2017_judo"
    if judo.is_dir():
        scene = plain_frames(judo / "JPEGImages", "judo", tmp)
        out, view, seconds = recover(scene, "motion")
        annotated = sorted(judo.glob("Annotations/*.png"))
        frames = [int(f.stem) for f in annotated]
        labels = np.zeros(out["instance_mask"].shape, np.uint8)
        from PIL import Image

        for f, t in zip(annotated, frames):  # judo's annotations are 853 px wide, its frames 854
            labels[t] = cv2.resize(np.asarray(Image.open(f)), labels.shape[:0:-1], interpolation=cv2.INTER_NEAREST)
        ious = {int(k): round(best_iou(out["instance_mask"], labels == k, frames), 3) for k in np.unique(labels) if k}
        print(f"| davis2017 judo | {view.num_frames} | {len(out['objects'])} | best IoU per instance on frames {frames}: {ious} | {seconds:.1f} |")
    kitti = data / "kitti_depth_sample" / "rgb"
    if kitti.is_dir():
        out, view, seconds = recover(plain_frames(kitti, "kitti", tmp), "motion")
        print(f"| KITTI rgb | {view.num_frames} | {len(out['objects'])} | - | {seconds:.1f} |")
    clip = data / "videos" / "tears_of_steel_clip.mp4"
    if clip.is_file():
        out, view, seconds = recover(plain_frames(clip, "tos", tmp, max_frames=48), "motion")
        print(f"| Tears of Steel (first 48 frames) | {view.num_frames} | {len(out['objects'])} | - | {seconds:.1f} |")


def stage_timing(data: Path, seq: str, tmp: Path) -> None:
    """Seconds of the boxes and captions stages with each method's objects (stand-in geometry)."""
    from dynamicverse.boxes import BoxesStage
    from dynamicverse.captions import CaptionsStage
    from dynamicverse.reconstruction.api import default_intrinsics

    scene = plain_frames(data / "davis2016" / "JPEGImages" / "480p" / seq, f"time-{seq}", tmp)
    print(f"\n{seq}: boxes and captions stages (stand-in geometry: fixed camera, 3 m depth)\n")
    print("| method | objects | boxes s | boxes s, previous lifting | ratio | captions s |\n|---|---|---|---|---|---|")
    for offline in ("regions", "motion"):
        out, view, _ = recover(scene, offline)
        T, H, W = out["instance_mask"].shape
        geometry = {
            "K": np.tile(default_intrinsics(H, W), (T, 1, 1)), "cam2world": np.tile(np.eye(4), (T, 1, 1)),
            "depth": np.full((T, H, W), 3.0, np.float32), "geometry_metric": False,
        }
        view = SceneView(scene, {**view.artefacts, **geometry, **out})
        BoxesStage().run(view)  # imports and first-call costs out of the timings
        start = time.perf_counter()
        boxes = BoxesStage().run(view)
        now = time.perf_counter() - start
        with previous_lifting():
            start = time.perf_counter()
            BoxesStage().run(view)
            before = time.perf_counter() - start
        tick = time.perf_counter()
        view = SceneView(scene, {**view.artefacts, **boxes})
        CaptionsStage().run(view)
        print(f"| {offline} | {len(out['objects'])} | {now:.1f} | {before:.1f} | {before / now:.2f}x | {time.perf_counter() - tick:.1f} |", flush=True)


def previous_lifting():
    """The boxes stage's point lifting before: the whole frame through ``depth_to_pointmap``,
    normals over the whole frame (the same boxes; the baseline of ``--timing``)."""
    from contextlib import ExitStack
    from unittest import mock

    from dynamicverse.boxes import stage
    from dynamicverse.geometry import camera

    patches = ExitStack()
    patches.enter_context(mock.patch.object(camera, "depth_to_pointmap_fast", camera.depth_to_pointmap))
    patches.enter_context(mock.patch.object(stage, "object_region", lambda mask: (slice(0, mask.shape[0]), slice(0, mask.shape[1]))))
    return patches


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    parser.add_argument("--sequences", nargs="+", default=list(DAVIS16), choices=DAVIS16)
    parser.add_argument("--before", action="store_true", help="run offline = 'regions' too (slow) instead of quoting it")
    parser.add_argument("--unrefined", action="store_true", help="run offline = 'motion' without the appearance refinement too")
    parser.add_argument("--repeat", type=int, default=1, help="run each DAVIS 2016 method this many times, median seconds")
    parser.add_argument("--timing", metavar="SEQ", choices=DAVIS16, help="time the boxes and captions stages on SEQ")
    parser.add_argument("--no-others", action="store_true", help="skip the judo, KITTI and Tears of Steel clips")
    args = parser.parse_args()
    if not (args.data / "davis2016").is_dir():
        raise SystemExit(f"no DAVIS 2016 sample under {args.data} (see --data)")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        print("DAVIS 2016, annotations withheld; best IoU = per-frame IoU of the best object, mean over frames\n")
        head = ["regions"] + ["motion, unrefined"] * args.unrefined + ["motion"]
        print("| sequence | frames | " + " | ".join(f"objects ({h}) | best IoU ({h}) | s" for h in head) + " |")
        print("|---|---|" + "---|---|---|" * len(head))
        davis16(args.data, args.sequences, args.before, args.unrefined, tmp, args.repeat)
        if not args.before:
            print("\n(before: offline = 'regions', figures measured at commit 9e4462c; --before reruns it)")
        if not args.no_others:
            print("\n| clip | frames | objects | IoU | s |\n|---|---|---|---|---|")
            others(args.data, tmp)
        if args.timing:
            stage_timing(args.data, args.timing, tmp)


if __name__ == "__main__":
    main()
