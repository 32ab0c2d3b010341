"""``dynamicverse preview PATH SCENE -o out.png``: a contact sheet of a scene (OpenCV only)."""

from __future__ import annotations

from dynamicverse.cli import positive_int


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "preview",
        help="contact-sheet PNG of a scene: RGB, depth, instance masks and the camera path",
        description=(
            "Write a PNG with one row per frame (RGB | depth colour map | instance-mask overlay) "
            "and a top view (world x-z) of the camera path. Prints the output path."
        ),
    )
    parser.add_argument("path", help="dataset directory or URL")
    parser.add_argument("scene", help="scene id")
    parser.add_argument("-o", "--output", required=True, help="PNG file to write (written atomically)")
    parser.add_argument("--frames", type=positive_int, default=4, metavar="N", help="number of evenly spaced frames (default 4)")
    parser.set_defaults(run=run)


def run(args) -> int:
    import cv2

    from dynamicverse.errors import DynamicVerseError
    from dynamicverse.io.atomic import write_bytes_atomic
    from dynamicverse.viz import contact_sheet, open_scene

    scene = open_scene(args.path, args.scene)
    sheet = contact_sheet(scene, args.frames)
    ok, encoded = cv2.imencode(".png", sheet[..., ::-1])
    if not ok:  # pragma: no cover - OpenCV always encodes uint8 RGB
        raise DynamicVerseError("OpenCV could not encode the contact sheet as PNG", file=args.output)
    print(write_bytes_atomic(args.output, encoded.tobytes()))
    return 0
