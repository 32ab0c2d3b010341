"""Box fitting (paper section 3.3): an oriented 3D box from an object's points, and boxes made
consistent over time. The settings in brackets are those of :class:`~dynamicverse.boxes.stage.BoxesConfig`.

1. **Pixels** (:func:`object_pixels`): the instance mask, optionally eroded (``erode_px``), minus
   invalid depth (0, non-finite) and depth-discontinuity pixels (:func:`depth_edges`: a
   4-neighbour's depth differs by more than ``edge_ratio`` of the pixel's own; this drops the
   mixed "flying" pixels along an object's outline in front of the background). An object with
   fewer than ``min_pixels`` such pixels in a frame gets no box there.
2. **Outliers** (:func:`robust_inliers`): points farther from the object's median point than
   ``median + mad_threshold * 1.4826 * MAD`` of those distances are dropped.
3. **Box** (:func:`fit_box`), by ``orientation``:

   - ``"gravity"`` (default; upright objects): the box's y axis along the world up, its yaw from
     a minimum-area rectangle (``cv2.minAreaRect``) of the points projected on the ground plane,
     its height from their extent along up;
   - ``"normals"`` (objects with flat faces, in any orientation): the box's y axis along the
     dominant surface normal (:func:`dominant_direction` of :func:`surface_normals`: the largest
     visible face), the other two from a minimum-area rectangle across it;
   - ``"pca"``: axes along the points' principal components.

   The points are pixel centres, which lie inside the object's silhouette: the box grows by
   ``pad_px`` pixel footprints on each side across the line of sight (:func:`pad_across_view`).
4. **Time** (:func:`smooth_track`): of the equivalent labellings of a box (a quarter turn that
   swaps two sizes is the same box), each frame takes the one nearest to the previous frame's
   (for gravity boxes this unwraps the yaw modulo 90 degrees). A rigid object (by category,
   ``nonrigid_categories``, ``unknown_is_rigid``) keeps one size: the ``rigid_size_quantile``
   of its per-frame sizes, per axis; a frame that saw less of it grows its box away from the
   camera (towards the unseen back). Centres (median), rotations (chordal mean) and sizes
   (median) are then smoothed over ``smooth_window`` frames centred on each frame (narrower
   near the ends of the track, so the window never lags).

Boxes follow docs/conventions.md: world frame, metres, full sizes along the box's own x, y, z
axes, rotation as a unit ``wxyz`` quaternion mapping box axes into the world.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from dynamicverse.errors import GeometryError
from dynamicverse.geometry.numpy_api import call_numpy

if TYPE_CHECKING:
    from dynamicverse.boxes.stage import BoxesConfig

__all__ = [
    "ORIENTATIONS",
    "OrientedBox",
    "depth_edges",
    "dominant_direction",
    "fit_box",
    "object_pixels",
    "pad_across_view",
    "robust_inliers",
    "smooth_track",
    "surface_normals",
]

#: Orientation modes of :func:`fit_box`.
ORIENTATIONS = ("gravity", "normals", "pca")


@dataclass(frozen=True)
class OrientedBox:
    """One oriented 3D box: world frame, metres."""

    center: np.ndarray
    """(3,) float64 centre, world frame, metres."""
    size: np.ndarray
    """(3,) float64 full extents along the box's own x, y, z axes, metres."""
    rotation: np.ndarray
    """(3, 3) float64 rotation matrix whose columns are the box's x, y, z axes in the world."""

    @classmethod
    def from_quaternion(cls, center, size, quaternion_wxyz) -> "OrientedBox":
        """A box from its centre (3,), size (3,) and unit ``wxyz`` quaternion (4,) (box -> world)."""
        from dynamicverse.geometry import quaternion_wxyz_to_matrix

        return cls(np.asarray(center, dtype=np.float64), np.asarray(size, dtype=np.float64), call_numpy(quaternion_wxyz_to_matrix, quaternion_wxyz))

    @property
    def quaternion(self) -> np.ndarray:
        """(4,) float64 unit ``wxyz`` quaternion of :attr:`rotation`, ``w >= 0``."""
        from dynamicverse.geometry import matrix_to_quaternion_wxyz

        return call_numpy(matrix_to_quaternion_wxyz, self.rotation)

    @property
    def volume(self) -> float:
        """Volume, cubic metres."""
        return float(np.prod(self.size))


# -- per frame: pixels, points, outliers ------------------------------------------------


