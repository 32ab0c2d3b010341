"""Boxes against the truth: the exact 3D IoU of oriented boxes and per-frame box errors."""

from __future__ import annotations

import numpy as np

from dynamicverse.boxes.fit import OrientedBox

__all__ = ["box_errors", "box_iou_3d"]


def _halfspaces(box: OrientedBox) -> np.ndarray:
    """(6, 4) half-spaces ``[n, offset]`` with ``n . x + offset <= 0`` inside ``box`` (SciPy's form)."""
    normals = np.concatenate([box.rotation.T, -box.rotation.T])  # (6, 3): +x, +y, +z, -x, -y, -z faces
    offsets = -(normals @ box.center) - 0.5 * np.concatenate([box.size, box.size])
    return np.concatenate([normals, offsets[:, None]], axis=1)


def box_iou_3d(a: OrientedBox, b: OrientedBox) -> float:
    """Intersection over union of two oriented boxes' volumes, exact up to rounding.

    The intersection of two boxes is the convex polytope of their 12 half-spaces: an interior
    point (the Chebyshev centre, by a linear programme) seeds
    ``scipy.spatial.HalfspaceIntersection``, whose vertices' convex hull gives the volume.
    Boxes that only touch (or are apart) have IoU 0.

    Args:
        a, b: boxes in one frame (any units).

    Returns:
        IoU in [0, 1].
    """
    from scipy.optimize import linprog
    from scipy.spatial import ConvexHull, HalfspaceIntersection

    if np.linalg.norm(a.center - b.center) >= 0.5 * (np.linalg.norm(a.size) + np.linalg.norm(b.size)):
        return 0.0  # the bounding spheres are apart
    halfspaces = np.concatenate([_halfspaces(a), _halfspaces(b)])
    normals, offsets = halfspaces[:, :3], halfspaces[:, 3]
    # Chebyshev centre: maximise r subject to n . x + r |n| <= -offset (|n| = 1 here).
    result = linprog(c=[0, 0, 0, -1], A_ub=np.hstack([normals, np.ones((12, 1))]), b_ub=-offsets, bounds=[(None, None)] * 3 + [(0, None)])
    scale = min(a.size.min(), b.size.min())
    if result.status != 0 or result.x[3] <= 1e-9 * scale:
        return 0.0
    vertices = HalfspaceIntersection(halfspaces, result.x[:3]).intersections
    intersection = ConvexHull(vertices).volume
    return float(intersection / (a.volume + b.volume - intersection))


def box_errors(predicted: dict, truth: dict) -> list[dict]:
    """Per object and frame, the error of predicted boxes against the truth.

    Args:
        predicted: a ``boxes`` artefact (:func:`~dynamicverse.boxes.stage.measure_boxes`).
        truth: ``{str(id): Boxes3D-like}`` (``frames``, ``center``, ``size``, ``rotation`` wxyz).

    Returns:
        One row per predicted box of an object and frame in the truth: ``id``, ``frame``,
        ``iou`` (:func:`box_iou_3d`), ``size_error`` (mean relative error of the sorted extents:
        independent of how the axes are labelled) and ``center_error`` (metres).
    """
    rows = []
    for key, pred in predicted.items():
        if key not in truth:
            continue
        true = truth[key]
        where = {int(f): n for n, f in enumerate(np.asarray(true.frames))}
        for n, frame in enumerate(np.asarray(pred["frames"]).tolist()):
            if frame not in where:
                continue
            m = where[frame]
            box = OrientedBox.from_quaternion(pred["center"][n], pred["size"][n], pred["rotation"][n])
            ref = OrientedBox.from_quaternion(true.center[m], true.size[m], true.rotation[m])
            size_error = np.mean(np.abs(np.sort(box.size) - np.sort(ref.size)) / np.sort(ref.size))
            rows.append({
                "id": key,
                "frame": frame,
                "iou": box_iou_3d(box, ref),
                "size_error": float(size_error),
                "center_error": float(np.linalg.norm(box.center - ref.center)),
            })  # fmt: skip
    return rows
