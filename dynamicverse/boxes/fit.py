"""Physical 3D boxes of objects (paper section 3.3): oriented boxes from instance masks and metric depth.

Per object and frame, the object's pixels are lifted to world points with the frame's depth,
intrinsics and pose, cleaned of outliers and boxed; per object, the boxes are then made
consistent over time. The steps (settings of :class:`BoxesConfig` in brackets):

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

Only what is seen is measured: a box is no better than its depth (a depth scale error moves the
box along the line of sight), a face never seen has no thickness (``min_size``), and an object
cut by the image border or occluded is boxed as far as it is visible. Measured quality on the
synthetic scenes: ``benchmarks/boxes_accuracy.py``.

Boxes follow docs/conventions.md: world frame, metres, full sizes along the box's own x, y, z
axes, rotation as a unit ``wxyz`` quaternion mapping box axes into the world.

**World up** (``"gravity"``): ``BoxesConfig.up`` when set; else the source's
``metadata["world_up"]`` (three numbers, e.g. ``"0 1 0"`` for the y-up synthetic world) when it
declares one; else the first curated camera's ``-y`` axis (OpenCV cameras have y down, so a
level camera's "up" is its ``-y``; a source without a world frame has the first camera's).

:func:`box_iou_3d` (exact IoU of oriented boxes by half-space intersection) and
:func:`box_errors` evaluate boxes against the truth.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from dynamicverse.builders.base import SourceScene
from dynamicverse.errors import GeometryError
from dynamicverse.pipeline.stages import SOURCE, cameras, frame_reader

__all__ = [
    "Boxes",
    "BoxesConfig",
    "OrientedBox",
    "box_errors",
    "box_iou_3d",
    "depth_edges",
    "dominant_direction",
    "fit_box",
    "frame_box",
    "measure_boxes",
    "object_pixels",
    "pad_across_view",
    "robust_inliers",
    "smooth_track",
    "surface_normals",
    "world_up",
]

#: Producer string of the boxes in provenance.
PRODUCER = "measured:boxes:v1"
#: Orientation modes of :func:`fit_box`.
ORIENTATIONS = ("gravity", "normals", "pca")
#: Category nouns (the last word of a category, lower case) treated as non-rigid by default.
NONRIGID_CATEGORIES = (
    "person", "people", "man", "woman", "boy", "girl", "child", "kid", "baby", "human", "player", "dancer",
    "animal", "dog", "cat", "horse", "cow", "sheep", "bird", "fish", "bear", "elephant", "giraffe", "zebra",
    "monkey", "snake", "cloth", "flag", "blob",
)  # fmt: skip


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
        return cls(np.asarray(center, dtype=np.float64), np.asarray(size, dtype=np.float64), _quaternion_to_matrix(quaternion_wxyz))

    @property
    def quaternion(self) -> np.ndarray:
        """(4,) float64 unit ``wxyz`` quaternion of :attr:`rotation`, ``w >= 0``."""
        return _matrix_to_quaternion(self.rotation)

    @property
    def volume(self) -> float:
        """Volume, cubic metres."""
        return float(np.prod(self.size))


def _quaternion_to_matrix(q) -> np.ndarray:
    """(..., 3, 3) float64 rotation matrices of (..., 4) ``wxyz`` quaternions (numpy wrapper)."""
    import torch

    from dynamicverse.geometry.rotations import quaternion_wxyz_to_matrix

    return quaternion_wxyz_to_matrix(torch.as_tensor(np.asarray(q, dtype=np.float64))).numpy()


def _matrix_to_quaternion(R) -> np.ndarray:
    """(..., 4) float64 unit ``wxyz`` quaternions (``w >= 0``) of (..., 3, 3) rotations (numpy wrapper)."""
    import torch

    from dynamicverse.geometry.rotations import matrix_to_quaternion_wxyz

    return matrix_to_quaternion_wxyz(torch.as_tensor(np.asarray(R, dtype=np.float64))).numpy()


# -- configuration ----------------------------------------------------------------------


@dataclass
class BoxesConfig:
    """How boxes are measured (see the module docstring for the steps)."""

    orientation: str = "gravity"
    """``"gravity"``: y axis along the world up, yaw from a minimum-area rectangle on the
    ground plane (upright objects); ``"normals"``: y axis along the dominant surface normal,
    the other axes from a minimum-area rectangle across it (objects with flat faces in any
    orientation); ``"pca"``: axes along the points' principal components."""
    up: tuple[float, float, float] | None = None
    """World up direction (world frame, any length); ``None``: the source's
    ``metadata["world_up"]`` if it has one, else the first curated camera's ``-y`` axis."""
    min_pixels: int = 30
    """Fewest usable pixels (after erosion and the depth tests) an object needs in a frame to get a box."""
    erode_px: int = 0
    """Pixels eroded off the instance mask's boundary (3x3 square kernel), for masks that
    bleed onto the background; 0 keeps the mask (the discontinuity test already drops the
    outline pixels in front of a distant background)."""
    edge_ratio: float = 0.05
    """A pixel whose 4-neighbour's depth differs by more than this fraction of its own depth
    is a depth discontinuity and is not used."""
    mad_threshold: float = 3.0
    """Points farther from the object's median point than ``median + mad_threshold * 1.4826 *
    MAD`` of the distances are outliers."""
    normal_angle: float = 10.0
    """``"normals"``: degrees within which a surface normal counts towards a face direction."""
    face_agreement: float = 0.5
    """``"gravity"``, ``"normals"``: the box's x axis follows the object's faces (the four-fold
    circular mean of the surface normals' directions across its y axis) when that mean's
    resultant is at least this (0..1; 1: all faces exactly perpendicular); otherwise the
    minimum-area rectangle of the points across the y axis sets it."""
    pad_px: float = 1.0
    """Pixel footprints (the object's median depth / focal length, metres) added to each side
    of the box across the line of sight: the pixel centres lie half a pixel inside the
    silhouette, and the discontinuity test drops about half a pixel more on average (add
    ``erode_px`` when eroding)."""
    min_size: float = 0.01
    """Smallest box extent, metres (a flat view of an object measures no thickness)."""
    smooth_window: int = 5
    """Temporal smoothing window in frames (odd; 1 disables smoothing)."""
    rigid_size_quantile: float = 0.75
    """Per-axis quantile of a rigid object's per-frame sizes taken as its one size (0.5: the
    median; higher values favour the frames that saw more of the object)."""
    nonrigid_categories: tuple[str, ...] = NONRIGID_CATEGORIES
    """Category nouns of deformable objects (matched against a category's last word, e.g.
    ``"running dog"``, case-insensitive, singular or plural); every other object is rigid,
    except ``"unknown"`` (see ``unknown_is_rigid``)."""
    unknown_is_rigid: bool = False
    """Treat objects of category ``"unknown"`` as rigid (one size over time)."""

    def __post_init__(self) -> None:
        if self.orientation not in ORIENTATIONS:
            raise ValueError(f"orientation must be one of {ORIENTATIONS}, got {self.orientation!r}")
        if self.up is not None:
            up = np.asarray(self.up, dtype=np.float64)
            if up.shape != (3,) or not np.all(np.isfinite(up)) or np.linalg.norm(up) == 0:
                raise ValueError(f"up must be three finite numbers, not all 0, got {self.up!r}")
        if self.min_pixels < 4:
            raise ValueError(f"min_pixels must be >= 4 (a 3D box needs points), got {self.min_pixels}")
        if self.erode_px < 0:
            raise ValueError(f"erode_px must be >= 0, got {self.erode_px}")
        if not self.edge_ratio > 0:
            raise ValueError(f"edge_ratio must be positive, got {self.edge_ratio}")
        if not self.mad_threshold > 0:
            raise ValueError(f"mad_threshold must be positive, got {self.mad_threshold}")
        if not 0 < self.normal_angle < 45:
            raise ValueError(f"normal_angle must be in (0, 45) degrees, got {self.normal_angle}")
        if not 0 <= self.face_agreement <= 1:
            raise ValueError(f"face_agreement must be in [0, 1], got {self.face_agreement}")
        if self.pad_px < 0:
            raise ValueError(f"pad_px must be >= 0, got {self.pad_px}")
        if not self.min_size > 0:
            raise ValueError(f"min_size must be positive, got {self.min_size}")
        if self.smooth_window < 1 or self.smooth_window % 2 == 0:
            raise ValueError(f"smooth_window must be an odd number >= 1, got {self.smooth_window}")
        if not 0 <= self.rigid_size_quantile <= 1:
            raise ValueError(f"rigid_size_quantile must be in [0, 1], got {self.rigid_size_quantile}")

    def is_rigid(self, category: str) -> bool:
        """Whether an object of ``category`` keeps one size over time: its last word (a plural
        ``s`` dropped) is not among ``nonrigid_categories``."""
        words = str(category).lower().split()
        if not words or words == ["unknown"]:
            return self.unknown_is_rigid
        nonrigid = {c.lower() for c in self.nonrigid_categories}
        noun = words[-1]
        return noun not in nonrigid and not (noun.endswith("s") and noun[:-1] in nonrigid)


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
            ``"pca"`` (see :class:`BoxesConfig`).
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


