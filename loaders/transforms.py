"""Geometry-consistent transforms for clip items (see docs/transforms.md).

A *clip item* is a dict of per-clip tensors with a leading time axis ``T``. Every transform
here is a small callable class, ``transform(item) -> new item``; it never modifies the input
(a new dict is returned, transformed tensors are new tensors, and keys the transform does
not change are passed through as the same objects). Items may hold any subset of the keys
below; keys a transform does not know (``scene_id``, ``frame_index``, ``timestamp``,
``objects``, ``captions``, anything else) pass through unchanged.

Known keys and their layouts (``...`` = leading dims, normally just ``T``)::

    rgb               (..., 3, H, W) uint8 (float also accepted)
    depth             (..., H, W)    float z-depth in metres, 0 = invalid
    depth_confidence  (..., H, W)    float
    instance_mask     (..., H, W)    int (0 = background)
    dynamic_mask      (..., H, W)    bool
    pointmap          (..., H, W, 3) float world-frame points, NaN where depth is invalid
    K                 (..., 3, 3)    float intrinsics in pixels
    cam2world         (T, 4, 4)      float camera-to-world, column vectors ((4, 4) for one frame)
    boxes3d           (..., O, 10)   [centre xyz (world), size xyz, quaternion wxyz box-to-world]
    boxes3d_valid     (..., O)       bool

Conventions (docs/conventions.md): OpenCV camera axes, pixel ``(u, v)`` has its centre at
the integers ``u`` (column) and ``v`` (row), so an image of width ``W`` spans
``[-0.5, W - 0.5]``. Every change of the image is therefore an affine map of pixel
coordinates ``u' = a u + b`` that is folded into ``K`` (``K' = A K``), and the invariant kept
by all transforms is: *the world points of ``pointmap`` project through the new ``K`` and
``cam2world`` onto the pixel that holds them, and ``depth`` is their camera-frame z.*
(For :class:`Resize` the first part holds up to the nearest-neighbour sampling, see there.)

All errors are :class:`dynamicverse.errors.GeometryError` (a ``ValueError``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import torch
import torch.nn.functional as F

from dynamicverse.errors import GeometryError
from dynamicverse.geometry.rotations import quaternion_multiply_wxyz
from dynamicverse.geometry.transforms import invert_rigid

__all__ = [
    "CenterCrop",
    "Compose",
    "Crop",
    "HorizontalFlip",
    "RandomCrop",
    "RandomHorizontalFlip",
    "Resize",
]

Item = dict[str, Any]

# Keys that hold an image-like map, with the (negative) index of their row axis: the
# column axis follows it.
_SPATIAL_KEYS: dict[str, int] = {
    "rgb": -2,
    "depth": -2,
    "depth_confidence": -2,
    "instance_mask": -2,
    "dynamic_mask": -2,
    "pointmap": -3,
}


# --------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------


def _check_item(item: Any) -> None:
    if not isinstance(item, Mapping):
        raise GeometryError(f"expected a clip item (dict), got {type(item).__name__}")
    for key, row_axis in _SPATIAL_KEYS.items():
        if key in item:
            x = item[key]
            if not isinstance(x, torch.Tensor):
                raise GeometryError(f"expected a torch.Tensor, got {type(x).__name__}", field=key)
            min_dims = -row_axis + (1 if key == "rgb" else 0)
            if x.dim() < min_dims:
                raise GeometryError(f"expected at least {min_dims} dims, got shape {tuple(x.shape)}", field=key)
            if key == "pointmap" and x.shape[-1] != 3:
                raise GeometryError(f"expected shape (..., H, W, 3), got {tuple(x.shape)}", field=key)
            if key == "rgb" and x.shape[-3] != 3:
                raise GeometryError(f"expected shape (..., 3, H, W), got {tuple(x.shape)}", field=key)
    for key, tail in (("K", (3, 3)), ("cam2world", (4, 4)), ("boxes3d", (10,))):
        if key in item:
            x = item[key]
            if not isinstance(x, torch.Tensor):
                raise GeometryError(f"expected a torch.Tensor, got {type(x).__name__}", field=key)
            if tuple(x.shape[x.dim() - len(tail):]) != tail:
                raise GeometryError(f"expected shape (..., {', '.join(map(str, tail))}), got {tuple(x.shape)}", field=key)


def _image_size(item: Mapping[str, Any]) -> tuple[int, int] | None:
    """(H, W) shared by all image-like keys of ``item``; None if it has none."""
    size: tuple[int, int] | None = None
    first = None
    for key, row_axis in _SPATIAL_KEYS.items():
        if key not in item:
            continue
        x = item[key]
        hw = (int(x.shape[row_axis]), int(x.shape[row_axis + 1]))
        if size is None:
            size, first = hw, key
        elif hw != size:
            raise GeometryError(f"image size {hw} differs from {first}'s {size}", field=key)
    return size


def _require_size(item: Mapping[str, Any], who: str) -> tuple[int, int]:
    size = _image_size(item)
    if size is None:
        raise GeometryError(f"{who} needs an image-like key ({', '.join(_SPATIAL_KEYS)}) to know the image size")
    return size


def _apply_pixel_affine(K: torch.Tensor, A: list[list[float]]) -> torch.Tensor:
    """``K' = A K`` for a 3x3 pixel-coordinate map ``A`` (computed in float64)."""
    A_t = torch.tensor(A, dtype=torch.float64, device=K.device)
    return (A_t @ K.to(torch.float64)).to(K.dtype)


