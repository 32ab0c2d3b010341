"""Quick looks at a written scene: OpenCV contact sheets and strips, and a trimesh 3D export.

Each works on a :class:`~dynamicverse.io.reader.SceneHandle` (``open_dataset(path).scene(id)``);
they back the ``dynamicverse preview``, ``dynamicverse export`` and ``dynamicverse review
export`` commands:

- :func:`contact_sheet`: an (H, W, 3) uint8 RGB image with one row per previewed frame
  (RGB | depth colour map | instance-mask overlay) and a top view of the camera path.
- :func:`object_strip`: a strip of frames with one object's mask overlaid (the review
  queue's preview of an object, :func:`dynamicverse.review.export_queue`).
- :func:`scene_to_trimesh`: a :class:`trimesh.Scene` with a coloured world-frame point
  cloud, one frustum per camera and the objects' 3D boxes as wireframes.

Conventions as in the rest of the package: OpenCV camera axes (x right, y down, z forward),
``cam2world`` acting on column vectors, metres, quaternions ``wxyz``. The top view plots
the world's x-z plane with x to the right and z downwards, which is the view from ``+y``
(from above in a y-up world such as :mod:`dynamicverse.synthetic`).
"""

from __future__ import annotations

import colorsys
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dynamicverse.errors import DynamicVerseError, SchemaError
from dynamicverse.geometry.numpy_api import call_numpy

__all__ = [
    "SheetLayout",
    "box_corners",
    "colorize_depth",
    "contact_sheet",
    "depth_range",
    "draw_text",
    "fit_to_panel",
    "object_colour",
    "object_strip",
    "open_scene",
    "overlay_instances",
    "scene_to_trimesh",
    "select_frames",
    "sheet_layout",
]

#: Contact-sheet columns, left to right (the camera-path panel follows them).
COLUMNS = ("rgb", "depth", "instance_mask")
#: Label of the grey panel drawn when a scene lacks a column's modality.
MISSING_LABELS = {"depth": "no depth", "instance_mask": "no instance mask"}
#: Background of the sheet and of the camera-path panel, and the grey of a missing panel (RGB).
BACKGROUND = (24, 24, 24)
PATH_BACKGROUND = (40, 40, 40)
MISSING_GREY = (110, 110, 110)
#: Percentiles of valid depth that set the shared colour-map range.
DEPTH_PERCENTILES = (2.0, 98.0)

_FONT = 0  # cv2.FONT_HERSHEY_SIMPLEX
_FONT_SCALE = 0.4
_TEXT = (235, 235, 235)
_HIGHLIGHT = (255, 170, 0)


# -- opening ---------------------------------------------------------------------------------


def open_scene(path: str | os.PathLike, scene_id: str):
    """The :class:`SceneHandle` of ``scene_id`` in the dataset at ``path``.

    Raises:
        CatalogError: ``path`` is not a readable dataset.
        SchemaError: the dataset has no scene ``scene_id`` (the message lists some that it has).
    """
    from dynamicverse.io.reader import open_dataset

    dataset = open_dataset(path)
    ids = dataset.scene_ids
    if scene_id not in ids:
        shown = ", ".join(ids[:5]) + (f", ... ({len(ids)} in all)" if len(ids) > 5 else "")
        raise SchemaError(
            f"no such scene in the dataset; it has {shown or 'no scenes'}",
            file=os.fspath(path), scene=scene_id, field="scene_id",
        )
    return dataset.scene(scene_id)


def select_frames(num_frames: int, count: int | None) -> list[int]:
    """``count`` evenly spaced frame indices in ``[0, num_frames)``, first and last included.

    ``None`` (or a count >= ``num_frames``) selects every frame.

    >>> select_frames(10, 4)
    [0, 3, 6, 9]
    """
    if count is None or count >= num_frames:
        return list(range(num_frames))
    if count < 1:
        raise DynamicVerseError(f"expected a positive number of frames, got {count}", field="frames")
    if count == 1:
        return [0]
    picks = np.round(np.linspace(0, num_frames - 1, count)).astype(int)
    return sorted(set(picks.tolist()))


# -- colours ---------------------------------------------------------------------------------


def object_colour(object_id: int) -> tuple[int, int, int]:
    """A fixed, saturated RGB colour for an object id (golden-ratio hue steps)."""
    hue = (0.13 + 0.6180339887498949 * int(object_id)) % 1.0
    r, g, b = colorsys.hsv_to_rgb(hue, 0.85, 1.0)
    return int(round(r * 255)), int(round(g * 255)), int(round(b * 255))


