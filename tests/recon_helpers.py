"""Ground truth for reconstruction tests, built from synthetic scenes."""

from __future__ import annotations

import numpy as np

from dynamicverse.reconstruction.state import DYNAMIC, STATIC, Tracks


def ground_truth_tracks(scene, *, step: int = 8, seed_frames=(0,), noise_px: float = 0.0, seed: int = 0):
    """Tracks of pixels on a ``step`` grid of each seed frame, followed with the scene's exact
    correspondences; visible where inside the image and not occluded (depth test).

    Returns ``(tracks, object_id (N,))`` with the instance id each track starts on (0 = static).
    """
    world = scene.frames.world
    T, H, W = len(scene.frames), scene.info.height, scene.info.width
    depths = np.stack([scene.frames[j].depth for j in range(T)])
    rng = np.random.default_rng(seed)
    uvs, viss, ids = [], [], []
    vv, uu = np.mgrid[step // 2: H: step, step // 2: W: step]
    for s in seed_frames:
        uv = np.zeros((vv.size, T, 2))
        vis = np.zeros((vv.size, T), bool)
        for j in range(T):
            c = world.correspondences(s, j)
            p = c["uv"][vv, uu].reshape(-1, 2)
            d = c["depth"][vv, uu].reshape(-1)
            inside = (d > 0) & np.isfinite(p).all(1) & (p[:, 0] >= 0) & (p[:, 0] <= W - 1) & (p[:, 1] >= 0) & (p[:, 1] <= H - 1)
            ui = np.clip(np.rint(np.nan_to_num(p[:, 0])).astype(int), 0, W - 1)
            vi = np.clip(np.rint(np.nan_to_num(p[:, 1])).astype(int), 0, H - 1)
            uv[:, j] = np.nan_to_num(p)
            vis[:, j] = inside & (np.abs(depths[j][vi, ui] - d) < 0.03 * np.abs(d))
        uvs.append(uv), viss.append(vis), ids.append(scene.frames[s].instance_mask[vv, uu].reshape(-1))
    uv = np.concatenate(uvs)
    if noise_px:
        uv = uv + rng.normal(0, noise_px, uv.shape)
    return Tracks(uv, np.concatenate(viss)), np.concatenate(ids)


def labels_from_objects(object_id: np.ndarray) -> np.ndarray:
    """Track labels from the instance id each track starts on."""
    return np.where(object_id > 0, DYNAMIC, STATIC).astype(np.int8)


def ground_truth_video(scene):
    """``(rgb (T,H,W,3), depth (T,H,W), K (3,3), cam2world (T,4,4), instance (T,H,W))`` of a scene."""
    frames = [scene.frames[i] for i in range(len(scene.frames))]
    return (
        np.stack([f.rgb for f in frames]),
        np.stack([f.depth for f in frames]),
        frames[0].K.copy(),
        np.stack([f.cam2world for f in frames]),
        np.stack([f.instance_mask for f in frames]),
    )
