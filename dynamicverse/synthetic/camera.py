"""The synthetic camera: fixed pinhole intrinsics and the four smooth camera paths.

The camera draws only from its own random stream (:data:`STREAM_CAMERA`), so its path does
not change with the number of objects or the image size.
"""

from __future__ import annotations

import math

import numpy as np

from dynamicverse.errors import GeometryError
from dynamicverse.synthetic._common import STREAM_CAMERA, check_positive_int, random_stream

__all__ = ["CAMERA_MOTIONS", "camera_trajectory", "intrinsics"]

#: Accepted values of ``camera_motion``.
CAMERA_MOTIONS = ("orbit", "rotation", "translation", "static")
#: The camera stays outside this horizontal radius of the room centre (the paths below keep to it).
_CAMERA_MIN_RADIUS = 3.1
#: The point the paths look at (world frame, y up, metres).
_LOOK_AT = np.array([0.0, 1.0, 0.0])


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
    check_positive_int(num_frames, "num_frames")
    if camera_motion not in CAMERA_MOTIONS:
        raise GeometryError(f"expected camera_motion in {CAMERA_MOTIONS}, got {camera_motion!r}", field="camera_motion")
    if not (np.isfinite(fps) and fps > 0):
        raise GeometryError(f"expected a positive fps, got {fps}", field="fps")
    rng = random_stream(seed, STREAM_CAMERA)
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
