"""Offline point tracking: pyramidal Lucas-Kanade with forward-backward checks.

:class:`LucasKanadeTracker` needs only OpenCV and runs anywhere; it is the tracker of tests,
CI and the demo. The learned tracker of the paper (CoTracker3) is in
:mod:`dynamicverse.models.adapters.cotracker`. Accuracy and speed: ``docs/models.md``.
"""

from __future__ import annotations

import numpy as np

from dynamicverse.models.base import check_frames
from dynamicverse.reconstruction.state import Tracks

__all__ = ["LucasKanadeTracker", "auto_window"]

#: The automatic LK window: about this fraction of the image's shorter side ...
WINDOW_FRACTION = 2 / 15
#: ... and within these bounds (pixels, odd).
WINDOW_BOUNDS = (7, 21)


def auto_window(height: int, width: int) -> int:
    """The odd LK window, in pixels, for ``height`` x ``width`` frames: the shorter side times
    :data:`WINDOW_FRACTION`, rounded to the nearest integer, made odd (upward), clamped to
    :data:`WINDOW_BOUNDS`. 96 x 160 -> 13, 128 x 224 -> 17, 147 px and more -> 21 (the fixed
    default before; why: ``docs/reconstruction.md``, "Structured depth priors")."""
    lo, hi = WINDOW_BOUNDS
    return min(hi, max(lo, int(round(min(height, width) * WINDOW_FRACTION)) | 1))


