"""What a synthetic room holds: its bounds, surface codes, static furniture and moving objects.

Furniture draws from the layout stream and the moving objects from the objects stream
(:mod:`dynamicverse.synthetic._common`), each in a fixed order, so the same seed gives the
same room whatever else changes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dynamicverse.synthetic._common import STREAM_LAYOUT, STREAM_OBJECTS, random_stream
from dynamicverse.synthetic.texture import Palette, random_palette

__all__ = ["FLOOR_CODE", "FURNITURE_CODE", "OBJECT_CODE", "ROOM_HI", "ROOM_LO"]

#: Room corners (world frame, y up, metres): a 12 x 4 x 12 m closed box.
ROOM_LO = np.array([-6.0, 0.0, -6.0])
ROOM_HI = np.array([6.0, 4.0, 6.0])
#: Surface code of the floor in ``render(i)["surface"]``.
FLOOR_CODE = 2
#: Surface code of static furniture box ``j`` is ``FURNITURE_CODE + j``.
FURNITURE_CODE = 10
#: Surface code of the moving object with instance id ``k`` is ``OBJECT_CODE + k``.
OBJECT_CODE = 100

#: Moving objects (bounding spheres included) stay within this horizontal radius of the room
#: centre; furniture stands at ``_FURNITURE_RADIUS`` (its footprint reaches at most 0.57 m nearer).
_OBJECT_FREE_RADIUS = 2.7
_FURNITURE_RADIUS = 5.1


def _quat_axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """(..., 4) wxyz quaternions rotating by ``angle`` (...) about the unit ``axis`` (3,)."""
    half = 0.5 * np.asarray(angle, dtype=np.float64)
    return np.concatenate([np.cos(half)[..., None], np.sin(half)[..., None] * axis], axis=-1)


@dataclass
class Furniture:
    center: np.ndarray
    half: np.ndarray
    R: np.ndarray
    palette: Palette
    tex_offset: np.ndarray


@dataclass
class MovingObject:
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
    palette: Palette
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


def make_furniture(seed: int) -> list[Furniture]:
    rng = random_stream(seed, STREAM_LAYOUT)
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
        out.append(Furniture(center, half, R, random_palette(rng), rng.uniform(0, 200, size=2)))
    return out


def make_objects(seed: int, num_objects: int, object_scale: float, nonrigid: bool) -> list[MovingObject]:
    rng = random_stream(seed, STREAM_OBJECTS)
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
            MovingObject(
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
                palette=random_palette(rng),
                tex_offset=rng.uniform(0, 200, size=3),
            )
        )
    return out