# -- a scene's boxes ------------------------------------------------------------------------


def world_up(scene: SourceScene, cam2world: np.ndarray, configured=None) -> np.ndarray:
    """(3,) unit world up of a scene: ``configured`` if given, else the source's
    ``metadata["world_up"]`` (three numbers), else the first camera's ``-y`` axis in the world
    (from ``cam2world`` (T, 4, 4), OpenCV cameras)."""
    if configured is not None:
        up = np.asarray(configured, dtype=np.float64)
    elif "world_up" in scene.metadata:
        try:
            up = np.array([float(v) for v in str(scene.metadata["world_up"]).replace(",", " ").split()])
        except ValueError:
            up = np.zeros(0)
        if up.shape != (3,) or not np.all(np.isfinite(up)) or not np.linalg.norm(up) > 0:
            raise GeometryError(f"expected three numbers, got {scene.metadata['world_up']!r}", scene=scene.id, field="metadata.world_up")
    else:
        up = -cam2world[0, :3, 1]
    return up / np.linalg.norm(up)


def frame_box(
    points: np.ndarray, depth: np.ndarray, mask: np.ndarray, usable: np.ndarray, K: np.ndarray,
    camera_centre: np.ndarray, config: BoxesConfig, up: np.ndarray | None,
) -> OrientedBox | None:
    """One object's box in one frame (steps 1-3 of the module docstring), or ``None`` when it
    has fewer than ``config.min_pixels`` usable pixels.

    Args:
        points: (H, W, 3) world point map of the frame, metres.
        depth: (H, W) z-depth, metres.
        mask: (H, W) bool pixels of the object.
        usable: (H, W) bool pixels with valid depth off any discontinuity.
        K: (3, 3) intrinsics, pixels.
        camera_centre: (3,) world position of the camera, metres.
        config: the measurement settings.
        up: (3,) world up (for ``orientation="gravity"``).
    """
    selected = object_pixels(mask, usable, config.erode_px)
    if selected.sum() < config.min_pixels:
        return None
    kept = robust_inliers(points[selected], config.mad_threshold)
    if kept.sum() < 4:
        return None
    normals = None if config.orientation == "pca" else surface_normals(points, mask & usable)[selected][kept]
    box = fit_box(
        points[selected][kept], orientation=config.orientation, up=up, normals=normals,
        normal_angle=config.normal_angle, face_agreement=config.face_agreement, min_size=config.min_size,
    )
    footprint = np.median(depth[selected]) / np.sqrt(K[0, 0] * K[1, 1])
    return pad_across_view(box, camera_centre, config.pad_px * footprint)


