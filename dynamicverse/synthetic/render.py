"""Rendering a synthetic frame: vectorised numpy ray casting and shading.

Geometry is float64, texture float32. Each primitive (furniture box, moving box, ellipsoid)
is only intersected inside its screen window, and every pixel's result depends only on the
pixel, so a partial trace agrees bit for bit with the full one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dynamicverse.synthetic.objects import FURNITURE_CODE, OBJECT_CODE, ROOM_HI, ROOM_LO
from dynamicverse.synthetic.texture import palette_tables, pattern_colours

# Lights (world frame): a key light from above and a weaker fill light.
_LIGHT_KEY = np.array([0.35, 1.0, 0.25]) / np.linalg.norm([0.35, 1.0, 0.25])
_LIGHT_FILL = np.array([-0.6, 0.3, -0.7]) / np.linalg.norm([-0.6, 0.3, -0.7])


ROOM_FACE_NORMALS = np.array(
    [[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0], [0, 0, 1.0], [0, 0, -1.0]]
)


def lambert(normals: np.ndarray) -> np.ndarray:
    """Shading factor of unit world normals (..., 3): ambient + key + fill light."""
    return 0.42 + 0.58 * np.clip(normals @ _LIGHT_KEY, 0, None) + 0.22 * np.clip(normals @ _LIGHT_FILL, 0, None)


@dataclass
class Primitive:
    """A primitive's pose in one frame."""

    code: int
    kind: str  # "box" or "ellipsoid"
    center: np.ndarray
    R: np.ndarray
    half: np.ndarray


def screen_window(prim: Primitive, K: np.ndarray, cam2world: np.ndarray, height: int, width: int):
    """Pixel rectangle ``(v0, v1, u0, u1)`` (inclusive) containing every pixel whose ray can
    hit ``prim``, or ``None`` if no pixel can, for a ``height`` x ``width`` camera with
    intrinsics ``K`` (3, 3) and pose ``cam2world`` (4, 4).

    The primitive lies inside its box, and when all 8 box corners are in front of the
    camera the image of the box lies inside the bounding rectangle of the projected
    corners (projection of a convex set in front of the camera); a 1-pixel margin covers
    rounding. A box straddling the camera plane gets the whole image; one entirely
    behind the camera gets ``None``.
    """
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    corners = prim.center + (signs * prim.half) @ prim.R.T
    T = cam2world
    cam = (corners - T[:3, 3]) @ T[:3, :3]
    z = cam[:, 2]
    H, W = height, width
    if np.all(z <= 1e-9):
        return None
    if np.any(z <= 1e-3):
        return 0, H - 1, 0, W - 1
    u = K[0, 0] * cam[:, 0] / z + K[0, 2]
    v = K[1, 1] * cam[:, 1] / z + K[1, 2]
    u0, u1 = max(0, math.floor(u.min()) - 1), min(W - 1, math.ceil(u.max()) + 1)
    v0, v1 = max(0, math.floor(v.min()) - 1), min(H - 1, math.ceil(v.max()) + 1)
    if u0 > u1 or v0 > v1:
        return None
    return v0, v1, u0, u1

def pixel_rays(K: np.ndarray, cam2world: np.ndarray, rows: np.ndarray, cols: np.ndarray):
    """World ray directions (un-normalised, camera-z component 1, so the ray parameter is
    z-depth) of the pixel centres at ``rows`` x ``cols``; each (h, w) float64."""
    x = ((cols.astype(np.float64) - K[0, 2]) / K[0, 0])[None, :]
    y = ((rows.astype(np.float64) - K[1, 2]) / K[1, 1])[:, None]
    R = cam2world[:3, :3]
    return tuple(R[r, 0] * x + R[r, 1] * y + R[r, 2] for r in range(3))

