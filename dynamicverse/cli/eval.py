"""``dynamicverse eval depth|pose|intrinsics``: score predictions against ground truth files.

Inputs (see ``docs/evaluation.md``):

* depth: an ``.npz`` holding a (T, H, W) array (or (T, 1, H, W)), an ``.npy``, or a folder of
  per-frame ``.npy`` / ``.png`` (uint16, ``value / --png-scale``) / ``.dpt`` files, sorted by name.
  A prediction of another resolution is resized to the ground truth's (bilinear).
* pose: a text trajectory, detected by its column count: 8 = TUM (``timestamp tx ty tz qx qy
  qz qw``, camera-to-world), 12 = KITTI (3x4 camera-to-world per line); or a folder of Sintel
  ``.cam`` files. When both files are TUM, poses are associated by timestamp.
* intrinsics: ``.npy`` / ``.npz`` / ``.txt`` with (T, 3, 3) / (3, 3) matrices, rows of 9
  (flattened K), 4 (fx fy cx cy) or 2 (fx fy) numbers; or a folder of Sintel ``.cam`` files.
* any of them: a dynamicverse dataset (a folder with ``manifest.json``); ``--scene`` picks the
  scene when it holds several. Depth, poses (with timestamps) and intrinsics come from it.

Prints a table and optionally writes ``--json`` with the keys that apply among ``ate``,
``rpe_trans``, ``rpe_rot``, ``abs_rel``, ``delta1``, ``afe``, ``rfe``; ``--plot`` (pose) draws
the aligned trajectories (top and side views) and the per-frame error.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

PROTOCOL_CHOICES = ["sintel", "kitti", "tum", "bonn", "none"]
#: Default PNG value per metre by protocol (KITTI /256, TUM and Bonn /5000, else millimetres).
PNG_SCALES = {"kitti": 256.0, "tum": 5000.0, "bonn": 5000.0}


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "eval",
        help="evaluate depth, camera poses or intrinsics against ground truth",
        description="Evaluate predictions against benchmark ground truth with published protocols.",
    )
    tasks = parser.add_subparsers(dest="task", required=True, metavar="TASK")

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--pred", required=True, help="prediction file or folder, or a dynamicverse dataset")
        p.add_argument("--gt", required=True, help="ground-truth file or folder, or a dynamicverse dataset")
        p.add_argument("--scene", help="scene id, for inputs that are dynamicverse datasets of several scenes")
        p.add_argument("--json", metavar="OUT.json", help="write the metrics as JSON")
        p.set_defaults(run=run)

    depth = tasks.add_parser("depth", help="video depth: AbsRel, delta<1.25, ...")
    common(depth)
    depth.add_argument("--protocol", choices=PROTOCOL_CHOICES, default="none", help="evaluation preset")
    depth.add_argument(
        "--alignment",
        choices=["none", "median", "lsq_scale", "lsq_scale_shift", "lsq_scale_shift_disparity", "l1_scale_shift"],
        help="override the protocol's alignment",
    )
    depth.add_argument("--per", choices=["sequence", "frame"], help="override: one fit per sequence or per frame")
    depth.add_argument("--max-depth", type=float, help="override the valid range's upper bound (metres)")
    depth.add_argument("--pred-disparity", action="store_true", help="the prediction holds disparity, not depth")
    depth.add_argument("--png-scale", type=float, help="PNG value per metre (default by protocol: kitti 256, tum/bonn 5000, else 1000)")

    pose = tasks.add_parser("pose", help="camera trajectory: ATE, RPE")
    common(pose)
    pose.add_argument("--protocol", choices=PROTOCOL_CHOICES, default="none", help="evaluation preset")
    pose.add_argument("--align", choices=["sim3", "se3", "none"], help="override the protocol's alignment")
    pose.add_argument("--delta", type=int, help="override the RPE frame offset")
    pose.add_argument("--plot", metavar="TRAJ.png", help="plot the aligned trajectories and per-frame error")

    intr = tasks.add_parser("intrinsics", help="focal length: AFE, RFE")
    common(intr)
    intr.add_argument("--protocol", choices=PROTOCOL_CHOICES, default="none", help="accepted for symmetry; unused")


def run(args) -> int:
    if args.task == "depth":
        metrics = _run_depth(args)
    elif args.task == "pose":
        metrics = _run_pose(args)
    else:
        metrics = _run_intrinsics(args)
    if args.json:
        import json

        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(metrics, f, indent=2)
            f.write("\n")
    return 0


# ----------------------------------------------------------------------------- tables


def _table(title: str, header: list[str], row: list[str]) -> str:
    widths = [max(len(h), len(c)) for h, c in zip(header, row)]
    line = lambda cells: "| " + " | ".join(c.rjust(w) for c, w in zip(cells, widths)) + " |"  # noqa: E731
    rule = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
    return "\n".join([title, line(header), rule, line(row)])


# ----------------------------------------------------------------------------- depth


def _dataset_scene(path: str, scene_id: str | None, field: str):
    """The scene's :class:`~dynamicverse.io.reader.SceneHandle` when ``path`` is a dynamicverse
    dataset (a folder with ``manifest.json``), else ``None``."""
    from dynamicverse.errors import EvaluationError
    from dynamicverse.io.reader import open_dataset

    if not (Path(path) / "manifest.json").is_file():
        return None
    ds = open_dataset(path)
    if scene_id is None:
        if len(ds) != 1:
            raise EvaluationError(f"dataset holds {len(ds)} scenes; pick one with --scene", file=str(path), field=field)
        scene_id = ds.scene_ids[0]
    if scene_id not in ds.scene_ids:
        raise EvaluationError(f"no scene {scene_id!r} in the dataset", file=str(path), field=field)
    return ds.scene(scene_id)


def load_depth_video(path: str, png_scale: float, field: str, scene_id: str | None = None):
    """(T, H, W) float64 depth in metres from a dataset, an .npz/.npy/.png/.dpt file or a folder
    of per-frame files (see the module docstring); PNG values are divided by ``png_scale``."""
    import numpy as np

    from dynamicverse.errors import EvaluationError, FormatError

    scene = _dataset_scene(path, scene_id, field)
    if scene is not None:
        if "depth" not in scene.info.modalities:
            raise EvaluationError("the dataset's scene has no depth", file=str(path), scene=scene.info.id, field=field)
        return np.stack([scene.frame(i, ["depth"]).depth for i in range(len(scene))])
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such file or folder")
    if p.is_dir():
        files = sorted(f for f in p.iterdir() if f.suffix.lower() in (".npy", ".png", ".dpt"))
        if not files:
            raise EvaluationError("folder holds no .npy, .png or .dpt depth files", file=str(p), field=field)
        kinds = {f.suffix.lower() for f in files}
        if len(kinds) > 1:
            raise EvaluationError(f"folder mixes depth file types {sorted(kinds)}", file=str(p), field=field)
        frames = [_load_depth_frame(f, png_scale, field) for f in files]
        bad = next((f for f, fr in zip(files, frames) if fr.ndim != 2), None)
        if bad is not None:
            raise FormatError("expected one (H, W) depth frame per file", file=str(bad), field=field)
        shapes = {fr.shape for fr in frames}
        if len(shapes) > 1:
            raise EvaluationError(f"frames differ in size: {sorted(shapes)}", file=str(p), field=field)
        return np.stack(frames)
    suffix = p.suffix.lower()
    if suffix == ".npz":
        with np.load(p, allow_pickle=False) as z:
            keys = list(z.files)
            key = keys[0] if len(keys) == 1 else next((k for k in ("depth", "disparity", "pred") if k in keys), None)
            if key is None:
                raise FormatError(f"several arrays {keys}; expected one, or one named depth/disparity", file=str(p))
            arr = np.asarray(z[key], dtype=np.float64)
    elif suffix in (".npy", ".png", ".dpt"):
        arr = _load_depth_frame(p, png_scale, field)
    else:
        raise EvaluationError(f"unsupported depth input {suffix!r} (expected .npz, .npy, .png, .dpt or a folder)", file=str(p))
    if arr.ndim == 4 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3:
        raise EvaluationError(f"expected a (T, H, W) depth array, got shape {arr.shape}", file=str(p), field=field)
    return arr


def _load_depth_frame(path: Path, png_scale: float, field: str):
    import numpy as np

    from dynamicverse.io.formats._common import read_png
    from dynamicverse.io.formats.sintel import read_dpt

    suffix = path.suffix.lower()
    if suffix == ".dpt":
        return read_dpt(path).astype(np.float64)
    if suffix == ".png":
        return read_png(path, dtype=np.uint16, field=field).astype(np.float64) / png_scale
    arr = np.load(path, allow_pickle=False)
    if arr.ndim == 3 and arr.shape[0] == 1:
        arr = arr[0]
    return np.asarray(arr, dtype=np.float64)


def _resize_video(video, shape):
    import cv2
    import numpy as np

    h, w = shape
    return np.stack([cv2.resize(f.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR) for f in video]).astype(
        np.float64
    )


def _run_depth(args) -> dict:
    import dataclasses

    from dynamicverse.eval.protocols import get_protocol

    protocol = get_protocol(args.protocol, "depth")
    overrides = {
        k: v
        for k, v in (("alignment", args.alignment), ("per", args.per), ("max_depth", args.max_depth))
        if v is not None
    }
    if args.max_depth is not None and protocol.clip is not None:
        overrides["clip"] = (protocol.clip[0], args.max_depth)
    protocol = dataclasses.replace(protocol, **overrides)
    scale = args.png_scale or PNG_SCALES.get(args.protocol, 1000.0)
    pred = load_depth_video(args.pred, scale, "pred", args.scene)
    gt = load_depth_video(args.gt, scale, "gt", args.scene)
    if pred.shape[1:] != gt.shape[1:]:
        print(f"note: resizing prediction {pred.shape[1:]} to ground truth {gt.shape[1:]}", file=sys.stderr)
        pred = _resize_video(pred, gt.shape[1:])
    m = protocol.evaluate(pred, gt, pred_space="disparity" if args.pred_disparity else "depth")
    rng = f"{protocol.min_depth:g} < d" + (f" < {protocol.max_depth:g} m" if protocol.max_depth else "")
    title = (
        f"Video depth  protocol={protocol.name}  alignment={protocol.alignment} per {protocol.per}  "
        f"valid {rng}  ({protocol.frames.describe()})"
    )
    header = ["Abs Rel", "d<1.25 %", "Sq Rel", "RMSE [m]", "log RMSE", "d<1.25^2 %", "d<1.25^3 %", "valid px"]
    row = [
        f"{m.abs_rel:.4f}",
        f"{100 * m.delta1:.1f}",
        f"{m.sq_rel:.4f}",
        f"{m.rmse:.4f}",
        f"{m.log_rmse:.4f}",
        f"{100 * m.delta2:.1f}",
        f"{100 * m.delta3:.1f}",
        str(m.num_valid),
    ]
    print(_table(title, header, row))
    return {"abs_rel": m.abs_rel, "delta1": m.delta1}


# ----------------------------------------------------------------------------- pose


def _load_poses(path: str, field: str, scene_id: str | None = None):
    """``(cam2world (N, 4, 4), timestamps (N,) or None)`` from a TUM/KITTI file, a .cam folder or a dataset."""
    from dynamicverse.errors import FormatError
    from dynamicverse.io.formats._common import read_text_rows
    from dynamicverse.io.formats.kitti import read_kitti_poses
    from dynamicverse.io.formats.sintel import read_sintel_sequence_cameras
    from dynamicverse.io.formats.tum import read_tum_trajectory

    scene = _dataset_scene(path, scene_id, field)
    if scene is not None:
        _, cam2world, timestamps = scene.cameras()
        return cam2world, timestamps
    p = Path(path)
    if p.is_dir():
        return read_sintel_sequence_cameras(p)[1], None
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such file or folder")
    rows = read_text_rows(p, (8, 12), field="poses")
    if not rows:
        raise FormatError("no poses in file", file=str(p), field="poses")
    if len(rows[0]) == 8:
        ts, T = read_tum_trajectory(p)
        return T, ts
    return read_kitti_poses(p), None


def _run_pose(args) -> dict:
    import dataclasses

    from dynamicverse.eval.protocols import get_protocol

    protocol = get_protocol(args.protocol, "pose")
    overrides = {k: v for k, v in (("align", args.align), ("rpe_delta", args.delta)) if v is not None}
    protocol = dataclasses.replace(protocol, **overrides)
    est, te = _load_poses(args.pred, "pred", args.scene)
    ref, tr = _load_poses(args.gt, "gt", args.scene)
    if te is None or tr is None:
        te = tr = None
    ev = protocol.evaluate(est, ref, est_timestamps=te, ref_timestamps=tr)
    title = (
        f"Camera pose  protocol={protocol.name}  align={protocol.align}  RPE delta={protocol.rpe_delta}  "
        f"({len(ev.est_index)} frames{', associated by timestamp' if te is not None else ''})"
    )
    header = ["ATE [m]", "RPE trans [m]", "RPE rot [deg]", "frames"]
    row = [f"{ev.ate.rmse:.4f}", f"{ev.rpe.trans.rmse:.4f}", f"{ev.rpe.rot.rmse:.4f}", str(len(ev.est_index))]
    print(_table(title, header, row))
    if args.plot:
        _plot_trajectories(args.plot, ev, ref[ev.ref_index])
    return ev.as_dict()


def _plot_trajectories(path: str, ev, ref) -> None:
    import numpy as np
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    est = ev.ate.est_aligned[:, :3, 3]
    gt = ref[:, :3, 3]
    order = np.argsort(-np.var(gt, axis=0))  # axes by decreasing spread of the ground truth
    names = "xyz"
    fig = Figure(figsize=(13, 4.2))
    FigureCanvasAgg(fig)
    views = (("top view", order[0], order[1]), ("side view", order[0], order[2]))
    for k, (label, a, b) in enumerate(views):
        ax = fig.add_subplot(1, 3, k + 1)
        ax.plot(gt[:, a], gt[:, b], "--", color="gray", label="ground truth")
        ax.plot(est[:, a], est[:, b], "-", color="tab:blue", label=f"estimate ({ev.ate.align} aligned)")
        ax.plot(gt[:1, a], gt[:1, b], "o", color="gray")
        ax.set_xlabel(f"{names[a]} [m]")
        ax.set_ylabel(f"{names[b]} [m]")
        ax.set_title(label)
        ax.set_aspect("equal", adjustable="datalim")
        ax.legend(loc="best", fontsize=8)
    ax = fig.add_subplot(1, 3, 3)
    ax.plot(ev.est_index, ev.ate.errors, color="tab:red")
    ax.axhline(ev.ate.rmse, color="k", lw=0.8, ls=":", label=f"ATE RMSE {ev.ate.rmse:.4f} m")
    ax.set_xlabel("frame")
    ax.set_ylabel("translation error [m]")
    ax.set_title("per-frame error")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)


# ----------------------------------------------------------------------------- intrinsics


def _load_intrinsics(path: str, field: str, scene_id: str | None = None):
    import numpy as np

    from dynamicverse.errors import FormatError
    from dynamicverse.io.formats.sintel import read_sintel_sequence_cameras

    scene = _dataset_scene(path, scene_id, field)
    if scene is not None:
        return scene.cameras()[0]
    p = Path(path)
    if p.is_dir():
        return read_sintel_sequence_cameras(p)[0]
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such file or folder")
    suffix = p.suffix.lower()
    if suffix == ".npy":
        arr = np.load(p, allow_pickle=False)
    elif suffix == ".npz":
        with np.load(p, allow_pickle=False) as z:
            keys = list(z.files)
            key = keys[0] if len(keys) == 1 else next((k for k in ("K", "intrinsics") if k in keys), None)
            if key is None:
                raise FormatError(f"several arrays {keys}; expected one, or one named K/intrinsics", file=str(p))
            arr = z[key]
    else:
        try:
            arr = np.loadtxt(p, ndmin=2)
        except ValueError as err:
            raise FormatError(f"not a numeric table: {err}", file=str(p)) from None
    arr = np.asarray(arr, dtype=np.float64)
    if arr.ndim == 2 and arr.shape == (3, 3) and suffix not in (".npy", ".npz") and arr[2, 2] == 1 and arr[2, 0] == 0:
        return arr  # one 3x3 matrix written as three text rows
    if arr.ndim == 2 and arr.shape[1] == 9:
        return arr.reshape(-1, 3, 3)
    if arr.ndim == 2 and arr.shape[1] == 4:
        return arr[:, :2]
    if (arr.ndim in (1, 2) and arr.shape[-1] == 2) or (arr.ndim in (2, 3) and arr.shape[-2:] == (3, 3)):
        return arr
    raise FormatError(f"cannot read intrinsics of shape {arr.shape}", file=str(p))


def _run_intrinsics(args) -> dict:
    from dynamicverse.eval.intrinsics import focal_errors

    r = focal_errors(_load_intrinsics(args.pred, "pred", args.scene), _load_intrinsics(args.gt, "gt", args.scene))
    print(_table("Intrinsics (focal length)", ["AFE [px]", "RFE %", "frames"], [f"{r.afe:.2f}", f"{100 * r.rfe:.2f}", str(r.num_frames)]))
    return {"afe": r.afe, "rfe": r.rfe}
