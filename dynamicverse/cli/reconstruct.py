"""``dynamicverse reconstruct FRAMES_DIR --out OUT``: cameras, depth and masks of a video."""

from __future__ import annotations


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("reconstruct", help="dynamic bundle adjustment of a folder of frames")
    parser.add_argument("frames", help="folder of images (sorted by name)")
    parser.add_argument("--depth", help="depth prior: a folder of per-frame .npy (metres) or .png (uint16 millimetres), or an .npz with a (T, H, W) array")
    parser.add_argument("--intrinsics", help="intrinsics guess 'fx,fy,cx,cy' in pixels")
    parser.add_argument("--fps", type=float, default=30.0, help="frame rate for the trajectory timestamps (default 30)")
    parser.add_argument("--out", required=True, help="output folder")
    parser.set_defaults(run=run)


def _load_depth(path: str, count: int):
    import os

    import cv2
    import numpy as np

    from dynamicverse.errors import ReconstructionError

    if path.endswith(".npz"):
        with np.load(path, allow_pickle=False) as z:
            return z[z.files[0]].astype(np.float32)
    names = sorted(n for n in os.listdir(path) if n.endswith((".npy", ".png")))
    if len(names) != count:
        raise ReconstructionError(f"expected {count} depth files (one per frame), found {len(names)}", file=path, field="depth")
    maps = []
    for name in names:
        full = os.path.join(path, name)
        if name.endswith(".npy"):
            maps.append(np.load(full, allow_pickle=False).astype(np.float32))
        else:
            png = cv2.imread(full, cv2.IMREAD_UNCHANGED)
            if png is None or png.dtype != np.uint16:
                raise ReconstructionError("expected a 16-bit PNG of millimetres", file=full, field="depth")
            maps.append(png.astype(np.float32) / 1000.0)
    return np.stack(maps)


def run(args) -> int:
    import json
    import os

    import numpy as np

    from dynamicverse.errors import ReconstructionError
    from dynamicverse.io.atomic import write_bytes_atomic
    from dynamicverse.io.formats.tum import write_tum_trajectory
    from dynamicverse.reconstruction.api import load_frames, reconstruct

    frames = load_frames(args.frames)
    depth = _load_depth(args.depth, len(frames)) if args.depth else None
    K = None
    if args.intrinsics:
        try:
            fx, fy, cx, cy = (float(v) for v in args.intrinsics.split(","))
        except ValueError:
            raise ReconstructionError(f"expected 'fx,fy,cx,cy', got {args.intrinsics!r}", field="intrinsics") from None
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    result = reconstruct(frames, depth_prior=depth, K_prior=K)
    os.makedirs(args.out, exist_ok=True)
    timestamps = np.arange(len(frames)) / args.fps
    write_tum_trajectory(os.path.join(args.out, "trajectory.txt"), timestamps, result.cam2world)
    Kf = result.K[0]
    write_bytes_atomic(os.path.join(args.out, "intrinsics.txt"), f"{Kf[0, 0]:.6f} {Kf[1, 1]:.6f} {Kf[0, 2]:.6f} {Kf[1, 2]:.6f}\n".encode())
    for name, array in (("depth.npz", result.depth), ("dynamic_mask.npz", result.dynamic_mask)):
        tmp = os.path.join(args.out, f".{name}.tmp.npz")
        np.savez_compressed(tmp, **{name.split(".")[0]: array})
        os.replace(tmp, os.path.join(args.out, name))
    report = {"timings_s": result.timings, "warnings": result.warnings, "provenance": result.provenance,
              "static_points": len(result.static_points), "dynamic_points": len(result.dynamic_points)}
    write_bytes_atomic(os.path.join(args.out, "report.json"), (json.dumps(report, indent=2) + "\n").encode())
    print(f"{args.out}: {len(frames)} frames, fx={Kf[0, 0]:.1f} fy={Kf[1, 1]:.1f}, "
          f"{len(result.static_points)} static points, {result.timings['total']:.1f} s")
    return 0