def measure_boxes(
    read_depth, read_mask, K: np.ndarray, cam2world: np.ndarray, objects: list[dict], config: BoxesConfig, up: np.ndarray | None
) -> dict:
    """Boxes of every object over the frames, as the ``boxes`` artefact.

    Args:
        read_depth: frame ``t`` -> (H, W) metric z-depth (0 = invalid).
        read_mask: frame ``t`` -> (H, W) uint16 instance ids.
        K: (T, 3, 3) intrinsics, pixels.
        cam2world: (T, 4, 4) OpenCV camera-to-world poses, metres.
        objects: ``{"id": int, "category": str, ...}`` per object.
        config: the measurement settings.
        up: (3,) world up (needed for ``orientation="gravity"``).

    Returns:
        ``{str(id): {"frames": (N,) int64, "center": (N, 3), "size": (N, 3), "rotation": (N, 4)
        wxyz}}`` (world frame, metres) for the objects measured in at least one frame.
    """
    import torch

    from dynamicverse.geometry import depth_to_pointmap

    tracks: dict[int, tuple[list[int], list[OrientedBox]]] = {int(obj["id"]): ([], []) for obj in objects}
    for t in range(len(cam2world)):
        depth = np.asarray(read_depth(t), dtype=np.float64)
        mask = np.asarray(read_mask(t))
        usable = np.isfinite(depth) & (depth > 0) & ~depth_edges(depth, config.edge_ratio)
        present = [i for i in np.unique(mask[usable]).tolist() if i in tracks]
        if not present:
            continue
        points = depth_to_pointmap(torch.from_numpy(depth), torch.from_numpy(K[t]), torch.from_numpy(cam2world[t])).numpy()
        for i in present:
            box = frame_box(points, depth, mask == i, usable, K[t], cam2world[t, :3, 3], config, up)
            if box is not None:
                tracks[i][0].append(t)
                tracks[i][1].append(box)
    out = {}
    for obj in objects:
        frames, boxes = tracks[int(obj["id"])]
        if not frames:
            continue
        frames = np.asarray(frames, dtype=np.int64)
        smoothed = smooth_track(frames, boxes, cam2world[frames, :3, 3], rigid=config.is_rigid(obj["category"]), config=config)
        out[str(int(obj["id"]))] = {
            "frames": frames,
            "center": np.stack([b.center for b in smoothed]),
            "size": np.stack([b.size for b in smoothed]),
            "rotation": _matrix_to_quaternion(np.stack([b.rotation for b in smoothed])),
        }
    return out