def depth_edges(depth: np.ndarray, ratio: float) -> np.ndarray:
    """(H, W) bool: pixels at a depth discontinuity.

    A pixel is at a discontinuity when one of its 4-neighbours with valid depth differs from
    its own depth by more than ``ratio`` times its own depth.

    Args:
        depth: (H, W) z-depth, metres, 0 (or non-finite) = invalid.
        ratio: relative depth jump, e.g. 0.05.
    """
    d = np.where(np.isfinite(depth) & (depth > 0), depth, np.nan).astype(np.float64)
    edge = np.zeros(d.shape, dtype=bool)
    with np.errstate(invalid="ignore"):
        vertical = np.abs(d[1:] - d[:-1])  # NaN where either side is invalid: compares False
        horizontal = np.abs(d[:, 1:] - d[:, :-1])
        edge[1:] |= vertical > ratio * d[1:]
        edge[:-1] |= vertical > ratio * d[:-1]
        edge[:, 1:] |= horizontal > ratio * d[:, 1:]
        edge[:, :-1] |= horizontal > ratio * d[:, :-1]
    return edge


def object_pixels(mask: np.ndarray, usable: np.ndarray, erode_px: int) -> np.ndarray:
    """(H, W) bool: the object's pixels to measure: ``mask`` eroded by ``erode_px`` (3x3
    square kernel) and kept where ``usable`` (valid depth, no discontinuity)."""
    import cv2

    if erode_px > 0:
        mask = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=erode_px).astype(bool)
    return mask & usable


def robust_inliers(points: np.ndarray, threshold: float) -> np.ndarray:
    """(N,) bool: the points (N, 3) whose distance to the median point (per coordinate) is at
    most ``median + threshold * 1.4826 * MAD`` of the distances (MAD: median absolute
    deviation; 1.4826 makes it a standard deviation for Gaussian data). Any frame and units."""
    if len(points) == 0:
        return np.zeros(0, dtype=bool)
    distance = np.linalg.norm(points - np.median(points, axis=0), axis=1)
    centre = np.median(distance)
    mad = np.median(np.abs(distance - centre))
    return distance <= centre + threshold * 1.4826 * mad


# -- box fitting -------------------------------------------------------------------------


def _ground_basis(up: np.ndarray) -> np.ndarray:
    """(3, 3) right-handed orthonormal columns ``(e1, up, e3)``: two ground-plane directions and ``up``."""
    up = up / np.linalg.norm(up)
    axis = np.eye(3)[int(np.argmin(np.abs(up)))]
    e1 = axis - (axis @ up) * up
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, up, np.cross(e1, up)], axis=1)


def _face_direction(normals: np.ndarray, min_agreement: float) -> np.ndarray | None:
    """(2,) unit in-plane direction of an object's faces, modulo quarter turns, from the
    in-plane components (M, 2) of its surface normals (NaN rows ignored): the four-fold circular
    mean ``arg(sum (a + ib)^4) / 4`` (weights ``|n|^4`` favour normals lying in the plane).
    ``None`` when its resultant ``|sum (a + ib)^4| / sum |a + ib|^4`` is under ``min_agreement``
    (the normals do not share two perpendicular directions, e.g. a round object)."""
    z = normals[:, 0] + 1j * normals[:, 1]
    z = z[np.isfinite(z)]
    total, weight = np.sum(z**4), np.sum(np.abs(z) ** 4)
    if not weight > 0 or abs(total) < min_agreement * weight:
        return None
    angle = np.angle(total) / 4
    return np.array([np.cos(angle), np.sin(angle)])


def _min_area_rect_direction(points: np.ndarray) -> np.ndarray:
    """(2,) unit direction of the first side of ``cv2.minAreaRect`` of 2D ``points`` (N, 2)
    (read from ``cv2.boxPoints``, independent of OpenCV's angle convention)."""
    import cv2

    corners = cv2.boxPoints(cv2.minAreaRect(np.ascontiguousarray(points, dtype=np.float32))).astype(np.float64)
    side = corners[1] - corners[0]
    length = np.linalg.norm(side)
    return side / length if length > 0 else np.array([1.0, 0.0])