def depth_range(depths: Sequence[np.ndarray], percentiles: tuple[float, float] = DEPTH_PERCENTILES):
    """Robust ``(lo, hi)`` metres over the valid (finite, > 0) pixels of ``depths``; ``None`` if none are valid."""
    valid = [d[np.isfinite(d) & (d > 0)] for d in depths if d is not None]
    values = np.concatenate(valid) if valid else np.zeros(0, np.float32)
    if values.size == 0:
        return None
    lo, hi = (float(v) for v in np.percentile(values, percentiles))
    if not hi > lo:
        hi = lo * 1.01 + 1e-6
    return lo, hi


def colorize_depth(depth: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """(H, W, 3) uint8 RGB turbo colour map of ``depth`` on a log scale over ``[lo, hi]``.

    Near is red, far is blue; depths outside the range are clamped; invalid pixels
    (0 or non-finite) are black.
    """
    import cv2

    valid = np.isfinite(depth) & (depth > 0)
    safe = np.where(valid, depth, lo).astype(np.float64)
    t = (np.log(np.clip(safe, lo, hi)) - math.log(lo)) / (math.log(hi) - math.log(lo))
    value = np.round(255.0 * (1.0 - t)).astype(np.uint8)
    rgb = cv2.applyColorMap(value, cv2.COLORMAP_TURBO)[..., ::-1].copy()
    rgb[~valid] = 0
    return rgb


def overlay_instances(rgb: np.ndarray, mask: np.ndarray, alpha: float = 0.5) -> np.ndarray:
    """``rgb`` with each object's pixels blended with :func:`object_colour` (id 0 untouched)."""
    out = rgb.copy()
    ids = np.unique(mask)
    for obj_id in ids[ids != 0]:
        sel = mask == obj_id
        colour = np.asarray(object_colour(int(obj_id)), np.float64)
        out[sel] = np.round((1 - alpha) * rgb[sel] + alpha * colour).astype(np.uint8)
    return out


# -- contact sheet ---------------------------------------------------------------------------


@dataclass(frozen=True)
class SheetLayout:
    """Where everything sits on a contact sheet (pixels; ``(y, x)`` of top-left corners)."""

    num_rows: int
    panel_h: int
    panel_w: int
    scale: float
    """Panel size over frame size (an integer when frames are magnified: nearest-neighbour)."""
    header_h: int = 44
    gutter_w: int = 64
    pad: int = 4
    path_w: int = 0

    @property
    def rows_h(self) -> int:
        return self.num_rows * self.panel_h + (self.num_rows - 1) * self.pad

    @property
    def height(self) -> int:
        return self.header_h + self.rows_h + self.pad

    @property
    def width(self) -> int:
        return self.gutter_w + len(COLUMNS) * (self.panel_w + self.pad) + self.path_w + self.pad

    def panel_origin(self, row: int, column: int) -> tuple[int, int]:
        """Top-left ``(y, x)`` of the panel of frame row ``row`` and column ``column`` (see :data:`COLUMNS`)."""
        return self.header_h + row * (self.panel_h + self.pad), self.gutter_w + column * (self.panel_w + self.pad)

    @property
    def path_origin(self) -> tuple[int, int]:
        """Top-left ``(y, x)`` of the camera-path panel (``rows_h`` high, ``path_w`` wide)."""
        return self.header_h, self.gutter_w + len(COLUMNS) * (self.panel_w + self.pad)


def sheet_layout(height: int, width: int, num_rows: int) -> SheetLayout:
    """The layout of a contact sheet of ``num_rows`` frames of size ``height x width``.

    Frames narrower than 160 px are magnified by an integer factor (nearest neighbour,
    so every source pixel becomes a square block); frames wider than 480 px are shrunk
    to 480 px; others are shown at their size.
    """
    if width < 160:
        scale: float = float(min(8, math.ceil(160 / width)))
        panel_h, panel_w = height * int(scale), width * int(scale)
    elif width > 480:
        scale = 480 / width
        panel_h, panel_w = max(1, round(height * scale)), 480
    else:
        scale, panel_h, panel_w = 1.0, height, width
    layout = SheetLayout(num_rows=num_rows, panel_h=panel_h, panel_w=panel_w, scale=scale)
    path_w = int(min(max(layout.rows_h, panel_w), 2 * panel_w))
    return SheetLayout(num_rows=num_rows, panel_h=panel_h, panel_w=panel_w, scale=scale, path_w=path_w)


def fit_to_panel(image: np.ndarray, layout: SheetLayout) -> np.ndarray:
    """``image`` (H, W[, C]) resized to the panel size ``(layout.panel_h, layout.panel_w)``.

    Nearest neighbour when magnifying (every source pixel becomes a square block), area
    averaging when shrinking; an image already at panel size is returned as is.
    """
    import cv2

    if image.shape[:2] == (layout.panel_h, layout.panel_w):
        return image
    interpolation = cv2.INTER_NEAREST if layout.scale >= 1 else cv2.INTER_AREA
    return cv2.resize(image, (layout.panel_w, layout.panel_h), interpolation=interpolation)


def draw_text(canvas: np.ndarray, text: str, x: int, y: int, *, colour=_TEXT, scale: float = _FONT_SCALE) -> None:
    """Draw ``text`` into ``canvas`` (H, W, 3) uint8 RGB, in place: anti-aliased OpenCV Hershey
    simplex, one pixel thick, its baseline starting at pixel ``(x, y)``.

    Args:
        colour: RGB of the text (default light grey).
        scale: OpenCV font scale.
    """
    import cv2

    cv2.putText(canvas, text, (x, y), _FONT, scale, colour, 1, cv2.LINE_AA)


def _missing_panel(layout: SheetLayout, label: str) -> np.ndarray:
    import cv2

    panel = np.empty((layout.panel_h, layout.panel_w, 3), np.uint8)
    panel[:] = MISSING_GREY
    (tw, th), _ = cv2.getTextSize(label, _FONT, _FONT_SCALE, 1)
    draw_text(panel, label, max(2, (layout.panel_w - tw) // 2), (layout.panel_h + th) // 2)
    return panel


def contact_sheet(scene, num_frames: int = 4) -> np.ndarray:
    """A contact sheet of ``num_frames`` evenly spaced frames of ``scene``.

    Layout (see :func:`sheet_layout`): a header with the scene id, size and depth range
    and the column titles; then one row per frame, labelled with its index and time:
    RGB | depth colour map (:func:`colorize_depth`, one robust range shared by all rows,
    from the 2nd-98th percentile of valid depth of the previewed frames, which span the
    scene) | instance-mask overlay (:func:`overlay_instances`); and at the right a top
    view of the camera path (:func:`_draw_camera_path`). A modality the scene lacks is a
    grey panel labelled e.g. ``"no depth"``.

    Args:
        scene: a :class:`~dynamicverse.io.reader.SceneHandle`.
        num_frames: how many frames to show (at most the scene's length).

    Returns:
        (H, W, 3) uint8 RGB image.
    """
    import cv2

    info = scene.info
    indices = select_frames(len(scene), num_frames)
    wanted = tuple(m for m in ("depth", "instance_mask") if m in info.modalities)
    frames = scene.frames(indices, modalities=wanted)
    layout = sheet_layout(info.height, info.width, len(frames))
    rng = depth_range([f.depth for f in frames]) if "depth" in wanted else None

    canvas = np.empty((layout.height, layout.width, 3), np.uint8)
    canvas[:] = BACKGROUND

    # Header: scene line, then column titles.
    depth_text = "no depth" if "depth" not in wanted else (
        "no valid depth" if rng is None else f"depth {rng[0]:.2f}-{rng[1]:.2f} m (p2-p98, log; near red)"
    )
    draw_text(canvas, f"{info.id}  |  {info.num_frames} frames {info.width}x{info.height} @ {info.fps:g} fps  |  {depth_text}", 6, 16)
    titles = {"rgb": "RGB", "depth": "depth", "instance_mask": "instances"}
    for c, name in enumerate(COLUMNS):
        _, x = layout.panel_origin(0, c)
        draw_text(canvas, titles[name], x + 2, layout.header_h - 8)
    draw_text(canvas, "camera path (x-z, top)", layout.path_origin[1] + 2, layout.header_h - 8)

    for r, frame in enumerate(frames):
        panels = [fit_to_panel(frame.rgb, layout)]
        if frame.depth is None:
            panels.append(_missing_panel(layout, MISSING_LABELS["depth"]))
        elif rng is None:
            panels.append(fit_to_panel(np.zeros_like(frame.rgb), layout))
        else:
            panels.append(fit_to_panel(colorize_depth(frame.depth, *rng), layout))
        if frame.instance_mask is None:
            panels.append(_missing_panel(layout, MISSING_LABELS["instance_mask"]))
        else:
            panels.append(fit_to_panel(overlay_instances(frame.rgb, frame.instance_mask), layout))
        for c, panel in enumerate(panels):
            y, x = layout.panel_origin(r, c)
            canvas[y : y + layout.panel_h, x : x + layout.panel_w] = panel
        y, _ = layout.panel_origin(r, 0)
        draw_text(canvas, "frame", 6, y + 14)
        draw_text(canvas, str(frame.index), 6, y + 32, colour=_HIGHLIGHT, scale=0.5)
        draw_text(canvas, f"t={frame.timestamp:.2f}s", 6, y + 48)

    y0, x0 = layout.path_origin
    panel = canvas[y0 : y0 + layout.rows_h, x0 : x0 + layout.path_w]
    panel[:] = PATH_BACKGROUND
    _, cam2world_all, _ = scene.cameras()
    _draw_camera_path(panel, cam2world_all, indices, _top_view_points(frames))
    cv2.rectangle(panel, (0, 0), (panel.shape[1] - 1, panel.shape[0] - 1), (90, 90, 90), 1)
    return canvas


def object_strip(scene, object_id: int, num_frames: int = 4) -> np.ndarray:
    """A strip of up to ``num_frames`` frames where object ``object_id`` is visible, its mask overlaid.

    Frames are chosen evenly among the object's ``frames`` (all frames when it lists none);
    only this object's pixels are tinted (:func:`overlay_instances`), so its mask can be
    judged; scenes without instance masks show plain RGB. Small frames are magnified as in
    the contact sheet (:func:`sheet_layout`).

    Args:
        scene: a :class:`~dynamicverse.io.reader.SceneHandle`.
        object_id: id of one of the scene's objects.
        num_frames: most frames to show.

    Returns:
        (H, W, 3) uint8 RGB image: a header line, the frames side by side, and their indices under them.
    """
    info = scene.info
    obj = next(o for o in info.objects if o.id == object_id)
    candidates = obj.frames or list(range(info.num_frames))
    picks = [candidates[i] for i in select_frames(len(candidates), num_frames)]
    has_mask = "instance_mask" in info.modalities
    layout = sheet_layout(info.height, info.width, 1)
    header, footer, pad = 22, 18, 4
    canvas = np.empty((header + layout.panel_h + footer, pad + len(picks) * (layout.panel_w + pad), 3), np.uint8)
    canvas[:] = BACKGROUND
    draw_text(canvas, f"{info.id}  object {obj.id} ({obj.category})", 4, 15)
    for column, frame in enumerate(scene.frames(picks, modalities=("instance_mask",) if has_mask else ())):
        image = frame.rgb
        if has_mask:
            image = overlay_instances(frame.rgb, np.where(frame.instance_mask == obj.id, frame.instance_mask, 0))
        x = pad + column * (layout.panel_w + pad)
        canvas[header : header + layout.panel_h, x : x + layout.panel_w] = fit_to_panel(image, layout)
        draw_text(canvas, f"frame {frame.index}", x + 2, header + layout.panel_h + 13)
    return canvas


def _top_view_points(frames, per_frame: int = 4000) -> np.ndarray | None:
    """World x-z of a subsample of the frames' depth points (context for the top view)."""
    from dynamicverse.geometry.camera import depth_to_pointmap

    chunks = []
    for f in frames:
        if f.depth is None:
            continue
        step = max(1, int(math.sqrt(f.depth.size / per_frame)))
        K = f.K.copy()
        K[:2] /= step  # the strided grid's pixel (u', v') is the pixel (step u', step v')
        pm = call_numpy(depth_to_pointmap, f.depth[::step, ::step], K, f.cam2world).reshape(-1, 3)
        chunks.append(pm[np.isfinite(pm).all(axis=1)][:, [0, 2]])
    if not chunks:
        return None
    pts = np.concatenate(chunks)
    return pts if len(pts) else None


def _nice_length(x: float) -> float:
    """The largest of 1, 2, 5 times a power of ten that is <= ``x``."""
    if x <= 0:
        return 1.0
    e = math.floor(math.log10(x))
    for m in (5, 2, 1):
        if m * 10**e <= x:
            return float(m * 10**e)
    return float(10**e)


def _draw_camera_path(panel: np.ndarray, cam2world: np.ndarray, highlight: Sequence[int], cloud: np.ndarray | None) -> None:
    """Top view (world x right, z down) of the camera centres as a polyline, with a heading
    tick per camera along its viewing direction, the ``highlight`` frames circled and
    labelled, faint scene points from ``cloud`` (N, 2) and a scale bar."""
    import cv2

    h, w = panel.shape[:2]
    centres = cam2world[:, [0, 2], 3]
    forward = cam2world[:, [0, 2], 2]
    extent_pts = [centres]
    if cloud is not None:
        lo, hi = np.percentile(cloud, [1, 99], axis=0)
        extent_pts.append(np.stack([lo, hi]))
    allp = np.concatenate(extent_pts)
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    span = max(float(max(hi[0] - lo[0], hi[1] - lo[1])), 1e-3)
    # A path along one axis keeps some room on the other; a static camera shows >= 0.5 m.
    floor = max(0.05 * span, 0.0 if cloud is not None else 0.5)
    dx, dz = max(hi[0] - lo[0], floor), max(hi[1] - lo[1], floor)
    mid = (lo + hi) / 2
    margin, legend_h = 24, 14
    s = min((w - 2 * margin) / dx, (h - 2 * margin - legend_h) / dz)

    def to_px(xz: np.ndarray) -> np.ndarray:
        u = w / 2 + (xz[..., 0] - mid[0]) * s
        v = (h - legend_h) / 2 + (xz[..., 1] - mid[1]) * s
        return np.stack([u, v], axis=-1)

    if cloud is not None:
        px = np.round(to_px(cloud)).astype(int)
        ok = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
        panel[px[ok, 1], px[ok, 0]] = (95, 95, 95)

    c_px = to_px(centres)
    pts = np.round(c_px).astype(np.int32)
    if len(pts) > 1:
        cv2.polylines(panel, [pts.reshape(-1, 1, 2)], False, (90, 160, 255), 1, cv2.LINE_AA)
    tick = max(6.0, 0.06 * min(w, h))
    heading = forward  # unnormalised: a camera looking straight down gets a short tick
    hl = set(int(i) for i in highlight)
    for i in range(len(pts)):
        end = np.round(c_px[i] + heading[i] * tick).astype(int)
        colour = _HIGHLIGHT if i in hl else (200, 200, 200)
        cv2.line(panel, tuple(int(v) for v in pts[i]), tuple(int(v) for v in end), colour, 2 if i in hl else 1, cv2.LINE_AA)
    cv2.drawMarker(panel, tuple(int(v) for v in pts[0]), (80, 220, 80), cv2.MARKER_SQUARE, 9, 1)
    labelled: list[np.ndarray] = []
    for i in sorted(hl):
        p = tuple(int(v) for v in pts[i])
        cv2.circle(panel, p, 3, _HIGHLIGHT, -1, cv2.LINE_AA)
        if all(np.abs(q - pts[i]).max() > 14 for q in labelled):  # skip labels that would overlap
            draw_text(panel, str(i), p[0] + 5, p[1] - 5, colour=_HIGHLIGHT, scale=0.35)
            labelled.append(pts[i])

    # Scale bar and legend along the bottom.
    bar_m = _nice_length(0.25 * (w - 2 * margin) / s)
    bar_px = int(round(bar_m * s))
    y = h - 8
    cv2.line(panel, (margin, y), (margin + bar_px, y), _TEXT, 1)
    for x in (margin, margin + bar_px):
        cv2.line(panel, (x, y - 3), (x, y + 3), _TEXT, 1)
    draw_text(panel, f"{bar_m:g} m", margin + bar_px + 6, y + 4, scale=0.35)
    if w >= 240:
        draw_text(panel, "start", w - 90, y + 4, colour=(80, 220, 80), scale=0.35)
        draw_text(panel, "shown", w - 45, y + 4, colour=_HIGHLIGHT, scale=0.35)


# -- 3D export -------------------------------------------------------------------------------


def box_corners(center: np.ndarray, size: np.ndarray, rotation_wxyz: np.ndarray) -> np.ndarray:
    """(8, 3) world corners of an oriented box: corner ``k`` has box-frame signs
    ``((k >> 2) & 1, (k >> 1) & 1, k & 1)`` mapped to ``-1/+1`` along x, y, z."""
    from dynamicverse.geometry.rotations import quaternion_wxyz_to_matrix

    R = call_numpy(quaternion_wxyz_to_matrix, rotation_wxyz)
    signs = np.array([[(k >> 2) & 1, (k >> 1) & 1, k & 1] for k in range(8)], np.float64) * 2 - 1
    local = signs * (np.asarray(size, np.float64) / 2)
    return np.asarray(center, np.float64) + local @ R.T


#: The 12 edges of a box as pairs of :func:`box_corners` indices (corners differing in one bit).
BOX_EDGES = tuple((a, a | bit) for bit in (4, 2, 1) for a in range(8) if not a & bit)


def _frustum_segments(K: np.ndarray, cam2world: np.ndarray, height: int, width: int, depth: float) -> np.ndarray:
    """(10, 2, 3) world line segments: apex to the 4 image corners at z-depth ``depth``,
    the image rectangle, and a small triangle on the top edge marking the image's up."""
    fx, fy, cx, cy, skew = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]

    def cam_point(u: float, v: float, z: float) -> np.ndarray:
        y = (v - cy) / fy
        x = (u - cx - skew * y) / fx
        return np.array([x * z, y * z, z])

    u0, u1, v0, v1 = -0.5, width - 0.5, -0.5, height - 0.5
    corners = [cam_point(u0, v0, depth), cam_point(u1, v0, depth), cam_point(u1, v1, depth), cam_point(u0, v1, depth)]
    um = (u0 + u1) / 2
    tip = cam_point(um, v0 - 0.25 * (v1 - v0), depth)
    left, right = cam_point(um - 0.15 * (u1 - u0), v0, depth), cam_point(um + 0.15 * (u1 - u0), v0, depth)
    apex = np.zeros(3)
    segs = [(apex, c) for c in corners] + [(corners[i], corners[(i + 1) % 4]) for i in range(4)]
    segs += [(left, tip), (tip, right)]
    local = np.asarray(segs)  # (10, 2, 3)
    return local @ cam2world[:3, :3].T + cam2world[:3, 3]


def _path(segments: np.ndarray, colour: Sequence[int]):
    """A :class:`trimesh.path.Path3D` with one Line entity per segment, all in ``colour`` (RGB)."""
    from trimesh.path import Path3D
    from trimesh.path.entities import Line

    segments = np.asarray(segments, np.float64).reshape(-1, 2, 3)
    vertices = segments.reshape(-1, 3)
    entities = [Line(points=[2 * i, 2 * i + 1]) for i in range(len(segments))]
    colours = np.tile(np.array([*colour[:3], 255], np.uint8), (len(entities), 1))
    return Path3D(entities=entities, vertices=vertices, colors=colours, process=False)


def _time_colour(i: int, n: int) -> tuple[int, int, int]:
    """Blue for the first camera to red for the last."""
    t = i / max(1, n - 1)
    return int(round(40 + 215 * t)), 60, int(round(255 - 215 * t))


def _sample_cloud(scene, frames: Sequence[int], max_points: int, seed: int):
    """World points and RGB colours of the valid depth pixels of ``frames``, a uniform
    random subset of at most ``max_points`` (a running bottom-k of random keys, so memory
    stays bounded by one frame plus ``max_points``; deterministic given ``seed``)."""
    from dynamicverse.geometry.camera import depth_to_pointmap

    rng = np.random.default_rng(seed)
    pts = np.zeros((0, 3), np.float64)
    cols = np.zeros((0, 3), np.uint8)
    keys = np.zeros(0, np.float64)
    for i in frames:
        f = scene.frame(i, modalities=("depth",))
        depth = f.depth
        valid = np.isfinite(depth) & (depth > 0)
        if not valid.any():
            continue
        pm = call_numpy(depth_to_pointmap, depth, f.K, f.cam2world)
        pts = np.concatenate([pts, pm[valid]])
        cols = np.concatenate([cols, f.rgb[valid]])
        keys = np.concatenate([keys, rng.random(int(valid.sum()))])
        if len(keys) > max_points:
            keep = np.sort(np.argpartition(keys, max_points - 1)[:max_points])
            pts, cols, keys = pts[keep], cols[keep], keys[keep]
    return pts, cols


def scene_to_trimesh(
    scene,
    frames: int | Sequence[int] | None = None,
    max_points: int = 200_000,
    *,
    max_cloud_frames: int = 16,
    seed: int = 0,
):
    """A :class:`trimesh.Scene` of ``scene`` in the world frame (metres).

    Geometry, each a named node of the scene graph at the identity transform:

    - ``"points"``: :class:`trimesh.PointCloud` of the valid depth pixels of the chosen
      frames (at most ``max_cloud_frames`` of them, evenly spaced), lifted with ``K`` and
      ``cam2world``, coloured by RGB, uniformly subsampled to ``max_points`` (deterministic
      given ``seed``). Absent when the scene has no depth or no valid pixel.
    - ``"camera_0005"``: per chosen frame, a frustum as line segments (apex to the image
      corners, the image rectangle, a small triangle on the image's top edge), with a
      depth of 5% of the scene's extent; coloured blue (first) to red (last).
    - ``"box_3_f0005"``: per object with 3D boxes and chosen frame with a box, the 12 edges
      of the oriented box, in the object's :func:`object_colour`.
    - ``"trajectory"``: the camera centres of the chosen frames as a polyline (2+ frames).

    Args:
        scene: a :class:`~dynamicverse.io.reader.SceneHandle`.
        frames: ``None`` for every frame, an int for that many evenly spaced frames, or a
            sequence of frame indices.
        max_points: most points in the cloud (>= 1).
        max_cloud_frames: most frames that feed the point cloud.
        seed: seed of the point subsampling.
    """
    import trimesh

    info = scene.info
    n = len(scene)
    if isinstance(frames, (int, np.integer)) or frames is None:
        chosen = select_frames(n, None if frames is None else int(frames))
    else:
        chosen = sorted(set(int(i) for i in frames))
        bad = [i for i in chosen if not 0 <= i < n]
        if bad:
            raise DynamicVerseError(f"frame indices {bad} outside [0, {n})", scene=info.id, field="frames")
        if not chosen:
            raise DynamicVerseError("no frames chosen", scene=info.id, field="frames")
    if max_points < 1:
        raise DynamicVerseError(f"expected max_points >= 1, got {max_points}", field="max_points")

    K_all, c2w_all, _ = scene.cameras()
    out = trimesh.Scene()

    points = np.zeros((0, 3))
    if "depth" in info.modalities:
        cloud_frames = [chosen[j] for j in select_frames(len(chosen), max_cloud_frames)]
        points, colours = _sample_cloud(scene, cloud_frames, max_points, seed)
        if len(points):
            rgba = np.concatenate([colours, np.full((len(colours), 1), 255, np.uint8)], axis=1)
            out.add_geometry(trimesh.PointCloud(points, colors=rgba), geom_name="points", node_name="points")

    boxes = []
    chosen_set = set(chosen)
    for obj in info.objects:
        if obj.boxes is None:
            continue
        b = obj.boxes
        for j, f in enumerate(b.frames.tolist()):
            if f in chosen_set:
                boxes.append((obj.id, f, box_corners(b.center[j], b.size[j], b.rotation[j])))

    centres = c2w_all[chosen, :3, 3]
    extent_pts = [centres] + ([points] if len(points) else [c for _, _, c in boxes])
    allp = np.concatenate(extent_pts)
    extent = float(np.linalg.norm(allp.max(axis=0) - allp.min(axis=0)))
    frustum_depth = 0.05 * extent if extent > 1e-6 else 0.1

    for k, i in enumerate(chosen):
        segs = _frustum_segments(K_all[i], c2w_all[i], info.height, info.width, frustum_depth)
        name = f"camera_{i:04d}"
        out.add_geometry(_path(segs, _time_colour(k, len(chosen))), geom_name=name, node_name=name)
    for obj_id, f, corners in boxes:
        segs = np.stack([corners[[a, b]] for a, b in BOX_EDGES])
        name = f"box_{obj_id}_f{f:04d}"
        out.add_geometry(_path(segs, object_colour(obj_id)), geom_name=name, node_name=name)
    if len(chosen) > 1:
        segs = np.stack([centres[:-1], centres[1:]], axis=1)
        out.add_geometry(_path(segs, (255, 255, 255)), geom_name="trajectory", node_name="trajectory")
    out.metadata["dynamicverse"] = {
        "scene_id": info.id,
        "frames": chosen,
        "points": int(len(points)),
        "cameras": len(chosen),
        "boxes": len(boxes),
        "frustum_depth_m": frustum_depth,
    }
    return out