class Boxes:
    """Physical 3D boxes of the scene's objects (the ``boxes`` artefact, see :func:`measure_boxes`).

    Reads the instance masks (a stage's ``instance_mask`` or the source's), the depth and the
    cameras (a stage's or the source's) and the objects (the ``objects`` artefact when a stage
    produced it, else the source's). Outputs ``boxes`` (empty when the scene has no masks or no
    depth) and, when any box was measured, ``boxes_sources`` (``{"objects.boxes": PRODUCER}``).
    Boxes are as metric as the depth they come from.
    """

    name = "boxes"
    inputs = (SOURCE, "frame_indices", "K", "cam2world", "depth", "objects", "instance_mask")
    outputs = ("boxes", "boxes_sources")
    version = 1
    num_gpus = 0
    cacheable = True
    config_class: ClassVar[type] = BoxesConfig

    def __init__(self, config: BoxesConfig | None = None) -> None:
        self.config = config or BoxesConfig()

    def run(self, scene: SourceScene, artefacts: dict) -> dict:
        read_depth = frame_reader(scene, artefacts, "depth")
        read_mask = frame_reader(scene, artefacts, "instance_mask")
        if "objects" in artefacts:
            objects = list(artefacts["objects"])
        else:
            objects = [{"id": obj.id, "category": obj.category, "dynamic": obj.dynamic} for obj in scene.objects]
        if read_depth is None or read_mask is None or not objects:
            return {"boxes": {}}
        K, cam2world = cameras(scene, artefacts)
        up = world_up(scene, cam2world, self.config.up) if self.config.orientation == "gravity" else None
        boxes = measure_boxes(read_depth, read_mask, K, cam2world, objects, self.config, up)
        return {"boxes": boxes, "boxes_sources": {"objects.boxes": PRODUCER}} if boxes else {"boxes": boxes}


# -- evaluation ---------------------------------------------------------------------------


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
        predicted: a ``boxes`` artefact (:func:`measure_boxes`).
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
