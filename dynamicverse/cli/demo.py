"""``dynamicverse demo``: synthesise scenes, write a dataset, validate it, load a batch, preview and export."""

from __future__ import annotations


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("demo", help="synthesise scenes, write and validate a dataset, load a batch")
    parser.add_argument("--out", default="demo_out", help="output directory: dataset/ (replaced), preview.png, scene.glb")
    parser.add_argument("--scenes", type=int, default=3, help="number of synthetic scenes")
    parser.add_argument("--frames", type=int, default=24, help="frames per scene")
    parser.add_argument("--size", default="192x320", help="frame size HxW")
    parser.set_defaults(run=run)


def run(args) -> int:
    import os
    import time

    import cv2
    import torch
    from tqdm import tqdm

    from dynamicverse.io.validate import validate_dataset
    from dynamicverse.io.writer import write_dataset
    from dynamicverse.loaders import ClipDataset, collate
    from dynamicverse.io.atomic import write_bytes_atomic
    from dynamicverse.io.reader import open_dataset
    from dynamicverse.synthetic import make_scene
    from dynamicverse.viz import contact_sheet, scene_to_trimesh

    height, width = (int(v) for v in args.size.lower().split("x"))
    motions = ["orbit", "rotation", "translation", "static"]
    scenes = [
        make_scene(seed, args.frames, height, width, num_objects=3, camera_motion=motions[seed % len(motions)])
        for seed in range(args.scenes)
    ]
    root = os.path.join(args.out, "dataset")
    start = time.perf_counter()
    scenes = tqdm(scenes, desc="synthesise+write", unit="scene")
    report = write_dataset(scenes, root, mode="overwrite")
    print(f"wrote {report.scenes} scenes, {report.frames} frames, {report.bytes / 1e6:.1f} MB in "
          f"{len(report.shards)} shard(s) to {root} ({time.perf_counter() - start:.1f} s)")
    check = validate_dataset(root)
    print(f"validate: {check.frames} frames decoded, {len(check.problems)} problem(s)")
    for problem in check.problems:
        print(f"  problem: {problem}")
    clips = ClipDataset(root, clip_len=8, modalities=["rgb", "depth", "camera", "pointmap", "instance_mask", "dynamic_mask", "objects", "captions"])
    loader = torch.utils.data.DataLoader(clips, batch_size=2, shuffle=True, collate_fn=collate, generator=torch.Generator().manual_seed(0))
    batch = next(iter(loader))
    print(f"loaded a batch of {len(batch['scene_id'])} clips from {len(clips)} ({', '.join(batch['scene_id'])}):")
    for key, value in batch.items():
        if isinstance(value, torch.Tensor):
            print(f"  {key:<14} {tuple(value.shape)} {str(value.dtype).replace('torch.', '')}")
    depth = batch["depth"][batch["depth"] > 0]
    print(f"  depth range    {depth.min():.2f} .. {depth.max():.2f} m; objects per clip {batch['objects']['valid'].sum(1).tolist()}"
          f" ({', '.join(sorted(set(sum(batch['objects']['categories'], []))))})")
    scene = open_dataset(root).scene(batch["scene_id"][0])
    ok, png = cv2.imencode(".png", contact_sheet(scene)[..., ::-1])
    write_bytes_atomic(os.path.join(args.out, "preview.png"), png.tobytes())
    glb = scene_to_trimesh(scene, frames=8, max_points=100_000).export(file_type="glb")
    write_bytes_atomic(os.path.join(args.out, "scene.glb"), glb)
    print(f"wrote {os.path.join(args.out, 'preview.png')} and {os.path.join(args.out, 'scene.glb')} ({scene.info.id})")
    return 0 if check.ok else 1
