"""Procedural 4D scenes with exact ground truth, rendered by vectorised numpy ray casting.

:func:`make_scene` builds a closed, textured room with static furniture, rigid boxes and
(optionally) one non-rigid ellipsoid moving through it, seen by a smoothly moving pinhole
camera. Every frame comes with metric z-depth, an instance mask, a dynamic mask, the camera
pose and intrinsics; the scene info carries exact per-frame oriented 3D boxes of the moving
objects. See ``docs/synthetic.md``.

Conventions (as in the rest of the package): OpenCV camera axes (x right, y down, z forward),
``cam2world`` 4x4 float64 acting on column vectors, metres, z-depth, pixel centres at integer
coordinates, quaternions ``wxyz``. The **world frame is y-up**: the floor is the plane
``y = 0``, the ceiling ``y = ROOM_HI[1]``; the room spans ``ROOM_LO`` .. ``ROOM_HI``.

Everything is a deterministic function of the arguments: the same seed gives bit-identical
arrays, and frames are rendered lazily, one at a time, by :class:`SyntheticFrames`.

Per-pixel surface codes (``SyntheticWorld.render(i)["surface"]``):
    0..5: room faces (0: wall x = x_min, 1: wall x = x_max, 2: floor, 3: ceiling,
    4: wall z = z_min, 5: wall z = z_max); ``FURNITURE_CODE + j``: static furniture box ``j``;
    ``OBJECT_CODE + k``: moving object with instance id ``k``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dynamicverse.errors import GeometryError
from dynamicverse.schemas import Boxes3D, Frame, Provenance, Scene, SceneInfo, SceneObject

__all__ = [
    "CAMERA_MOTIONS",
    "FLOOR_CODE",
    "FURNITURE_CODE",
    "OBJECT_CODE",
    "ROOM_HI",
    "ROOM_LO",
    "SyntheticFrames",
    "SyntheticWorld",
    "build_world",
    "camera_trajectory",
    "intrinsics",
    "make_scene",
]

#: Room corners (world frame, y up, metres): a 12 x 4 x 12 m closed box.
ROOM_LO = np.array([-6.0, 0.0, -6.0])
ROOM_HI = np.array([6.0, 4.0, 6.0])
#: Surface code of the floor in ``render(i)["surface"]``.
FLOOR_CODE = 2
#: Surface code of static furniture box ``j`` is ``FURNITURE_CODE + j``.
FURNITURE_CODE = 10
#: Surface code of the moving object with instance id ``k`` is ``OBJECT_CODE + k``.
OBJECT_CODE = 100
#: Accepted values of ``camera_motion``.
CAMERA_MOTIONS = ("orbit", "rotation", "translation", "static")

#: Moving objects (bounding spheres included) stay within this horizontal radius of the room
#: centre; the camera stays outside ``_CAMERA_MIN_RADIUS`` and furniture outside ``_FURNITURE_RADIUS - 0.57``.
_OBJECT_FREE_RADIUS = 2.7
_CAMERA_MIN_RADIUS = 3.1
_FURNITURE_RADIUS = 5.1
_LOOK_AT = np.array([0.0, 1.0, 0.0])

# Random streams: one independent generator per part, so e.g. the camera path does not
# change when the number of objects does.
_STREAM_CAMERA, _STREAM_LAYOUT, _STREAM_OBJECTS, _STREAM_TEXTURE = 1, 2, 3, 4

# Lights (world frame): a key light from above and a weaker fill light.
_LIGHT_KEY = np.array([0.35, 1.0, 0.25]) / np.linalg.norm([0.35, 1.0, 0.25])
_LIGHT_FILL = np.array([-0.6, 0.3, -0.7]) / np.linalg.norm([-0.6, 0.3, -0.7])


def _rng(seed: int, stream: int) -> np.random.Generator:
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, stream])


# --------------------------------------------------------------------------------------
# Small rotation helpers (float64 numpy; quaternion algebra is dynamicverse.geometry.rotations')
# --------------------------------------------------------------------------------------


def _quat_axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """(..., 4) wxyz quaternions rotating by ``angle`` (...) about the unit ``axis`` (3,)."""
    half = 0.5 * np.asarray(angle, dtype=np.float64)
    return np.concatenate([np.cos(half)[..., None], np.sin(half)[..., None] * axis], axis=-1)


def _look_rotation(forward: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """(T, 3, 3) cam2world rotations: camera z along ``forward`` (T, 3), y as close to world
    down as possible, then rolled by ``roll`` (T,) radians about the optical axis."""
    f = forward / np.linalg.norm(forward, axis=-1, keepdims=True)
    down0 = np.broadcast_to(np.array([0.0, -1.0, 0.0]), f.shape)
    right = np.cross(down0, f)
    right /= np.linalg.norm(right, axis=-1, keepdims=True)
    down = np.cross(f, right)
    c, s = np.cos(roll)[:, None], np.sin(roll)[:, None]
    right, down = c * right + s * down, -s * right + c * down
    return np.stack([right, down, f], axis=-1)


def _forward_from_angles(yaw: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    """Unit viewing directions (world y up): yaw about +y from +z, pitch up from horizontal."""
    return np.stack([np.cos(pitch) * np.sin(yaw), np.sin(pitch), np.cos(pitch) * np.cos(yaw)], axis=-1)


# --------------------------------------------------------------------------------------
# Camera
# --------------------------------------------------------------------------------------


def intrinsics(height: int, width: int) -> np.ndarray:
    """(3, 3) float64 pinhole intrinsics used by every synthetic scene of this size:
    ``fx = fy = 0.8 * width``, principal point at the image centre ``((W-1)/2, (H-1)/2)``."""
    f = 0.8 * float(width)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def camera_trajectory(seed: int, num_frames: int, camera_motion: str = "orbit", *, fps: float = 30.0) -> np.ndarray:
    """(T, 4, 4) float64 cam2world poses of the synthetic camera (identical to ``make_scene``'s).

    The motion is a smooth function of time ``t = i / fps`` (seconds), so longer scenes
    show more of the same kind of motion rather than a slower one. The camera always stays
    in the ring ``3.1 m <= r <= 4.3 m`` around the room centre (horizontally), outside every
    moving object and every piece of furniture, looking into the room:

    - ``"orbit"``: circles the room centre at ~0.35 rad/s (r 3.3-3.8 m, height 1.35-1.75 m)
      while its gaze wanders around the centre and it rolls slightly: rotation and translation.
    - ``"rotation"``: pans (+-0.6 rad), tilts and rolls from a nearly fixed point (2 cm wobble).
    - ``"translation"``: slides sideways (+-1.3 m), in/out (+-0.45 m) and up/down with an
      almost fixed orientation (+-0.01 rad yaw wobble).
    - ``"static"``: fixed point and orientation with sub-centimetre (3 mm, 1 mrad) jitter.
    """
    _check_positive_int(num_frames, "num_frames")
    if camera_motion not in CAMERA_MOTIONS:
        raise GeometryError(f"expected camera_motion in {CAMERA_MOTIONS}, got {camera_motion!r}", field="camera_motion")
    if not (np.isfinite(fps) and fps > 0):
        raise GeometryError(f"expected a positive fps, got {fps}", field="fps")
    rng = _rng(seed, _STREAM_CAMERA)
    theta0 = rng.uniform(0.0, 2.0 * math.pi)
    sign = 1.0 if rng.random() < 0.5 else -1.0
    ph = rng.uniform(0.0, 2.0 * math.pi, size=8)
    t = np.arange(num_frames, dtype=np.float64) / float(fps)
    radial = np.array([math.cos(theta0), 0.0, math.sin(theta0)])
    tangent = np.array([-math.sin(theta0), 0.0, math.cos(theta0)])
    up = np.array([0.0, 1.0, 0.0])
    T = num_frames

    if camera_motion == "orbit":
        theta = theta0 + sign * 0.35 * t
        r = 3.55 + 0.25 * np.sin(0.7 * t + ph[0])
        h = 1.55 + 0.2 * np.sin(0.9 * t + ph[1])
        eye = np.stack([r * np.cos(theta), h, r * np.sin(theta)], axis=-1)
        target = np.stack(
            [0.5 * np.sin(0.5 * t + ph[2]), 1.0 + 0.2 * np.sin(0.8 * t + ph[3]), 0.5 * np.sin(0.6 * t + ph[4])], axis=-1
        )
        R = _look_rotation(target - eye, 0.04 * np.sin(0.7 * t + ph[5]))
    elif camera_motion == "rotation":
        base = 3.5 * radial + np.array([0.0, 1.55, 0.0])
        wobble = 0.02 * np.stack([np.sin(1.1 * t + ph[0]), np.sin(0.9 * t + ph[1]), np.sin(1.3 * t + ph[2])], -1)
        eye = base + wobble
        to_c = _LOOK_AT - base
        yaw_c = math.atan2(to_c[0], to_c[2])
        yaw = yaw_c + sign * 0.6 * np.sin(0.6 * t)
        pitch = -0.06 + 0.12 * np.sin(0.8 * t + ph[3])
        R = _look_rotation(_forward_from_angles(yaw, pitch), 0.05 * np.sin(0.5 * t + ph[4]))
    elif camera_motion == "translation":
        base = 3.6 * radial + np.array([0.0, 1.5, 0.0])
        eye = (
            base
            + (sign * 1.3 * np.sin(0.45 * t))[:, None] * tangent
            - (0.45 * np.sin(0.3 * t))[:, None] * radial
            + (0.15 * np.sin(0.6 * t))[:, None] * up
        )
        to_c = _LOOK_AT - base
        yaw = math.atan2(to_c[0], to_c[2]) + 0.01 * np.sin(0.4 * t + ph[1])
        pitch = np.full(T, math.atan2(to_c[1], math.hypot(to_c[0], to_c[2])))
        R = _look_rotation(_forward_from_angles(yaw, pitch), np.zeros(T))
    else:  # static
        base = 3.6 * radial + np.array([0.0, 1.5, 0.0])
        eye = base + 0.003 * np.stack([np.sin(2.1 * t + ph[0]), np.sin(1.7 * t + ph[1]), np.sin(2.9 * t + ph[2])], -1)
        to_c = _LOOK_AT - base
        yaw = math.atan2(to_c[0], to_c[2]) + 0.001 * np.sin(1.9 * t + ph[3])
        pitch = math.atan2(to_c[1], math.hypot(to_c[0], to_c[2])) + 0.001 * np.sin(2.3 * t + ph[4])
        R = _look_rotation(_forward_from_angles(yaw, pitch), 0.001 * np.sin(1.3 * t + ph[5]))

    out = np.zeros((T, 4, 4))
    out[:, :3, :3] = R
    out[:, :3, 3] = eye
    out[:, 3, 3] = 1.0
    return out


# --------------------------------------------------------------------------------------
# Scene content
# --------------------------------------------------------------------------------------


@dataclass
class _Palette:
    """Four colours (RGB in [0, 1]) a procedural texture mixes."""

    a: np.ndarray
    b: np.ndarray
    patch: np.ndarray
    spot: np.ndarray


def _random_palette(rng: np.random.Generator) -> _Palette:
    def colour(lo: float, hi: float) -> np.ndarray:
        hue = rng.uniform(0, 1)
        # A saturated hue, scaled into [lo, hi] brightness.
        rgb = np.clip(np.abs(((hue * 6 + np.array([0.0, 4.0, 2.0])) % 6) - 3) - 1, 0, 1)
        return lo + (hi - lo) * (0.25 + 0.75 * rgb)

    return _Palette(a=colour(0.05, 0.35), b=colour(0.55, 1.0), patch=colour(0.2, 0.95), spot=colour(0.0, 1.0) * rng.choice([0.15, 1.0]))


@dataclass
class _Furniture:
    center: np.ndarray
    half: np.ndarray
    R: np.ndarray
    palette: _Palette
    tex_offset: np.ndarray


@dataclass
class _MovingObject:
    """One moving object; its state is a smooth function of time ``t`` in seconds."""

    id: int
    rigid: bool
    base_half: np.ndarray  # rigid: half sizes; ellipsoid: mean semi-axes
    bound_radius: float  # radius of a sphere around the centre containing the object at all times
    path_radius: float
    path_angle0: float
    path_speed: float
    path_wobble_freq: float
    path_wobble_phase: float
    height0: float
    height_amp: float
    height_freq: float
    height_phase: float
    q0: np.ndarray
    spin_axis: np.ndarray
    spin_speed: float
    deform_freq: np.ndarray
    deform_phase: np.ndarray
    palette: _Palette
    tex_offset: np.ndarray

    def center(self, t: np.ndarray) -> np.ndarray:
        rho = self.path_radius * (0.55 + 0.4 * np.sin(self.path_wobble_freq * t + self.path_wobble_phase))
        ang = self.path_angle0 + self.path_speed * t
        y = self.height0 + self.height_amp * np.sin(self.height_freq * t + self.height_phase)
        return np.stack([rho * np.cos(ang), y, rho * np.sin(ang)], axis=-1)

    def quaternion(self, t: np.ndarray) -> np.ndarray:
        """(T, 4) float64 unit wxyz quaternions (object-to-world rotation, ``w >= 0``) at
        times ``t`` (T,) seconds: the initial orientation ``q0``, then the spin about ``spin_axis``."""
        import torch

        from dynamicverse.geometry.rotations import quaternion_multiply_wxyz, standardize_quaternion_wxyz

        spin = _quat_axis_angle(self.spin_axis, self.spin_speed * t)
        q = quaternion_multiply_wxyz(torch.from_numpy(spin), torch.from_numpy(self.q0)).numpy()
        q = q / np.linalg.norm(q, axis=-1, keepdims=True)
        return standardize_quaternion_wxyz(torch.from_numpy(q)).numpy()

    def half_size(self, t: np.ndarray) -> np.ndarray:
        """(T, 3) half extents of the object's box (the ellipsoid's current semi-axes)."""
        t = np.asarray(t, dtype=np.float64)
        if self.rigid:
            return np.broadcast_to(self.base_half, t.shape + (3,)).copy()
        return self.base_half * (1.0 + 0.25 * np.sin(self.deform_freq * t[..., None] + self.deform_phase))


def _make_furniture(seed: int) -> list[_Furniture]:
    rng = _rng(seed, _STREAM_LAYOUT)
    count = 3
    start = rng.uniform(0, 2 * math.pi)
    out = []
    for j in range(count):
        ang = start + 2 * math.pi * j / count + rng.uniform(-0.4, 0.4)
        half_xz = rng.uniform(0.25, 0.4, size=2)
        height = rng.uniform(0.6, 2.2)
        half = np.array([half_xz[0], height / 2, half_xz[1]])
        center = np.array([_FURNITURE_RADIUS * math.cos(ang), height / 2, _FURNITURE_RADIUS * math.sin(ang)])
        yaw = rng.uniform(0, math.pi)
        c, s = math.cos(yaw), math.sin(yaw)
        R = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
        out.append(_Furniture(center, half, R, _random_palette(rng), rng.uniform(0, 200, size=2)))
    return out


def _make_objects(seed: int, num_objects: int, object_scale: float, nonrigid: bool) -> list[_MovingObject]:
    rng = _rng(seed, _STREAM_OBJECTS)
    out = []
    for k in range(1, num_objects + 1):
        rigid = not (nonrigid and k == num_objects)
        if rigid:
            base_half = object_scale * rng.uniform(0.22, 0.45, size=3)
            bound = float(np.linalg.norm(base_half))
        else:
            base_half = object_scale * rng.uniform(0.25, 0.42, size=3)
            bound = float(1.25 * base_half.max())
        path_radius = max(0.0, _OBJECT_FREE_RADIUS - bound) / 0.95
        y_lo, y_hi = bound + 0.02, float(ROOM_HI[1]) - bound - 0.02
        if y_lo > y_hi:
            height0, height_amp = float(ROOM_HI[1]) / 2, 0.0
        else:
            height_amp = min(0.2, (y_hi - y_lo) / 2)
            height0 = rng.uniform(y_lo + height_amp, max(y_lo + height_amp, min(y_hi - height_amp, y_lo + height_amp + 0.8)))
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        q0 = rng.normal(size=4)
        q0 /= np.linalg.norm(q0)
        out.append(
            _MovingObject(
                id=k,
                rigid=rigid,
                base_half=base_half,
                bound_radius=bound,
                path_radius=path_radius,
                path_angle0=rng.uniform(0, 2 * math.pi),
                path_speed=rng.choice([-1.0, 1.0]) * rng.uniform(0.25, 0.5),
                path_wobble_freq=rng.uniform(0.3, 0.7),
                path_wobble_phase=rng.uniform(0, 2 * math.pi),
                height0=float(height0),
                height_amp=float(height_amp),
                height_freq=rng.uniform(0.5, 1.0),
                height_phase=rng.uniform(0, 2 * math.pi),
                q0=q0,
                spin_axis=axis,
                spin_speed=rng.uniform(0.4, 0.9),
                deform_freq=rng.uniform(1.0, 2.0, size=3),
                deform_phase=rng.uniform(0, 2 * math.pi, size=3),
                palette=_random_palette(rng),
                tex_offset=rng.uniform(0, 200, size=3),
            )
        )
    return out


# --------------------------------------------------------------------------------------
# Procedural texture (float32, deterministic)
# --------------------------------------------------------------------------------------


class _Texture:
    """Value-noise tables of one scene: multi-octave noise, sharp patches and spots."""

    def __init__(self, seed: int):
        rng = _rng(seed, _STREAM_TEXTURE)
        t2 = rng.random((256, 256), dtype=np.float32)
        # quad[(i << 8) | j] = lattice values at (i, j), (i+1, j), (i, j+1), (i+1, j+1)
        right = np.roll(t2, -1, axis=0)
        self.quad = np.stack([t2, right, np.roll(t2, -1, axis=1), np.roll(right, -1, axis=1)], axis=-1).reshape(-1, 4).copy()
        self.t3 = rng.random(64 * 64 * 64, dtype=np.float32)
        self.spot = rng.random((256 * 256, 4), dtype=np.float32)  # per cell: jitter x, y, radius, kind

    @staticmethod
    def _fade(x: np.ndarray) -> np.ndarray:
        return x * x * (np.float32(3) - np.float32(2) * x)

    def noise2(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """2D value noise in [0, 1] (smoothstep-interpolated lattice values, period 256)."""
        fa, fb = np.floor(a), np.floor(b)
        sa, sb = self._fade(a - fa), self._fade(b - fb)
        cell = ((fa.astype(np.intp) & 255) << 8) | (fb.astype(np.intp) & 255)
        v = self.quad.take(cell, axis=0)  # the cell's four corner values in one gather
        v00, v10, v01, v11 = v[:, 0], v[:, 1], v[:, 2], v[:, 3]
        top = v00 + sa * (v10 - v00)
        bot = v01 + sa * (v11 - v01)
        return top + sb * (bot - top)

    def noise3(self, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
        fl = [np.floor(x) for x in (a, b, c)]
        s = [self._fade(x - f) for x, f in zip((a, b, c), fl)]
        i = [f.astype(np.intp) & 63 for f in fl]
        i1 = [(x + 1) & 63 for x in i]
        t = self.t3

        def val(x, y, z):
            return t.take((x << 12) + (y << 6) + z)

        def lerp(p, q, w):
            return p + w * (q - p)

        x0 = lerp(lerp(val(i[0], i[1], i[2]), val(i1[0], i[1], i[2]), s[0]), lerp(val(i[0], i1[1], i[2]), val(i1[0], i1[1], i[2]), s[0]), s[1])
        x1 = lerp(lerp(val(i[0], i[1], i1[2]), val(i1[0], i[1], i1[2]), s[0]), lerp(val(i[0], i1[1], i1[2]), val(i1[0], i1[1], i1[2]), s[0]), s[1])
        return lerp(x0, x1, s[2])

    def spots(self, a: np.ndarray, b: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
        """Sharp-edged discs on a jittered grid of ``cell`` metres: (inside mask, dark flag)."""
        a = a * np.float32(1.0 / cell)
        b = b * np.float32(1.0 / cell)
        fa, fb = np.floor(a), np.floor(b)
        h = ((fa.astype(np.intp) & 255) << 8) + (fb.astype(np.intp) & 255)
        params = self.spot.take(h, axis=0)
        jx, jy, rad, kind = params[:, 0], params[:, 1], params[:, 2], params[:, 3]
        da = a - fa - (np.float32(0.3) + np.float32(0.4) * jx)
        db = b - fb - (np.float32(0.3) + np.float32(0.4) * jy)
        r = np.float32(0.12) + np.float32(0.16) * rad
        inside = (da * da + db * db < r * r) & (kind < np.float32(0.45))
        return inside, kind < np.float32(0.2)

    def pattern(self, a, b, footprint, freq: float, octaves: int = 4, spot_cell: float = 0.5):
        """Texture pattern of a 2D surface at surface coordinates ``a``, ``b`` (metres, float32).

        ``footprint``: approximate size of the pixel on the surface (metres); octaves finer
        than about two pixels fade to their mean (a cheap, deterministic mip-mapping).

        Returns:
            ``(n, category)``: (N,) float32 noise value in [0, 1] and (N,) int32 category:
            0 = plain noise, 1 = sharp-edged patch, 2 = bright spot, 3 = dark spot.
        """
        total = np.full(a.shape, 0.5, dtype=np.float32)
        amp = np.float32(0.5)
        f = np.float32(freq)
        for o in range(octaves):
            w = np.clip(np.float32(2) - np.float32(4) * f * footprint, 0, 1)
            off = np.float32(31.7 * o)
            live = np.flatnonzero(w)
            if live.size == 0:
                break  # finer octaves have even smaller weights
            if live.size < 0.6 * w.size:  # evaluate only where the octave is not faded out
                total[live] += (amp * w[live]) * (self.noise2(a[live] * f + off, b[live] * f - off) - np.float32(0.5))
            else:
                total += (amp * w) * (self.noise2(a * f + off, b * f - off) - np.float32(0.5))
            amp *= np.float32(0.78)
            f *= np.float32(2.0)
        n = np.clip(np.float32(0.5) + np.float32(2.2) * (total - np.float32(0.5)), 0, 1)
        g = np.float32(0.6 * freq)
        patch = self.noise2(a * g + np.float32(101.3), b * g + np.float32(57.1)) > np.float32(0.66)
        spot, dark = self.spots(a, b, spot_cell)
        category = patch.astype(np.int32)
        category[spot] = 2
        category[spot & dark] = 3
        return n, category


def _palette_tables(palettes: list[_Palette], shades) -> tuple[np.ndarray, np.ndarray]:
    """(4 P, 3) float32 ``base`` and ``slope`` so that the colour of pattern ``(n, category)`` on
    palette ``p`` is ``base[4 p + category] + n * slope[4 p + category]`` (shading folded in)."""
    base, slope = [], []
    for pal, sh in zip(palettes, shades):
        base += [pal.a * sh, 0.45 * pal.patch * sh, pal.spot * sh, np.full(3, 0.06) * sh]
        slope += [(pal.b - pal.a) * sh, 0.55 * pal.patch * sh, np.zeros(3), np.zeros(3)]
    return np.asarray(base, dtype=np.float32), np.asarray(slope, dtype=np.float32)


def _colour(n: np.ndarray, index: np.ndarray, tables) -> np.ndarray:
    base, slope = tables
    return base.take(index, axis=0) + n[:, None] * slope.take(index, axis=0)


# --------------------------------------------------------------------------------------
# The world: geometry state per frame, ray casting, rendering
# --------------------------------------------------------------------------------------


_ROOM_FACE_NORMALS = np.array(
    [[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0], [0, 0, 1.0], [0, 0, -1.0]]
)


def _lambert(normals: np.ndarray) -> np.ndarray:
    """Shading factor of unit world normals (..., 3): ambient + key + fill light."""
    return 0.42 + 0.58 * np.clip(normals @ _LIGHT_KEY, 0, None) + 0.22 * np.clip(normals @ _LIGHT_FILL, 0, None)


@dataclass
class _Primitive:
    """A primitive's pose in one frame."""

    code: int
    kind: str  # "box" or "ellipsoid"
    center: np.ndarray
    R: np.ndarray
    half: np.ndarray


