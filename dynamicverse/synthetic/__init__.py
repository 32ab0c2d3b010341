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

Modules:
    - :mod:`~dynamicverse.synthetic.camera`: intrinsics and the camera paths.
    - :mod:`~dynamicverse.synthetic.objects`: room bounds, surface codes, furniture, moving objects.
    - :mod:`~dynamicverse.synthetic.texture`: palettes and procedural noise textures.
    - :mod:`~dynamicverse.synthetic.render`: ray casting and shading of one frame.
    - :mod:`~dynamicverse.synthetic.scene`: :class:`SyntheticWorld`, :class:`SyntheticFrames`,
      :func:`build_world` and :func:`make_scene`.
    - ``_common``: the random streams (one generator per part) and an argument check.
"""

from dynamicverse.synthetic.camera import CAMERA_MOTIONS, camera_trajectory, intrinsics
from dynamicverse.synthetic.objects import FLOOR_CODE, FURNITURE_CODE, OBJECT_CODE, ROOM_HI, ROOM_LO
from dynamicverse.synthetic.scene import SyntheticFrames, SyntheticWorld, build_world, make_scene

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