class LucasKanadeTracker:
    """Pyramidal Lucas-Kanade (``cv2.calcOpticalFlowPyrLK``) tracks seeded on a grid.

    Every ``seed_every`` frames (frames 0, seed_every, 2 * seed_every, ...) points are seeded
    on a regular grid with ``grid_step`` pixels spacing (at integer pixel centres, offset by
    ``grid_step // 2`` from the top-left corner); seeds in low-texture areas are skipped (the
    smallest eigenvalue of the structure tensor over a ``window`` x ``window`` patch, as
    ``cv2.cornerMinEigenVal`` computes it, must reach ``min_eigenvalue``). With
    ``good_features=True`` the strongest corners of ``cv2.goodFeaturesToTrack`` (at least
    ``grid_step / 2`` px apart) replace the grid. Each seed is tracked frame to frame both
    FORWARD (to the end of the video) and BACKWARD (to the start), so one track holds the
    seed and both halves. At every step ``t -> t +- 1`` the point is tracked back again and
    the track ends (for good, in that direction) when

    * OpenCV reports the point lost (status 0, or the structure tensor is too weak),
    * the round trip misses the start by more than ``fb_threshold_px`` pixels, which removes
      most points that get occluded or land on differently moving surfaces, or
    * the point leaves the image (outside ``[0, W - 1] x [0, H - 1]``), or
    * its patch no longer looks like the seed's (``ncc_threshold``; occlusion by a
      moving edge, which the forward-backward check alone misses).

    Args:
        grid_step: seed spacing in pixels.
        seed_every: frames between seed frames.
        window: LK window size in pixels (odd), also the texture test's patch size; None
            (default): :func:`auto_window` of the frames' size (21 from 147 px on the shorter
            side, 13 at 96 x 160; a 21-px window on 96-px frames biases the tracks).
        levels: number of pyramid levels (``maxLevel = levels - 1``).
        fb_threshold_px: forward-backward round-trip tolerance in pixels.
        max_tracks: keep at most this many tracks in total (the most textured seeds of each
            seed frame, the same number per seed frame); None: all.
        min_eigenvalue: texture threshold for seeds (``cv2.cornerMinEigenVal`` units, i.e. the
            squared image gradient of an image scaled to [0, 1] summed over the patch).
        good_features: seed at ``cv2.goodFeaturesToTrack`` corners instead of a grid.
        max_iterations: LK iterations per pyramid level.
        anchor_tolerance_px: drift correction (the "template update" strategy of Matthews,
            Ishikawa and Baker 2004): after each frame-to-frame step the point is aligned once
            more directly against its SEED frame, starting from the frame-to-frame estimate; the
            corrected position replaces it when that alignment converges within this many
            pixels of it (otherwise, e.g. after a large appearance change, the frame-to-frame
            estimate is kept). None: no correction (plain frame-to-frame chaining, which drifts).
        ncc_threshold: appearance check against the seed: the track also ends when the
            normalised cross-correlation between the ``(2 * ncc_radius + 1)``-pixel square patch
            around the seed and the patch around the current position (bilinear) drops below
            this. The forward-backward check cannot see an occluding edge that sweeps over a
            point and drags the track along (the edge is itself consistent both ways); this
            check does. None: off.
        ncc_radius: half size of the appearance-check patch, pixels.

    Deterministic: the same frames and arguments give identical tracks. Vectorised: one
    pair of LK calls per frame pair and direction for all live points.
    """

    def __init__(
        self,
        grid_step: int = 10,
        seed_every: int = 10,
        window: int | None = None,
        levels: int = 3,
        fb_threshold_px: float = 1.0,
        max_tracks: int | None = None,
        *,
        min_eigenvalue: float = 1e-3,
        good_features: bool = False,
        max_iterations: int = 30,
        anchor_tolerance_px: float | None = 2.0,
        ncc_threshold: float | None = 0.6,
        ncc_radius: int = 5,
    ):
        sizes = [("grid_step", grid_step), ("seed_every", seed_every), ("levels", levels)]
        for name, value in sizes + ([] if window is None else [("window", window)]):
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be a positive int or None, got {value!r}" if name == "window"
                                 else f"{name} must be a positive int, got {value!r}")
        if window is not None and window < 3:
            raise ValueError(f"window must be >= 3, got {window}")
        if not fb_threshold_px > 0:
            raise ValueError(f"fb_threshold_px must be > 0, got {fb_threshold_px!r}")
        if max_tracks is not None and (not isinstance(max_tracks, (int, np.integer)) or max_tracks < 1):
            raise ValueError(f"max_tracks must be a positive int or None, got {max_tracks!r}")
        self.grid_step = int(grid_step)
        self.seed_every = int(seed_every)
        self.window = None if window is None else int(window)
        self.levels = int(levels)
        self.fb_threshold_px = float(fb_threshold_px)
        self.max_tracks = None if max_tracks is None else int(max_tracks)
        self.min_eigenvalue = float(min_eigenvalue)
        self.good_features = bool(good_features)
        self.max_iterations = int(max_iterations)
        self.anchor_tolerance_px = None if anchor_tolerance_px is None else float(anchor_tolerance_px)
        self.ncc_threshold = None if ncc_threshold is None else float(ncc_threshold)
        self.ncc_radius = int(ncc_radius)

    def __repr__(self) -> str:
        return (
            f"LucasKanadeTracker(grid_step={self.grid_step}, seed_every={self.seed_every}, window={self.window}, "
            f"levels={self.levels}, fb_threshold_px={self.fb_threshold_px}, max_tracks={self.max_tracks})"
        )

    def window_for(self, height: int, width: int) -> int:
        """The LK window (pixels) used on ``height`` x ``width`` frames: ``window``, or
        :func:`auto_window` when it is None."""
        return auto_window(height, width) if self.window is None else self.window

    # ---- seeding -------------------------------------------------------------------------

    def seeds(self, grey: np.ndarray, limit: int | None = None) -> np.ndarray:
        """(M, 2) float32 seed pixels ``(u, v)`` of one grey frame, most textured first when capped."""
        import cv2

        H, W = grey.shape
        window = self.window_for(H, W)
        eig = cv2.cornerMinEigenVal(grey, window, ksize=3)
        if self.good_features:
            pts = cv2.goodFeaturesToTrack(
                grey,
                maxCorners=limit or 0,
                qualityLevel=0.01,
                minDistance=max(1.0, self.grid_step / 2),
                blockSize=min(window, 7),
            )
            if pts is None:
                return np.zeros((0, 2), np.float32)
            uv = np.round(pts.reshape(-1, 2)).astype(np.int64)
        else:
            off = self.grid_step // 2
            us, vs = np.meshgrid(np.arange(off, W, self.grid_step), np.arange(off, H, self.grid_step))
            uv = np.stack([us.ravel(), vs.ravel()], axis=1).astype(np.int64)
        strength = eig[uv[:, 1], uv[:, 0]]
        keep = strength >= self.min_eigenvalue
        uv, strength = uv[keep], strength[keep]
        if limit is not None and len(uv) > limit:
            order = np.argsort(-strength, kind="stable")[:limit]
            uv = uv[np.sort(order)]
        return uv.astype(np.float32)

    # ---- tracking ------------------------------------------------------------------------

    def track(self, frames: np.ndarray) -> Tracks:
        """Tracks over ``frames`` ((T, H, W, 3) uint8 RGB, or (T, H, W) uint8 grey)."""
        return self.track_with_seeds(frames)[0]

    def track_with_seeds(self, frames: np.ndarray) -> tuple[Tracks, np.ndarray]:
        """Like :meth:`track`, also returning the (N,) int64 seed frame of each track (where
        ``uv`` is the seed pixel exactly)."""
        import cv2

        arr = np.asarray(frames)
        if arr.ndim == 3 and arr.dtype == np.uint8:
            grey = arr
        else:
            arr = check_frames(arr)
            grey = np.stack([cv2.cvtColor(np.ascontiguousarray(f), cv2.COLOR_RGB2GRAY) for f in arr])
        T, H, W = grey.shape
        seed_frames = list(range(0, T, self.seed_every))
        limit = None if self.max_tracks is None else max(1, self.max_tracks // len(seed_frames))
        seeds = [self.seeds(grey[s], limit) for s in seed_frames]
        counts = [len(s) for s in seeds]
        N = int(sum(counts))
        uv = np.zeros((N, T, 2), np.float32)
        visible = np.zeros((N, T), bool)
        seed_of = np.repeat(np.asarray(seed_frames, np.int64), counts)
        starts = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        for k, s in enumerate(seed_frames):
            uv[starts[k] : starts[k + 1], s] = seeds[k]
            visible[starts[k] : starts[k + 1], s] = True
        if N and T > 1:
            self._sweep(grey, uv, visible, seed_frames, starts, seed_of, forward=True)
            self._sweep(grey, uv, visible, seed_frames, starts, seed_of, forward=False)
        uv[~visible] = 0.0
        return Tracks(uv, visible), seed_of

    def _lk(self, img_a, img_b, pts: np.ndarray, init: np.ndarray | None = None, max_level: int | None = None):
        import cv2

        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, self.max_iterations, 0.01)
        level = self.levels - 1 if max_level is None else max_level
        win = (self.window_for(*img_a.shape[:2]),) * 2
        if init is None:
            out, status, _ = cv2.calcOpticalFlowPyrLK(
                img_a, img_b, pts.reshape(-1, 1, 2), None,
                winSize=win, maxLevel=level, criteria=criteria,
            )
        else:
            out, status, _ = cv2.calcOpticalFlowPyrLK(
                img_a, img_b, pts.reshape(-1, 1, 2), np.ascontiguousarray(init.reshape(-1, 1, 2)),
                winSize=win, maxLevel=level, criteria=criteria,
                flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
            )
        return out.reshape(-1, 2), status.reshape(-1).astype(bool)

    def _patches(self, img: np.ndarray, pts: np.ndarray) -> np.ndarray:
        """(M, P) bilinear patches of a float32 image around ``pts``, zero-mean and unit-norm rows."""
        import cv2

        r = self.ncc_radius
        d = np.arange(-r, r + 1, dtype=np.float32)
        du, dv = np.meshgrid(d, d)
        mx = (pts[:, 0:1] + du.ravel()[None]).astype(np.float32)
        my = (pts[:, 1:2] + dv.ravel()[None]).astype(np.float32)
        out = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        out = out - out.mean(axis=1, keepdims=True)
        norm = np.linalg.norm(out, axis=1, keepdims=True)
        return np.divide(out, norm, out=np.zeros_like(out), where=norm > 1e-6)

    def _anchor(self, grey, uv, seed_of, ids, t2, p1) -> np.ndarray:
        """Drift correction of ``p1`` (positions of tracks ``ids`` at frame ``t2``) against their seed frames."""
        out = p1.copy()
        for s in np.unique(seed_of[ids]):
            if s == t2:
                continue
            sel = np.nonzero(seed_of[ids] == s)[0]
            q, ok = self._lk(grey[s], grey[t2], np.ascontiguousarray(uv[ids[sel], s]), p1[sel], max_level=1)
            ok &= np.isfinite(q).all(axis=1) & (np.linalg.norm(q - p1[sel], axis=1) <= self.anchor_tolerance_px)
            out[sel[ok]] = q[ok]
        return out

    def _sweep(self, grey, uv, visible, seed_frames, starts, seed_of, *, forward: bool) -> None:
        """Propagate every seed in one direction, frame to frame, in place."""
        T, H, W = grey.shape
        order = range(T) if forward else range(T - 1, -1, -1)
        step = 1 if forward else -1
        seed_index = {s: k for k, s in enumerate(seed_frames)}
        use_ncc = self.ncc_threshold is not None
        if use_ncc:
            fgrey = grey.astype(np.float32)
            ref = np.zeros((uv.shape[0], (2 * self.ncc_radius + 1) ** 2), np.float32)
            for k, s in enumerate(seed_frames):
                ids = np.arange(starts[k], starts[k + 1])
                if len(ids):
                    ref[ids] = self._patches(fgrey[s], uv[ids, s])
        live = np.zeros(0, np.int64)  # track ids alive at the current frame
        for t in order:
            if t in seed_index:
                k = seed_index[t]
                live = np.concatenate([live, np.arange(starts[k], starts[k + 1])])
            t2 = t + step
            if not 0 <= t2 < T:
                break
            # (OpenCV's Python binding takes images, not prebuilt pyramids, so each call
            # builds its own pyramid.)
            img_cur, img_next = grey[t], grey[t2]
            if len(live):
                p0 = np.ascontiguousarray(uv[live, t])
                p1, ok1 = self._lk(img_cur, img_next, p0)
                p0b, ok2 = self._lk(img_next, img_cur, p1)
                fb = np.linalg.norm(p0b - p0, axis=1)
                if self.anchor_tolerance_px is not None:
                    p1 = self._anchor(grey, uv, seed_of, live, t2, p1)
                inside = (p1[:, 0] >= 0) & (p1[:, 0] <= W - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= H - 1)
                keep = ok1 & ok2 & inside & np.isfinite(p1).all(axis=1) & (fb <= self.fb_threshold_px)
                if use_ncc and keep.any():
                    idx = np.nonzero(keep)[0]
                    ncc = np.einsum("ij,ij->i", self._patches(fgrey[t2], p1[idx]), ref[live[idx]])
                    keep[idx[ncc < self.ncc_threshold]] = False
                live = live[keep]
                uv[live, t2] = p1[keep]
                visible[live, t2] = True