def _check_positive_int(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise GeometryError(f"{name} must be a positive int, got {value!r}")
    return value


def _random_int(high_inclusive: int, generator: torch.Generator | None) -> int:
    return int(torch.randint(0, high_inclusive + 1, (1,), generator=generator).item())


# --------------------------------------------------------------------------------------
# transforms
# --------------------------------------------------------------------------------------


class Compose:
    """Apply transforms in order: ``Compose([a, b])(item) == b(a(item))``.

    Args:
        transforms: callables ``item -> item``.
    """

    def __init__(self, transforms: Iterable[Callable[[Item], Item]]) -> None:
        self.transforms = list(transforms)
        for t in self.transforms:
            if not callable(t):
                raise GeometryError(f"Compose expects callables, got {type(t).__name__}")

    def __call__(self, item: Item) -> Item:
        for t in self.transforms:
            item = t(item)
        return item

    def __repr__(self) -> str:
        inner = ", ".join(repr(t) for t in self.transforms)
        return f"Compose([{inner}])"


class Resize:
    """Resize every frame of a clip to ``height x width`` pixels.

    With ``sx = width / W`` and ``sy = height / H`` the continuous pixel map of the
    integer-pixel-centre convention is ``u' = (u + 0.5) sx - 0.5``, ``v' = (v + 0.5) sy - 0.5``
    (the image edges ``-0.5`` and ``W - 0.5`` map to ``-0.5`` and ``width - 0.5``).

    What it does to each key:

    * ``rgb``: bilinear with antialiasing (``torch.nn.functional.interpolate``,
      ``align_corners=False``, which is the same half-pixel map), rounded back to the input
      dtype for integer images.
    * ``depth``, ``depth_confidence``, ``instance_mask``, ``dynamic_mask``, ``pointmap``:
      nearest sampling of the *same* source pixels: target column ``u'`` takes source column
      ``floor((u' + 0.5) / sx)`` (the source pixel that contains the target pixel's centre),
      clipped to ``[0, W - 1]``; rows alike. No value is invented, depth stays the camera z
      of its pointmap point, and depth/mask edges are not blurred.
    * ``K``: ``K' = A K`` with ``A = [[sx, 0, 0.5 sx - 0.5], [0, sy, 0.5 sy - 0.5], [0, 0, 1]]``,
      i.e. ``fx' = fx sx``, ``cx' = (cx + 0.5) sx - 0.5`` (skew scaled by ``sx``), ``fy`` and
      ``cy`` alike.
    * ``cam2world``, ``boxes3d``, ``boxes3d_valid`` and all other keys: unchanged.

    Caveat of nearest sampling: the point stored at target pixel ``u'`` is the one of its
    source pixel, whose centre maps to ``(floor((u' + 0.5) / sx) + 0.5) sx - 0.5``, i.e. it
    projects within half a *source* pixel (``0.5 sx`` target pixels) of ``u'``. It lands
    exactly on ``u'`` when the scale is ``1 / k`` for odd integer ``k`` (or 1).

    Raises:
        GeometryError: non-positive size, or an item without any image-like key (the source
            size is needed for ``K``).
    """

    def __init__(self, height: int, width: int) -> None:
        self.height = _check_positive_int(height, "height")
        self.width = _check_positive_int(width, "width")

    def __repr__(self) -> str:
        return f"Resize(height={self.height}, width={self.width})"

    def _source_index(self, n_src: int, n_dst: int, device) -> torch.Tensor:
        # floor((u' + 0.5) / s) with s = n_dst / n_src, in exact integer arithmetic:
        # floor((2 u' + 1) n_src / (2 n_dst)).
        u = torch.arange(n_dst, device=device, dtype=torch.int64)
        idx = torch.div((2 * u + 1) * n_src, 2 * n_dst, rounding_mode="floor")
        return idx.clamp_(0, n_src - 1)

    def __call__(self, item: Item) -> Item:
        _check_item(item)
        out = dict(item)
        size = _image_size(item)
        if size is None:
            if "K" in item:
                raise GeometryError("Resize needs an image-like key to know the source size", field="K")
            return out
        H, W = size
        h, w = self.height, self.width
        sx, sy = w / W, h / H

        if "rgb" in item:
            out["rgb"] = _resize_bilinear(item["rgb"], h, w)
        for key, row_axis in _SPATIAL_KEYS.items():
            if key == "rgb" or key not in item:
                continue
            x = item[key]
            rows = self._source_index(H, h, x.device)
            cols = self._source_index(W, w, x.device)
            x = x.index_select(x.dim() + row_axis, rows)
            out[key] = x.index_select(x.dim() + row_axis + 1, cols)
        if "K" in item:
            out["K"] = _apply_pixel_affine(
                item["K"], [[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]]
            )
        return out


def _resize_bilinear(rgb: torch.Tensor, h: int, w: int) -> torch.Tensor:
    lead = rgb.shape[:-3]
    x = rgb.reshape(-1, *rgb.shape[-3:])
    x = x.to(torch.float32) if not x.is_floating_point() else x
    y = F.interpolate(x, size=(h, w), mode="bilinear", align_corners=False, antialias=True)
    if not rgb.is_floating_point():
        info = torch.iinfo(rgb.dtype)
        y = y.round().clamp_(info.min, info.max).to(rgb.dtype)
    return y.reshape(*lead, *y.shape[-3:])


class Crop:
    """Cut the window ``[top, top + height) x [left, left + width)`` (rows x columns) out of
    every frame of a clip.

    Pixel map: ``u' = u - left``, ``v' = v - top``.

    What it does to each key:

    * ``rgb``, ``depth``, ``depth_confidence``, ``instance_mask``, ``dynamic_mask``,
      ``pointmap``: sliced to the window (copies, not views of the input).
    * ``K``: ``cx' = cx - left``, ``cy' = cy - top`` (focal lengths and skew unchanged).
    * ``cam2world``, ``boxes3d``, ``boxes3d_valid`` and all other keys: unchanged.

    Raises:
        GeometryError: negative offsets, non-positive size, or a window that does not fit
            the image. An item without image-like keys only gets its ``K`` shifted.
    """

    def __init__(self, top: int, left: int, height: int, width: int) -> None:
        for name, value in (("top", top), ("left", left)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise GeometryError(f"{name} must be a non-negative int, got {value!r}")
        self.top, self.left = top, left
        self.height = _check_positive_int(height, "height")
        self.width = _check_positive_int(width, "width")

    def __repr__(self) -> str:
        return f"Crop(top={self.top}, left={self.left}, height={self.height}, width={self.width})"

    def __call__(self, item: Item) -> Item:
        _check_item(item)
        return _crop(item, self.top, self.left, self.height, self.width)


def _crop(item: Mapping[str, Any], top: int, left: int, height: int, width: int) -> Item:
    size = _image_size(item)
    if size is not None:
        H, W = size
        if top + height > H or left + width > W:
            raise GeometryError(
                f"crop window rows [{top}, {top + height}) x cols [{left}, {left + width}) "
                f"does not fit an image of {H} x {W}"
            )
    out = dict(item)
    for key, row_axis in _SPATIAL_KEYS.items():
        if key not in item:
            continue
        x = item[key]
        x = x.narrow(x.dim() + row_axis, top, height)
        out[key] = x.narrow(x.dim() + row_axis + 1, left, width).clone()
    if "K" in item:
        out["K"] = _apply_pixel_affine(item["K"], [[1.0, 0.0, -left], [0.0, 1.0, -top], [0.0, 0.0, 1.0]])
    return out


class CenterCrop:
    """Crop the central ``height x width`` window: ``top = (H - height) // 2``,
    ``left = (W - width) // 2`` (rounding towards the top-left). Keys as :class:`Crop`.

    Raises:
        GeometryError: the window does not fit, or the item has no image-like key.
    """

    def __init__(self, height: int, width: int) -> None:
        self.height = _check_positive_int(height, "height")
        self.width = _check_positive_int(width, "width")

    def __repr__(self) -> str:
        return f"CenterCrop(height={self.height}, width={self.width})"

    def __call__(self, item: Item) -> Item:
        _check_item(item)
        H, W = _require_size(item, "CenterCrop")
        if self.height > H or self.width > W:
            raise GeometryError(f"crop of {self.height} x {self.width} does not fit an image of {H} x {W}")
        return _crop(item, (H - self.height) // 2, (W - self.width) // 2, self.height, self.width)


class RandomCrop:
    """Crop a random ``height x width`` window, the *same* window for every frame of the clip
    (drawn once per call, uniformly over all windows that fit). Keys as :class:`Crop`.

    Args:
        height, width: window size in pixels.
        generator: ``torch.Generator`` to draw from; a seeded one makes the sequence of
            windows reproducible. ``None`` uses torch's global RNG.

    Raises:
        GeometryError: the window does not fit, or the item has no image-like key.
    """

    def __init__(self, height: int, width: int, generator: torch.Generator | None = None) -> None:
        self.height = _check_positive_int(height, "height")
        self.width = _check_positive_int(width, "width")
        self.generator = generator

    def __repr__(self) -> str:
        return f"RandomCrop(height={self.height}, width={self.width})"

    def __call__(self, item: Item) -> Item:
        _check_item(item)
        H, W = _require_size(item, "RandomCrop")
        if self.height > H or self.width > W:
            raise GeometryError(f"crop of {self.height} x {self.width} does not fit an image of {H} x {W}")
        top = _random_int(H - self.height, self.generator)
        left = _random_int(W - self.width, self.generator)
        return _crop(item, top, left, self.height, self.width)


class HorizontalFlip:
    """Mirror every frame left-right, keeping the clip geometrically consistent.

    **Derivation.** With integer pixel centres the mirror of column ``u`` is
    ``u_f = W - 1 - u``. For a camera-frame point ``p = (x, y, z)``,
    ``u = fx x / z + s y / z + cx``, so ``u_f = fx (-x) / z + (-s) y / z + (W - 1 - cx)``:
    the flipped image is an ordinary pinhole image of the mirrored camera-frame points
    ``F p`` with ``F = diag(-1, 1, 1)`` and intrinsics ``fx' = fx``, ``s' = -s``,
    ``cx' = W - 1 - cx`` (``fy``, ``cy`` unchanged); in matrix form
    ``K' = A K F`` with ``A = [[-1, 0, W - 1], [0, 1, 0], [0, 0, 1]]``.
    ``C F`` alone would not be a rigid pose (det -1): a mirror image is not a rigid motion.
    So the *world* is mirrored too. Let ``C0`` be the ``cam2world`` of the clip's first frame,
    ``F = diag(-1, 1, 1, 1)`` (homogeneous) and ``M = C0 F C0^-1``: the reflection of the world
    about the first camera's y-z plane (normal ``n = R0 e_x`` through the camera centre
    ``t0``; ``M p = (I - 2 n n^T)(p - t0) + t0``). A world point ``p`` becomes ``M p`` and the
    cameras become ``C'_t = M C_t F``, which maps the mirrored camera-frame point ``F q`` to
    ``M C_t F F q = M (C_t q)``: consistent. Its rotation has det ``(-1)(+1)(-1) = +1``, so it
    is a proper rigid transform again, and ``C'_0 = C0`` (the first camera does not move).
    ``M`` is an involution (and is the same for the flipped clip), so flipping twice returns
    the original item.

    What it does to each key:

    * ``rgb``, ``depth``, ``depth_confidence``, ``instance_mask``, ``dynamic_mask``: flipped
      left-right (depth is unchanged per pixel, since ``F`` keeps z).
    * ``pointmap``: flipped left-right, then ``p' = M p`` (NaN stays NaN).
    * ``K``: ``cx' = W - 1 - cx``, skew negated; focal lengths and ``cy`` unchanged.
    * ``cam2world``: ``C'_t = M C_t F``.
    * ``boxes3d``: centre ``c' = M c``; size unchanged; rotation ``R' = M_R R F`` where
      ``M_R = I - 2 n n^T``. A box is symmetric, so ``c' + R' (F d) = M (c + R d)``: the
      corner set of the new box is ``M`` applied to the old corner set. ``R'`` is proper;
      as a quaternion, since ``M_R = -Rot(n, pi)`` and ``F = -Rot(e_x, pi)``,
      ``q' = (0, n) * q * (0, 1, 0, 0)`` (Hamilton products), which keeps the norm and is
      an exact involution (the sign of ``q`` comes back too).
    * ``boxes3d_valid`` and all other keys: unchanged. ``objects``/``captions`` are passed
      through as they are (note that text such as "left of" is *not* rewritten).

    Raises:
        GeometryError: ``pointmap`` or ``boxes3d`` present without ``cam2world`` (``M`` would
            be undefined), ``cam2world`` not of shape ``(T, 4, 4)`` or ``(4, 4)`` (a frame
            item; then ``C0`` is that pose), or ``K`` without an
            image-like key (``W`` is needed).
    """

    def __repr__(self) -> str:
        return "HorizontalFlip()"

    @staticmethod
    def check(item: Mapping[str, Any]) -> None:
        """Raise :class:`GeometryError` if ``item`` cannot be flipped."""
        _check_item(item)
        size = _image_size(item)
        if "K" in item and size is None:
            raise GeometryError("HorizontalFlip needs an image-like key to know the width", field="K")
        for key in ("pointmap", "boxes3d"):
            if key in item and "cam2world" not in item:
                raise GeometryError(
                    "flipping world-frame data needs cam2world (the world is mirrored about the "
                    "first camera's y-z plane)",
                    field=key,
                )
        if "cam2world" in item and item["cam2world"].dim() not in (2, 3):
            raise GeometryError(
                f"expected one clip's poses (T, 4, 4) or one frame's (4, 4), got {tuple(item['cam2world'].shape)}",
                field="cam2world",
            )

    def __call__(self, item: Item) -> Item:
        self.check(item)
        out = dict(item)
        size = _image_size(item)
        for key, row_axis in _SPATIAL_KEYS.items():
            if key in item:
                x = item[key]
                out[key] = torch.flip(x, dims=(x.dim() + row_axis + 1,))
        if "K" in item:
            assert size is not None
            W = size[1]
            A = torch.tensor([[-1.0, 0.0, W - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
            Fm = torch.diag(torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64))
            K = item["K"]
            out["K"] = (A.to(K.device) @ K.to(torch.float64) @ Fm.to(K.device)).to(K.dtype)
        if "cam2world" not in item:
            return out

        C = item["cam2world"]
        C64 = C.to(torch.float64)
        F4 = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0], dtype=torch.float64, device=C.device))
        C0 = C64[0] if C64.dim() == 3 else C64
        M = C0 @ F4 @ invert_rigid(C0)
        out["cam2world"] = (M @ C64 @ F4).to(C.dtype)
        R_M, t_M = M[:3, :3], M[:3, 3]

        if "pointmap" in item:
            P = out["pointmap"]
            out["pointmap"] = (P.to(torch.float64) @ R_M.T + t_M).to(P.dtype)
        if "boxes3d" in item:
            B = item["boxes3d"]
            B64 = B.to(torch.float64)
            centre = B64[..., 0:3] @ R_M.T + t_M
            n = C0[:3, 0]
            q_n = torch.cat([n.new_zeros(1), n])
            q_x = n.new_tensor([0.0, 1.0, 0.0, 0.0])
            quat = quaternion_multiply_wxyz(quaternion_multiply_wxyz(q_n, B64[..., 6:10]), q_x)
            out["boxes3d"] = torch.cat([centre, B64[..., 3:6], quat], dim=-1).to(B.dtype)
        return out


class RandomHorizontalFlip:
    """Apply :class:`HorizontalFlip` with probability ``p`` (one draw per clip, so all frames
    are flipped or none); otherwise return the item unchanged (a new dict, same values).

    The item is validated as for :class:`HorizontalFlip` before the draw, so an item that
    cannot be flipped fails every time, not at random.

    Args:
        p: flip probability in ``[0, 1]``.
        generator: ``torch.Generator`` for the draw; ``None`` uses torch's global RNG.
    """

    def __init__(self, p: float = 0.5, generator: torch.Generator | None = None) -> None:
        if isinstance(p, bool) or not isinstance(p, (int, float)) or not (0.0 <= p <= 1.0) or math.isnan(p):
            raise GeometryError(f"p must be a probability in [0, 1], got {p!r}")
        self.p = float(p)
        self.generator = generator
        self._flip = HorizontalFlip()

    def __repr__(self) -> str:
        return f"RandomHorizontalFlip(p={self.p})"

    def __call__(self, item: Item) -> Item:
        HorizontalFlip.check(item)
        draw = float(torch.rand(1, generator=self.generator).item())
        if draw < self.p:
            return self._flip(item)
        return dict(item)