def _fit_box_about_axis(
    points: np.ndarray, axis: np.ndarray, normals: np.ndarray | None, min_agreement: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(center (3,), size (3,), rotation (3, 3))`` of the box of ``points`` (N, 3) whose y axis
    is ``axis`` (3,): its x axis in the plane across ``axis`` along the faces' direction
    (:func:`_face_direction` of the ``normals`` (M, 3), when they agree), else along the first
    side of the minimum-area rectangle of the points projected on that plane; extents from the
    points' range along the three axes."""
    basis = _ground_basis(axis)
    plane = basis[:, [0, 2]]
    direction = None if normals is None else _face_direction(normals @ plane, min_agreement)
    if direction is None:
        direction = _min_area_rect_direction(points @ plane)
    x_axis = plane @ direction
    rotation = np.stack([x_axis, basis[:, 1], np.cross(x_axis, basis[:, 1])], axis=1)
    local = points @ rotation
    lo, hi = local.min(axis=0), local.max(axis=0)
    return rotation @ (0.5 * (lo + hi)), hi - lo, rotation


def pad_across_view(box: OrientedBox, camera_centre: np.ndarray, pad: float) -> OrientedBox:
    """``box`` grown by ``pad`` (metres) on each side across the line of sight: an axis ``a``
    gains ``2 pad |a x v|``, ``v`` the unit direction from ``camera_centre`` (3,) to the box
    centre (an axis along the line of sight gains nothing)."""
    view = box.center - camera_centre
    view /= np.linalg.norm(view)
    across = np.linalg.norm(np.cross(box.rotation.T, view), axis=1)
    return OrientedBox(box.center, box.size + 2.0 * pad * across, box.rotation)


def _fit_pca_box(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(center (3,), size (3,), rotation (3, 3))`` of the box of ``points`` (N, 3) along their
    principal axes (x: largest variance), right-handed."""
    _, vectors = np.linalg.eigh(np.cov(points.T))
    rotation = vectors[:, ::-1].copy()
    if np.linalg.det(rotation) < 0:
        rotation[:, 2] *= -1
    local = points @ rotation
    lo, hi = local.min(axis=0), local.max(axis=0)
    return rotation @ (0.5 * (lo + hi)), hi - lo, rotation


def surface_normals(points: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """(H, W, 3) unit surface normals of a point map, by central differences; NaN where a
    4-neighbour is outside ``inside`` (so normals never straddle an object's boundary).

    Args:
        points: (H, W, 3) point map (any frame; the normals are in the same frame).
        inside: (H, W) bool pixels whose points belong to the surface.
    """
    du = np.full(points.shape, np.nan)
    dv = np.full(points.shape, np.nan)
    du[:, 1:-1] = points[:, 2:] - points[:, :-2]
    dv[1:-1] = points[2:] - points[:-2]
    ok = np.zeros(inside.shape, dtype=bool)
    ok[1:-1, 1:-1] = inside[1:-1, :-2] & inside[1:-1, 2:] & inside[:-2, 1:-1] & inside[2:, 1:-1]
    normal = np.cross(du, dv)
    with np.errstate(invalid="ignore", divide="ignore"):
        normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    normal[~ok] = np.nan
    return normal


def dominant_direction(normals: np.ndarray, max_angle: float, candidates: int = 256) -> np.ndarray | None:
    """(3,) unit axis (sign arbitrary) that the most normals lie within ``max_angle`` degrees
    of, up to sign (the largest flat face's normal), refined as the mean of those normals;
    ``None`` without finite normals.

    Candidates are up to ``candidates`` of the normals themselves, evenly spaced in their order
    (deterministic). Args: ``normals`` (M, 3) unit vectors, NaN rows ignored.
    """
    normals = normals[np.all(np.isfinite(normals), axis=1)]
    if len(normals) == 0:
        return None
    threshold = np.cos(np.radians(max_angle))
    picks = normals[np.unique(np.linspace(0, len(normals) - 1, candidates).astype(int))]
    axis = picks[int(np.argmax((np.abs(picks @ normals.T) > threshold).sum(axis=1)))]
    for _ in range(3):  # refine: the mean of the sign-aligned normals near the axis
        cos = normals @ axis
        near = np.abs(cos) > threshold
        total = (normals[near] * np.sign(cos[near])[:, None]).sum(axis=0)
        if not near.any() or np.linalg.norm(total) == 0:
            break
        axis = total / np.linalg.norm(total)
    return axis


def fit_box(
    points: np.ndarray, *, orientation: str = "gravity", up=None, normals=None, normal_angle: float = 10.0,
    face_agreement: float = 0.5, min_size: float = 0.01,
) -> OrientedBox:
    """The oriented box of a point set.

    Args:
        points: (N, 3) world points, metres, N >= 4.
        orientation: ``"gravity"`` (needs ``up``), ``"normals"`` (needs ``normals``) or
            ``"pca"`` (see :class:`~dynamicverse.boxes.stage.BoxesConfig`).
        up: (3,) world up direction for ``"gravity"``.
        normals: (M, 3) unit surface normals of the points (world frame; NaN rows ignored):
            the dominant one is the y axis for ``"normals"`` (without any finite normal the
            box falls back to ``"pca"``); for ``"gravity"`` and ``"normals"``, their direction
            across that axis sets the x axis when they agree (``face_agreement``), else the
            minimum-area rectangle does.
        normal_angle: degrees, see :func:`dominant_direction`.
        face_agreement: in [0, 1]: how well the normals must share perpendicular directions
            across the y axis to set the x axis (the resultant of their four-fold circular mean).
        min_size: extents below this (metres) are raised to it.

    Returns:
        The :class:`OrientedBox` enclosing the points (before ``min_size``).

    Raises:
        GeometryError: too few points, an unknown orientation, or no ``up`` / ``normals``.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 4:
        raise GeometryError(f"expected (N >= 4, 3) points, got shape {points.shape}", field="points")
    if orientation not in ORIENTATIONS:
        raise GeometryError(f"expected orientation in {ORIENTATIONS}, got {orientation!r}", field="orientation")
    needed = {"gravity": ("up", up), "normals": ("normals", normals)}.get(orientation)
    if needed is not None and needed[1] is None:
        raise GeometryError(f"{orientation!r} boxes need {needed[0]}", field=needed[0])
    normals = None if normals is None else np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    axis = None
    if orientation == "gravity":
        axis = np.asarray(up, dtype=np.float64)
    elif orientation == "normals":
        axis = dominant_direction(normals, normal_angle)
    if axis is None:
        center, size, rotation = _fit_pca_box(points)
    else:
        center, size, rotation = _fit_box_about_axis(points, axis, normals, face_agreement)
    return OrientedBox(center, np.maximum(size, min_size), rotation)


# -- temporal consistency -------------------------------------------------------------------


def _box_symmetries(orientation: str) -> np.ndarray:
    """(G, 3, 3) signed permutation matrices ``P`` (det +1) that re-label a box's axes without
    changing the box: rotation ``R P``, size ``|P|^T size``. All 24 for full 3D boxes; the 4
    quarter turns about the box's y (up) axis for gravity boxes."""
    group = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((-1.0, 1.0), repeat=3):
            P = np.zeros((3, 3))
            P[list(perm), range(3)] = signs
            if np.linalg.det(P) > 0 and (orientation != "gravity" or P[1, 1] == 1.0):
                group.append(P)
    return np.stack(group)


def _relabel_like(box: OrientedBox, reference: np.ndarray, symmetries: np.ndarray) -> OrientedBox:
    """``box`` re-labelled by the symmetry whose rotation is nearest (largest ``trace(ref^T R P)``)
    to the (3, 3) ``reference`` rotation."""
    candidates = box.rotation @ symmetries
    best = int(np.argmax(np.einsum("ij,gij->g", reference, candidates)))
    return OrientedBox(box.center, np.abs(symmetries[best]).T @ box.size, candidates[best])


def _grow_away_from_camera(box: OrientedBox, size: np.ndarray, camera_centre: np.ndarray) -> OrientedBox:
    """``box`` resized to ``size`` (3,) keeping its camera-facing faces: each axis's extra extent
    goes to the side away from the camera (world ``camera_centre`` (3,)), where the object was unseen."""
    toward_camera = np.sign(box.rotation.T @ (camera_centre - box.center))
    shift = -toward_camera * 0.5 * (size - box.size)
    return OrientedBox(box.center + box.rotation @ shift, size.copy(), box.rotation)


def _mean_rotation(rotations: np.ndarray) -> np.ndarray:
    """(3, 3) chordal L2 mean of (N, 3, 3) rotations (``scipy.spatial.transform.Rotation.mean``)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(rotations).mean().as_matrix()


def smooth_track(
    frames: np.ndarray, boxes: list[OrientedBox], camera_centres: np.ndarray, *, rigid: bool, config: BoxesConfig
) -> list[OrientedBox]:
    """Temporally consistent boxes of one object (see step 4 of the module docstring).

    Args:
        frames: (N,) int frame indices, increasing.
        boxes: the N per-frame boxes (world frame).
        camera_centres: (N, 3) world camera centres of those frames, metres.
        rigid: the object keeps one size over time.
        config: ``orientation``, ``smooth_window`` and ``rigid_size_quantile`` are used.

    Returns:
        N boxes.
    """
    symmetries = _box_symmetries(config.orientation)
    aligned = [boxes[0]]
    for box in boxes[1:]:
        aligned.append(_relabel_like(box, aligned[-1].rotation, symmetries))
    if rigid:
        size = np.quantile(np.stack([b.size for b in aligned]), config.rigid_size_quantile, axis=0)
        aligned = [_grow_away_from_camera(b, size, c) for b, c in zip(aligned, camera_centres)]
    frames = np.asarray(frames)
    centers = np.stack([b.center for b in aligned])
    sizes = np.stack([b.size for b in aligned])
    rotations = np.stack([b.rotation for b in aligned])
    out = []
    for frame in frames:
        # a window centred on the frame, shrunk near the track's ends so that it stays centred (no lag)
        half = min(config.smooth_window // 2, frame - frames[0], frames[-1] - frame)
        near = np.abs(frames - frame) <= half
        out.append(OrientedBox(np.median(centers[near], axis=0), np.median(sizes[near], axis=0), _mean_rotation(rotations[near])))
    return out


