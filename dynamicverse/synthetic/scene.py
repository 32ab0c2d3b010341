"""One synthetic scene: :class:`SyntheticWorld` (its state and per-frame ground truth),
:func:`build_world`, the lazy :class:`SyntheticFrames` and :func:`make_scene`.

The world draws its parts in a fixed order (camera path, furniture, moving objects, texture,
room palettes), each from its own random stream; rendering is in
:mod:`dynamicverse.synthetic.render`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from dynamicverse.errors import GeometryError
from dynamicverse.schemas import Boxes3D, Frame, Provenance, Scene, SceneInfo, SceneObject
from dynamicverse.synthetic._common import check_positive_int, random_stream
from dynamicverse.synthetic.camera import camera_trajectory, intrinsics
from dynamicverse.synthetic.objects import FURNITURE_CODE, OBJECT_CODE, make_furniture, make_objects
from dynamicverse.synthetic.render import ROOM_FACE_NORMALS, Primitive, lambert, screen_window, shade, trace_rays
from dynamicverse.synthetic.texture import Texture, palette_tables, random_palette

__all__ = ["SyntheticFrames", "SyntheticWorld", "build_world", "make_scene"]


class SyntheticWorld:
    """Everything about one synthetic scene; renders any frame on demand.

    Attributes:
        cam2world: (T, 4, 4) camera poses.
        K: (3, 3) intrinsics (the same for every frame).
        objects: the moving objects (ids 1..num_objects).
        furniture: the static boxes.
        centers, quaternions, sizes: (num_objects, T, 3/4/3) exact per-frame oriented boxes
            of the moving objects (world frame, wxyz, full extents).
        texture: the scene's :class:`~dynamicverse.synthetic.texture.Texture` noise tables.
        room_tables: the room faces' colour tables (:func:`~dynamicverse.synthetic.texture.palette_tables`,
            Lambertian shading of each face folded in).
    """

    def __init__(
        self,
        seed: int,
        num_frames: int,
        height: int,
        width: int,
        num_objects: int,
        *,
        camera_motion: str = "orbit",
        object_scale: float = 1.0,
        nonrigid: bool = True,
        fps: float = 30.0,
    ):
        check_positive_int(height, "height")
        check_positive_int(width, "width")
        if not isinstance(num_objects, (int, np.integer)) or not 0 <= num_objects <= 1000:
            raise GeometryError(f"expected 0 <= num_objects <= 1000, got {num_objects!r}", field="num_objects")
        if not (np.isfinite(object_scale) and 0 < object_scale <= 3.0):
            raise GeometryError(f"expected 0 < object_scale <= 3, got {object_scale}", field="object_scale")
        self.seed = int(seed)
        self.num_frames = int(num_frames)
        self.height, self.width = int(height), int(width)
        self.fps = float(fps)
        self.camera_motion = camera_motion
        self.cam2world = camera_trajectory(seed, num_frames, camera_motion, fps=fps)
        self.K = intrinsics(height, width)
        self.furniture = make_furniture(seed)
        self.objects = make_objects(seed, int(num_objects), float(object_scale), bool(nonrigid))
        self.texture = Texture(seed)
        self.times = np.arange(self.num_frames, dtype=np.float64) / self.fps
        n = len(self.objects)
        self.centers = np.zeros((n, self.num_frames, 3))
        self.quaternions = np.zeros((n, self.num_frames, 4))
        self.sizes = np.zeros((n, self.num_frames, 3))
        for j, obj in enumerate(self.objects):
            self.centers[j] = obj.center(self.times)
            self.quaternions[j] = obj.quaternion(self.times)
            self.sizes[j] = 2.0 * obj.half_size(self.times)
        import torch

        from dynamicverse.geometry.rotations import quaternion_wxyz_to_matrix

        # (num_objects, T, 3, 3) object-to-world rotations of the box frames.
        self._rotations = quaternion_wxyz_to_matrix(torch.from_numpy(self.quaternions)).numpy()
        self._room_palettes = [random_palette(random_stream(seed, 100 + f)) for f in range(6)]
        self.room_tables = palette_tables(self._room_palettes, lambert(ROOM_FACE_NORMALS))

    # ---- geometry ----------------------------------------------------------------------

    def primitives(self, i: int) -> list[Primitive]:
        """Furniture and moving objects as posed in frame ``i``."""
        prims = [Primitive(FURNITURE_CODE + j, "box", f.center, f.R, f.half) for j, f in enumerate(self.furniture)]
        for j, obj in enumerate(self.objects):
            prims.append(
                Primitive(
                    OBJECT_CODE + obj.id,
                    "box" if obj.rigid else "ellipsoid",
                    self.centers[j, i],
                    self._rotations[j, i],
                    0.5 * self.sizes[j, i],
                )
            )
        return prims

    def trace(self, i: int, rect=None, step: int = 1):
        """Cast the pixel rays of frame ``i``: all pixels, or those of rectangle
        ``rect = (v0, v1, u0, u1)`` (inclusive), every ``step``-th row and column.

        Every pixel's result depends only on the pixel, never on the rectangle or step, so
        a partial trace agrees bit for bit with the full one.

        Returns:
            ``(t, code, t_room, room_code, d)``: z-depth of the nearest hit (float64), its
            surface code (int16), the room-only hit and face, and the ray directions.
        """
        return trace_rays(self.primitives(i), self.K, self.cam2world[i], self.height, self.width, rect, step)

    # ---- rendering ---------------------------------------------------------------------

    def render(self, i: int, *, rgb: bool = True) -> dict[str, np.ndarray]:
        """Render frame ``i``: ``depth`` (H, W) float32 z-depth, ``instance_mask`` uint16,
        ``dynamic_mask`` bool, ``surface`` int16 surface codes and (if ``rgb``) ``rgb`` uint8."""
        i = self._check_index(i)
        t, code, t_room, room_code, d = self.trace(i)
        inst = np.where(code >= OBJECT_CODE, code - OBJECT_CODE, 0).astype(np.uint16)
        out = {
            "depth": t.astype(np.float32),
            "instance_mask": inst,
            "dynamic_mask": inst > 0,
            "surface": code,
        }
        if rgb:
            out["rgb"] = shade(self, i, t, code, t_room, room_code, d)
        return out

    def visible_frames(self) -> dict[int, list[int]]:
        """Frames where each moving object has at least one pixel, by object id.

        Exact: for each frame and object, only the object's screen window (see
        :func:`~dynamicverse.synthetic.render.screen_window`) is traced, with all occluders,
        using the same per-pixel code as the full render (no shading), so the result equals
        ``instance_mask == id`` of the rendered frames while costing a small fraction of a
        render. The window is first
        traced on a sparse grid (every 4th row and column); only if no grid pixel shows the
        object is the whole window traced.
        """
        out: dict[int, list[int]] = {obj.id: [] for obj in self.objects}
        for i in range(self.num_frames):
            for prim in self.primitives(i):
                if prim.code < OBJECT_CODE:
                    continue
                win = screen_window(prim, self.K, self.cam2world[i], self.height, self.width)
                if win is None:
                    continue
                _, code, *_ = self.trace(i, win, step=4)
                if not np.any(code == prim.code):
                    _, code, *_ = self.trace(i, win)
                if np.any(code == prim.code):
                    out[prim.code - OBJECT_CODE].append(i)
        return out

    def object_poses(self, j: int) -> np.ndarray:
        """(T, 4, 4) object-to-world transforms of the ``j``-th moving object (0-based): the
        box frame (rotation and centre). For the blob, local points additionally scale with
        ``sizes[j, i] / 2`` (its semi-axes) from frame to frame."""
        out = np.zeros((self.num_frames, 4, 4))
        out[:, :3, :3] = self._rotations[j]
        out[:, :3, 3] = self.centers[j]
        out[:, 3, 3] = 1.0
        return out

    def correspondences(self, i: int, j: int) -> dict[str, np.ndarray]:
        """Where the surface point seen at each pixel of frame ``i`` is at frame ``j``.

        Static surfaces keep their world point; points on a rigid object move with its pose;
        points on the blob keep their normalised ellipsoid coordinates. No occlusion test is
        made: compare ``depth`` with frame ``j``'s depth map for that.

        Returns:
            ``points`` (H, W, 3) world points at time ``j``, ``uv`` (H, W, 2) their pixel
            coordinates in frame ``j`` (column, row; sub-pixel), ``depth`` (H, W) their
            z-depth in frame ``j`` (<= 0: behind the camera), ``surface`` (H, W) surface codes.
        """
        i, j = self._check_index(i), self._check_index(j)
        t, code, _, _, d = self.trace(i)
        o = self.cam2world[i, :3, 3]
        pts = np.stack([o[k] + t * d[k] for k in range(3)], axis=-1)
        for n, obj in enumerate(self.objects):
            sel = code == OBJECT_CODE + obj.id
            if not sel.any():
                continue
            local = (pts[sel] - self.centers[n, i]) @ self._rotations[n, i]
            if not obj.rigid:
                local = local / self.sizes[n, i] * self.sizes[n, j]
            pts[sel] = local @ self._rotations[n, j].T + self.centers[n, j]
        T = self.cam2world[j]
        cam = (pts - T[:3, 3]) @ T[:3, :3]
        z = cam[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack(
                [self.K[0, 0] * cam[..., 0] / z + self.K[0, 2], self.K[1, 1] * cam[..., 1] / z + self.K[1, 2]], axis=-1
            )
        return {"points": pts, "uv": uv, "depth": z, "surface": code}

    def boxes(self, j: int) -> Boxes3D:
        """Exact oriented boxes of the ``j``-th moving object (0-based) for all frames."""
        return Boxes3D(
            frames=np.arange(self.num_frames, dtype=np.int64),
            center=self.centers[j],
            size=self.sizes[j],
            rotation=self.quaternions[j],
        )

    def frame(self, i: int) -> Frame:
        """Render frame ``i`` as a validated :class:`Frame`."""
        i = self._check_index(i)
        out = self.render(i)
        return Frame(
            index=i,
            timestamp=i / self.fps,
            rgb=out["rgb"],
            K=self.K.copy(),
            cam2world=self.cam2world[i].copy(),
            depth=out["depth"],
            instance_mask=out["instance_mask"],
            dynamic_mask=out["dynamic_mask"],
        )

    def _check_index(self, i) -> int:
        if not isinstance(i, (int, np.integer)) or not 0 <= i < self.num_frames:
            raise IndexError(f"frame index {i!r} out of range for {self.num_frames} frames")
        return int(i)


def build_world(
    seed: int = 0,
    num_frames: int = 60,
    height: int = 256,
    width: int = 448,
    num_objects: int = 3,
    *,
    camera_motion: str = "orbit",
    object_scale: float = 1.0,
    nonrigid: bool = True,
    fps: float = 30.0,
) -> SyntheticWorld:
    """The :class:`SyntheticWorld` behind ``make_scene`` with the same arguments."""
    return SyntheticWorld(
        seed, num_frames, height, width, num_objects,
        camera_motion=camera_motion, object_scale=object_scale, nonrigid=nonrigid, fps=fps,
    )


class SyntheticFrames(Sequence):
    """Lazy frames of a synthetic scene: a ``Sequence`` of :class:`Frame`, each rendered on access.

    Nothing is cached, so memory stays at one frame whatever the length, and indexing the
    same frame twice gives identical arrays. Slicing returns another lazy ``SyntheticFrames``.
    """

    def __init__(self, world: SyntheticWorld, indices: range | None = None):
        self.world = world
        self._indices = range(world.num_frames) if indices is None else indices

    def __len__(self) -> int:
        return len(self._indices)

    def __getitem__(self, key):
        if isinstance(key, slice):
            return SyntheticFrames(self.world, self._indices[key])
        if not isinstance(key, (int, np.integer)):
            raise TypeError(f"frame indices must be integers or slices, not {type(key).__name__}")
        return self.world.frame(self._indices[int(key)])

    def __repr__(self) -> str:
        return f"SyntheticFrames(seed={self.world.seed}, frames={len(self)}, size={self.world.height}x{self.world.width})"


def make_scene(
    seed: int = 0,
    num_frames: int = 60,
    height: int = 256,
    width: int = 448,
    num_objects: int = 3,
    *,
    camera_motion: str = "orbit",
    object_scale: float = 1.0,
    nonrigid: bool = True,
    fps: float = 30.0,
    scene_id: str | None = None,
) -> Scene:
    """A procedural 4D scene with full ground truth, deterministic per seed.

    Args:
        seed: random seed; the same seed (and arguments) gives bit-identical frames.
        num_frames, height, width: video length and frame size in pixels.
        num_objects: number of moving objects (instance ids ``1..num_objects``).
        camera_motion: ``"orbit"``, ``"rotation"``, ``"translation"`` or ``"static"``
            (see :func:`camera_trajectory`).
        object_scale: multiplies the moving objects' sizes (0 < scale <= 3).
        nonrigid: make the last object a deforming ellipsoid (category ``"blob"``).
        fps: frame rate; motions are functions of time, so it sets the motion per frame.
        scene_id: scene id; default ``f"synthetic-{seed:04d}"``.

    Returns:
        A :class:`Scene` whose ``frames`` is a lazy :class:`SyntheticFrames` (with the
        :class:`SyntheticWorld` as ``scene.frames.world``).
    """
    from dynamicverse import __version__

    world = build_world(
        seed, num_frames, height, width, num_objects,
        camera_motion=camera_motion, object_scale=object_scale, nonrigid=nonrigid, fps=fps,
    )
    visible = world.visible_frames()
    objects = [
        SceneObject(
            id=obj.id,
            category="box" if obj.rigid else "blob",
            frames=visible[obj.id],
            dynamic=True,
            boxes=world.boxes(j),
        )
        for j, obj in enumerate(world.objects)
    ]
    gt = "ground_truth:synthetic"
    info = SceneInfo(
        id=scene_id if scene_id is not None else f"synthetic-{int(seed):04d}",
        source="synthetic",
        num_frames=num_frames,
        height=height,
        width=width,
        fps=fps,
        split="train",
        license="CC0-1.0",
        modalities=("depth", "instance_mask", "dynamic_mask"),
        objects=objects,
        provenance=Provenance(
            package_version=__version__,
            modality_sources={
                name: gt for name in ("rgb", "K", "cam2world", "depth", "instance_mask", "dynamic_mask", "objects.boxes", "objects.frames")
            },
        ),
    )
    return Scene(info=info, frames=SyntheticFrames(world))