def trace_rays(
    prims: list[Primitive], K: np.ndarray, cam2world: np.ndarray, height: int, width: int, rect=None, step: int = 1
):
    """Cast the pixel rays of one frame against the room and ``prims`` (the frame's posed
    primitives): all pixels of the ``height`` x ``width`` camera ``K``, ``cam2world`` (4, 4),
    or those of rectangle ``rect = (v0, v1, u0, u1)`` (inclusive), every ``step``-th row and column.

    Every pixel's result depends only on the pixel, never on the rectangle or step, so
    a partial trace agrees bit for bit with the full one.

    Returns:
        ``(t, code, t_room, room_code, d)``: z-depth of the nearest hit (float64), its
        surface code (int16), the room-only hit and face, and the ray directions.
    """
    v0, v1, u0, u1 = rect if rect is not None else (0, height - 1, 0, width - 1)
    rows, cols = np.arange(v0, v1 + 1, step), np.arange(u0, u1 + 1, step)
    d = pixel_rays(K, cam2world, rows, cols)
    o = cam2world[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        t_room = None
        for axis in range(3):
            dj = d[axis]
            num = np.where(dj > 0, ROOM_HI[axis] - o[axis], ROOM_LO[axis] - o[axis])
            tj = np.where(dj == 0, np.inf, num / dj)
            face = np.where(dj > 0, 2 * axis + 1, 2 * axis).astype(np.int16)
            if t_room is None:
                t_room, room_code = tj, face
            else:
                better = tj < t_room
                t_room = np.where(better, tj, t_room)
                room_code = np.where(better, face, room_code)
        t = t_room.copy()
        code = room_code.copy()
        for prim in prims:
            win = screen_window(prim, K, cam2world, height, width)
            if win is None:
                continue
            # rows/columns of this trace inside the primitive's window
            a0, a1 = -(-(win[0] - v0) // step), (win[1] - v0) // step
            b0, b1 = -(-(win[2] - u0) // step), (win[3] - u0) // step
            a0, a1, b0, b1 = max(a0, 0), min(a1, len(rows) - 1), max(b0, 0), min(b1, len(cols) - 1)
            if a0 > a1 or b0 > b1:
                continue
            sl = (slice(a0, a1 + 1), slice(b0, b1 + 1))
            ds = [dj[sl] for dj in d]
            th = intersect(prim, o, ds)
            closer = th < t[sl]  # NaN (miss) compares False
            np.copyto(t[sl], th, where=closer)
            np.copyto(code[sl], np.int16(prim.code), where=closer)
    return t, code, t_room, room_code, d

def intersect(prim: Primitive, o: np.ndarray, d) -> np.ndarray:
    """Ray parameter (z-depth) of the first hit of rays ``o + t d`` with ``prim``; NaN = miss."""
    R = prim.R
    ol = (o - prim.center) @ R  # camera centre in the primitive's frame
    dl = [R[0, j] * d[0] + R[1, j] * d[1] + R[2, j] * d[2] for j in range(3)]
    if prim.kind == "box":
        tmin = tmax = None
        for j in range(3):
            inv = 1.0 / dl[j]
            ta = (-prim.half[j] - ol[j]) * inv
            tb = (prim.half[j] - ol[j]) * inv
            tn, tf = np.minimum(ta, tb), np.maximum(ta, tb)
            tmin = tn if tmin is None else np.maximum(tmin, tn)
            tmax = tf if tmax is None else np.minimum(tmax, tf)
        return np.where((tmin <= tmax) & (tmin > 0), tmin, np.nan)
    # ellipsoid: |(ol + t dl) / a|^2 = 1, camera outside (C > 0)
    a = prim.half
    oe = ol / a
    de = [dl[j] / a[j] for j in range(3)]
    A = de[0] * de[0] + de[1] * de[1] + de[2] * de[2]
    B = oe[0] * de[0] + oe[1] * de[1] + oe[2] * de[2]
    C = float(oe @ oe) - 1.0
    disc = B * B - A * C
    th = C / (np.sqrt(np.maximum(disc, 0.0)) - B)  # near root, numerically stable form
    return np.where((disc >= 0) & (B < 0) & (C > 0), th, np.nan)

# ---- shading -----------------------------------------------------------------------


def shade(world, i: int, t, code, t_room, room_code, d) -> np.ndarray:
    """(H, W, 3) uint8 colours of frame ``i`` of ``world`` (a
    :class:`~dynamicverse.synthetic.SyntheticWorld`) from its full :func:`trace_rays`
    ``(t, code, t_room, room_code, d)``: texture in surface coordinates, Lambertian shading."""
    H, W = t.shape
    o = world.cam2world[i, :3, 3]
    fx = float(world.K[0, 0])
    tex = world.texture
    dd = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    # Room, evaluated everywhere (pixels of other surfaces are overwritten below).
    p = [o[j] + t_room * d[j] for j in range(3)]
    axis = room_code // 2
    a = np.where(axis == 0, p[2], p[0])
    b = np.where(axis == 1, p[2], p[1])
    rc = room_code.astype(np.float64)
    a = (a + 17.3 * rc).astype(np.float32).ravel()
    b = (b + 41.7 * rc).astype(np.float32).ravel()
    dn = np.abs(np.where(axis == 0, d[0], np.where(axis == 1, d[1], d[2])))
    fp = (t_room * dd / (fx * np.maximum(dn, 1e-6))).astype(np.float32).ravel()
    flat_code = room_code.ravel().astype(np.int32)
    n, cat = tex.pattern(a, b, fp, 2.0, octaves=5, spot_cell=0.45)
    col = pattern_colours(n, cat + 4 * flat_code, world.room_tables)
    col = col.reshape(H, W, 3)

    flat = code.ravel()
    for prim in world.primitives(i):
        if prim.code < FURNITURE_CODE:
            continue
        m = np.flatnonzero(flat == prim.code)
        if m.size == 0:
            continue
        tm = t.ravel()[m]
        dm = [dj.ravel()[m] for dj in d]
        hit = np.stack([o[j] + tm * dm[j] for j in range(3)], axis=-1)
        local = (hit - prim.center) @ prim.R
        if prim.kind == "box":
            rel = np.abs(local) / prim.half
            ax = np.argmax(rel, axis=1)
            sgn = np.sign(local[np.arange(m.size), ax])
            n_local = np.zeros_like(local)
            n_local[np.arange(m.size), ax] = sgn
            normal = n_local @ prim.R.T
            face = (2 * ax + (sgn > 0)).astype(np.float64)
            ua = np.where(ax == 0, local[:, 2], local[:, 0])
            ub = np.where(ax == 1, local[:, 2], local[:, 1])
            if prim.code >= OBJECT_CODE:
                obj = world.objects[prim.code - OBJECT_CODE - 1]
                palette, offset, freq, cell = obj.palette, obj.tex_offset[:2], 3.0, 0.16
            else:
                furn = world.furniture[prim.code - FURNITURE_CODE]
                palette, offset, freq, cell = furn.palette, furn.tex_offset, 2.5, 0.25
            ua = (ua + offset[0] + 13.1 * face).astype(np.float32)
            ub = (ub + offset[1] + 29.3 * face).astype(np.float32)
            ndotd = np.abs(normal[:, 0] * dm[0] + normal[:, 1] * dm[1] + normal[:, 2] * dm[2])
            fpm = (tm * (dm[0] ** 2 + dm[1] ** 2 + dm[2] ** 2) / (fx * np.maximum(ndotd, 1e-6))).astype(np.float32)
            n, cat = tex.pattern(ua, ub, fpm, freq, octaves=4, spot_cell=cell)
            c = pattern_colours(n, cat, palette_tables([palette], [1.0]))
        else:
            obj = world.objects[prim.code - OBJECT_CODE - 1]
            unit = local / prim.half  # normalised coordinates: the texture deforms with the blob
            normal = (unit / prim.half) @ prim.R.T
            normal /= np.linalg.norm(normal, axis=1, keepdims=True)
            q = (unit * 2.5 + obj.tex_offset).astype(np.float32)
            # pixel footprint in lattice cells of the first octave (for fading fine octaves)
            ndotd = np.abs(normal[:, 0] * dm[0] + normal[:, 1] * dm[1] + normal[:, 2] * dm[2])
            fpm = tm * (dm[0] ** 2 + dm[1] ** 2 + dm[2] ** 2) / (fx * np.maximum(ndotd, 1e-6))
            cells = (fpm * 2.5 / prim.half.min()).astype(np.float32)
            total = np.full(m.size, 0.5, dtype=np.float32)
            amp, f = np.float32(0.5), np.float32(1.0)
            for oc in range(3):
                w = np.clip(np.float32(2) - np.float32(4) * f * cells, 0, 1)
                total += (amp * w) * (tex.noise3(q[:, 0] * f, q[:, 1] * f, q[:, 2] * f) - np.float32(0.5))
                amp *= np.float32(0.6)
                f *= np.float32(2.0)
            n = np.clip(np.float32(0.5) + np.float32(2.4) * (total - np.float32(0.5)), 0, 1)
            pal = obj.palette
            c = pal.a + n[:, None] * (pal.b - pal.a)
            stripes = tex.noise3(q[:, 0] * 0.7 + 50.0, q[:, 1] * 0.7, q[:, 2] * 0.7) > 0.62
            c = np.where(stripes[:, None], pal.patch * (0.45 + 0.55 * n[:, None]), c).astype(np.float32)
        c = c * lambert(normal)[:, None].astype(np.float32)
        col.reshape(-1, 3)[m] = c
    return np.clip(col * np.float32(255) + np.float32(0.5), 0, 255).astype(np.uint8)

# ---- per-scene ground truth ------------------------------------------------------------
