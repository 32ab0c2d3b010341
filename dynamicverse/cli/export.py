"""``dynamicverse export PATH SCENE -o scene.glb``: point cloud, camera frusta and 3D boxes as GLB."""

from __future__ import annotations

from dynamicverse.cli import positive_int


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "export",
        help="GLB of a scene: coloured point cloud, camera frusta and 3D boxes (world frame)",
        description=(
            "Write a binary glTF with the scene's coloured world-frame point cloud (from depth), "
            "a frustum per chosen camera and the objects' 3D boxes at the chosen frames as wireframes. "
            "Geometry is named 'points', 'camera_0005', 'box_3_f0005' and 'trajectory'."
        ),
    )
    parser.add_argument("path", help="dataset directory or URL")
    parser.add_argument("scene", help="scene id")
    parser.add_argument("-o", "--output", required=True, help="GLB file to write (written atomically)")
    parser.add_argument(
        "--frames", type=positive_int, default=None, metavar="N",
        help="number of evenly spaced frames (default: all; the point cloud uses at most 16 of them)",
    )
    parser.add_argument("--max-points", type=positive_int, default=200_000, metavar="N", help="most points in the cloud (default 200000)")
    parser.set_defaults(run=run)


def run(args) -> int:
    from dynamicverse.io.atomic import write_bytes_atomic
    from dynamicverse.viz import open_scene, scene_to_trimesh

    scene = open_scene(args.path, args.scene)
    if "depth" not in scene.info.modalities:
        print(f"note: scene {scene.info.id} has no depth; exporting cameras and boxes only")
    result = scene_to_trimesh(scene, args.frames, args.max_points)
    data = result.export(file_type="glb")
    write_bytes_atomic(args.output, data)
    meta = result.metadata["dynamicverse"]
    print(f"{args.output}: {meta['points']} points, {meta['cameras']} cameras, {meta['boxes']} boxes")
    return 0