class SyntheticWorld:
    """Everything about one synthetic scene; renders any frame on demand.

    Attributes:
        cam2world: (T, 4, 4) camera poses.
        K: (3, 3) intrinsics (the same for every frame).
        objects: the moving objects (ids 1..num_objects).
        furniture: the static boxes.
        centers, quaternions, sizes: (num_objects, T, 3/4/3) exact per-frame oriented boxes
            of the moving objects (world frame, wxyz, full extents).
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
        _check_positive_int(height, "height")
        _check_positive_int(width, "width")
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
        self.furniture = _make_furniture(seed)
        self.objects = _make_objects(seed, int(num_objects), float(object_scale), bool(nonrigid))
        self.texture = _Texture(seed)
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
        self._room_palettes = [_random_palette(_rng(seed, 100 + f)) for f in range(6)]
        self._room_tables = _palette_tables(self._room_palettes, _lambert(_ROOM_FACE_NORMALS))

    # ---- geometry ----------------------------------------------------------------------

    def primitives(self, i: int) -> list[_Primitive]:
        """Furniture and moving objects as posed in frame ``i``."""
        prims = [_Primitive(FURNITURE_CODE + j, "box", f.center, f.R, f.half) for j, f in enumerate(self.furniture)]
        for j, obj in enumerate(self.objects):
            prims.append(
                _Primitive(
                    OBJECT_CODE + obj.id,
                    "box" if obj.rigid else "ellipsoid",
                    self.centers[j, i],
                    self._rotations[j, i],
                    0.5 * self.sizes[j, i],
                )
            )
        return prims

    def _window(self, i: int, prim: _Primitive):
        """Pixel rectangle ``(v0, v1, u0, u1)`` (inclusive) containing every pixel whose ray can
        hit ``prim`` in frame ``i``, or ``None`` if no pixel can.

        The primitive lies inside its box, and when all 8 box corners are in front of the
        camera the image of the box lies inside the bounding rectangle of the projected
        corners (projection of a convex set in front of the camera); a 1-pixel margin covers
        rounding. A box straddling the camera plane gets the whole image; one entirely
        behind the camera gets ``None``.
        """
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
        corners = prim.center + (signs * prim.half) @ prim.R.T
        T = self.cam2world[i]
        cam = (corners - T[:3, 3]) @ T[:3, :3]
        z = cam[:, 2]
        H, W = self.height, self.width
        if np.all(z <= 1e-9):
            return None
        if np.any(z <= 1e-3):
            return 0, H - 1, 0, W - 1
        u = self.K[0, 0] * cam[:, 0] / z + self.K[0, 2]
        v = self.K[1, 1] * cam[:, 1] / z + self.K[1, 2]
        u0, u1 = max(0, math.floor(u.min()) - 1), min(W - 1, math.ceil(u.max()) + 1)
        v0, v1 = max(0, math.floor(v.min()) - 1), min(H - 1, math.ceil(v.max()) + 1)
        if u0 > u1 or v0 > v1:
            return None
        return v0, v1, u0, u1

    def _rays(self, i: int, rows: np.ndarray, cols: np.ndarray):
        """World ray directions (un-normalised, camera-z component 1, so the ray parameter is
        z-depth) of the pixel centres at ``rows`` x ``cols``; each (h, w) float64."""
        K = self.K
        x = ((cols.astype(np.float64) - K[0, 2]) / K[0, 0])[None, :]
        y = ((rows.astype(np.float64) - K[1, 2]) / K[1, 1])[:, None]
        R = self.cam2world[i, :3, :3]
        return tuple(R[r, 0] * x + R[r, 1] * y + R[r, 2] for r in range(3))

    def trace(self, i: int, rect=None, step: int = 1):
        """Cast the pixel rays of frame ``i``: all pixels, or those of rectangle
        ``rect = (v0, v1, u0, u1)`` (inclusive), every ``step``-th row and column.

        Every pixel's result depends only on the pixel, never on the rectangle or step, so
        a partial trace agrees bit for bit with the full one.

        Returns:
            ``(t, code, t_room, room_code, d)``: z-depth of the nearest hit (float64), its
            surface code (int16), the room-only hit and face, and the ray directions.
        """
        v0, v1, u0, u1 = rect if rect is not None else (0, self.height - 1, 0, self.width - 1)
        rows, cols = np.arange(v0, v1 + 1, step), np.arange(u0, u1 + 1, step)
        d = self._rays(i, rows, cols)
        o = self.cam2world[i, :3, 3]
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
            for prim in self.primitives(i):
                win = self._window(i, prim)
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
                th = self._intersect(prim, o, ds)
                closer = th < t[sl]  # NaN (miss) compares False
                np.copyto(t[sl], th, where=closer)
                np.copyto(code[sl], np.int16(prim.code), where=closer)
        return t, code, t_room, room_code, d

    @staticmethod
    def _intersect(prim: _Primitive, o: np.ndarray, d) -> np.ndarray:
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
            out["rgb"] = self._shade(i, t, code, t_room, room_code, d)
        return out

    def _shade(self, i, t, code, t_room, room_code, d) -> np.ndarray:
        H, W = t.shape
        o = self.cam2world[i, :3, 3]
        fx = float(self.K[0, 0])
        tex = self.texture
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
        col = _colour(n, cat + 4 * flat_code, self._room_tables)
        col = col.reshape(H, W, 3)

        flat = code.ravel()
        for prim in self.primitives(i):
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
                    obj = self.objects[prim.code - OBJECT_CODE - 1]
                    palette, offset, freq, cell = obj.palette, obj.tex_offset[:2], 3.0, 0.16
                else:
                    furn = self.furniture[prim.code - FURNITURE_CODE]
                    palette, offset, freq, cell = furn.palette, furn.tex_offset, 2.5, 0.25
                ua = (ua + offset[0] + 13.1 * face).astype(np.float32)
                ub = (ub + offset[1] + 29.3 * face).astype(np.float32)
                ndotd = np.abs(normal[:, 0] * dm[0] + normal[:, 1] * dm[1] + normal[:, 2] * dm[2])
                fpm = (tm * (dm[0] ** 2 + dm[1] ** 2 + dm[2] ** 2) / (fx * np.maximum(ndotd, 1e-6))).astype(np.float32)
                n, cat = tex.pattern(ua, ub, fpm, freq, octaves=4, spot_cell=cell)
                c = _colour(n, cat, _palette_tables([palette], [1.0]))
            else:
                obj = self.objects[prim.code - OBJECT_CODE - 1]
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
            c = c * _lambert(normal)[:, None].astype(np.float32)
            col.reshape(-1, 3)[m] = c
        return np.clip(col * np.float32(255) + np.float32(0.5), 0, 255).astype(np.uint8)

    # ---- per-scene ground truth ------------------------------------------------------------

    def visible_frames(self) -> dict[int, list[int]]:
        """Frames where each moving object has at least one pixel, by object id.

        Exact: for each frame and object, only the object's screen window (see
        :meth:`_window`) is traced, with all occluders, using the same per-pixel code as the
        full render (no shading), so the result equals ``instance_mask == id`` of the
        rendered frames while costing a small fraction of a render. The window is first
        traced on a sparse grid (every 4th row and column); only if no grid pixel shows the
        object is the whole window traced.
        """
        out: dict[int, list[int]] = {obj.id: [] for obj in self.objects}
        for i in range(self.num_frames):
            for prim in self.primitives(i):
                if prim.code < OBJECT_CODE:
                    continue
                win = self._window(i, prim)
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


def _check_positive_int(value, name: str) -> None:
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value <= 0:
        raise GeometryError(f"expected a positive int, got {value!r}", field=name)
