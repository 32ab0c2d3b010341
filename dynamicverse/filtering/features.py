"""Per-video quality features of the filtering step (paper section 3.2).

Each feature is one float in [0, 1] computed from a video's frames, metric depth and
cameras (docs/conventions.md: OpenCV camera axes, ``cam2world`` on column vectors, metres,
z-depth with 0 = invalid). The names say which way is good:

========================  ======================================  =====================
feature                   measures                                 1 means
========================  ======================================  =====================
``proximal_depth``        share of pixels closer than 0.5 m        everything very close
``focal_stability``       spread of the per-frame focal length     constant focal length
``blur``                  variance of the Laplacian (log scale)    blurred
``motion_smoothness``     camera jerk relative to camera speed     smooth camera motion
                          (from the cameras, or before the
                          reconstruction from a homography chain)
``distortion``            lens distortion that bends straight      strongly non-perspective
                          lines (plumb-line estimate)
========================  ======================================  =====================

A feature that cannot be computed for a video (no depth, too few frames, no straight lines to
measure) is left out of the result with the reason in :attr:`FeatureReport.missing`; the
quality model treats it as missing. The normalisation constants below are part of the
features' definition: changing any of them changes :data:`FEATURES_VERSION`, and models
trained on another version are refused (:mod:`dynamicverse.filtering.model`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

#: The features, in the order models and tables list them.
FEATURE_NAMES = ("proximal_depth", "focal_stability", "blur", "motion_smoothness", "distortion")
#: Version of the features' definitions and normalisation (saved with every model).
FEATURES_VERSION = 1

#: Depth below which a pixel counts as very close, metres.
NEAR_M = 0.5
#: Spread (std of log focal length) at which ``focal_stability`` is ``exp(-1)``.
FOCAL_SPREAD_SCALE = 0.05
#: Laplacian variances (grey levels squared) taken as fully blurred and fully sharp.
BLUR_VARIANCE_BLURRED = 10.0
BLUR_VARIANCE_SHARP = 1000.0
#: Images are analysed with their short side at most this many pixels (larger ones are shrunk).
ANALYSIS_SHORT_SIDE = 480
#: Flow for the focal-length re-estimates is computed with the short side at most this many pixels.
FLOW_SHORT_SIDE = 240
#: Per-frame motion below these is treated as no motion (metres, radians per frame).
MOTION_EPS_M = 1e-3
MOTION_EPS_RAD = 1e-3
#: Per-frame image motion below this is treated as no motion (fraction of the image diagonal).
IMAGE_MOTION_EPS = 1e-3
#: Division-model coefficients searched by the plumb-line estimate, and the one where
#: ``distortion`` is ``1 - exp(-1)``.
DISTORTION_LAMBDAS = np.round(np.arange(-0.8, 0.4001, 0.025), 3)
DISTORTION_SCALE = 0.2


@dataclass
class VideoClip:
    """What the features are computed from: frames sampled from one video and its cameras."""

    frames: np.ndarray
    """(N, H, W, 3) uint8 RGB frames, sampled evenly from the video (see :func:`sample_indices`)."""
    indices: np.ndarray
    """(N,) int64 indices of those frames in the video."""
    cam2world: np.ndarray | None = None
    """(T, 4, 4) float64 OpenCV camera-to-world poses of EVERY frame of the video, metres; or None."""
    K: np.ndarray | None = None
    """(T, 3, 3) float64 pinhole intrinsics of every frame, pixels; or None."""
    depth: np.ndarray | None = None
    """(N, H, W) float32 metric z-depth at the sampled frames, metres, 0 = invalid; or None."""
    dynamic_mask: np.ndarray | None = None
    """(N, H, W) bool moving pixels at the sampled frames; or None (every pixel static)."""
    K_measured_per_frame: bool = False
    """True when ``K`` holds one measurement per frame (ground truth, a zoom log); False when it
    is one shared estimate repeated (a reconstruction's), whose focal length is then
    re-estimated per frame pair for :func:`focal_stability`."""
    depth_is_metric: bool = True
    """False when ``depth`` has no metric scale (a reconstruction without a depth prior):
    :func:`proximal_depth` is then not computed."""


@dataclass
class FeatureReport:
    """The features of one video."""

    values: dict[str, float] = field(default_factory=dict)
    """Feature name -> value in [0, 1], for the features that could be computed."""
    methods: dict[str, str] = field(default_factory=dict)
    """Feature name -> how it was computed (for provenance), e.g. ``"flow_reestimate:dis"``."""
    missing: dict[str, str] = field(default_factory=dict)
    """Feature name -> why it could not be computed."""


def clip_facts(sources: dict[str, str]) -> dict[str, bool]:
    """``K_measured_per_frame`` and ``depth_is_metric`` of :func:`load_clip` from a scene's
    producers of ``K`` and ``depth`` (``geometry_sources`` or the stored provenance of a written
    dataset): intrinsics are measured per frame when they are ground truth; depth lacks a metric
    scale when the reconstruction ran without a depth prior (``depth_prior=constant``). In the
    pipeline, the ``filter`` stage takes ``depth_is_metric`` from the ``reconstruct`` stage's
    ``geometry_metric`` artefact instead; a written dataset has only its provenance."""
    return {
        "K_measured_per_frame": sources.get("K", "").startswith("ground_truth"),
        "depth_is_metric": "depth_prior=constant" not in sources.get("depth", ""),
    }


def sample_indices(num_frames: int, max_frames: int) -> np.ndarray:
    """(N,) int64 frame indices: ``min(num_frames, max_frames)`` evenly spaced, first and last included."""
    n = min(int(num_frames), int(max_frames))
    return np.unique(np.round(np.linspace(0, num_frames - 1, n)).astype(np.int64))


def load_clip(
    num_frames: int,
    load_rgb: Callable[[int], np.ndarray],
    *,
    max_frames: int,
    cam2world: np.ndarray | None = None,
    K: np.ndarray | None = None,
    load_depth: Callable[[int], np.ndarray] | None = None,
    load_dynamic_mask: Callable[[int], np.ndarray] | None = None,
    K_measured_per_frame: bool = False,
    depth_is_metric: bool = True,
) -> VideoClip:
    """A :class:`VideoClip` of ``max_frames`` evenly sampled frames, read through per-frame loaders
    (frame index -> array), with the video's cameras ((T, 4, 4) and (T, 3, 3) or None)."""
    indices = sample_indices(num_frames, max_frames)

    def stack(load):
        return None if load is None else np.stack([load(int(i)) for i in indices])

    depth = stack(load_depth)
    return VideoClip(
        frames=stack(load_rgb),
        indices=indices,
        cam2world=cam2world,
        K=K,
        depth=None if depth is None else depth.astype(np.float32),
        dynamic_mask=stack(load_dynamic_mask),
        K_measured_per_frame=K_measured_per_frame,
        depth_is_metric=depth_is_metric,
    )


def compute_features(clip: VideoClip, names: Sequence[str] = FEATURE_NAMES, *, flow_model=None) -> FeatureReport:
    """The features ``names`` of ``clip``.

    Args:
        flow_model: a :class:`~dynamicverse.models.base.FlowModel` for the focal-length
            re-estimates (default: OpenCV DIS, ``medium`` preset).
    """
    unknown = sorted(set(names) - set(FEATURE_NAMES))
    if unknown:
        raise ValueError(f"unknown quality features {unknown}; expected some of {list(FEATURE_NAMES)}")
    report = FeatureReport()
    for name in FEATURE_NAMES:
        if name in names:
            value, method = _FEATURES[name](clip, flow_model)
            if isinstance(value, str):
                report.missing[name] = value
            else:
                report.values[name] = float(np.clip(value, 0.0, 1.0))
                report.methods[name] = method
    return report


# -- proximal depth -----------------------------------------------------------------------


def proximal_depth(depth: np.ndarray, near_m: float = NEAR_M) -> float:
    """How much of the video is very close to the camera.

    Per frame: the share of valid pixels (depth > 0) with z-depth below ``near_m`` metres;
    the video's value is the mean over frames (frames without valid depth are skipped).
    Already in [0, 1]; 0 = nothing closer than ``near_m``, 1 = every pixel closer.

    Args:
        depth: (N, H, W) metric z-depth, metres, 0 = invalid.

    Returns:
        The share, or NaN when no frame has valid depth.
    """
    depth = np.asarray(depth, dtype=np.float32)
    valid = depth > 0
    counts = valid.reshape(len(depth), -1).sum(1)
    near = (valid & (depth < near_m)).reshape(len(depth), -1).sum(1)
    has = counts > 0
    return float(np.mean(near[has] / counts[has])) if has.any() else float("nan")


def _proximal_depth(clip: VideoClip, flow_model) -> tuple[float | str, str]:
    if clip.depth is None:
        return "the video has no depth", ""
    if not clip.depth_is_metric:
        return "the depth has no metric scale", ""
    value = proximal_depth(clip.depth)
    return ("no valid depth in the sampled frames", "") if np.isnan(value) else (value, f"depth<{NEAR_M}m")


# -- focal-length stability ---------------------------------------------------------------


def focal_stability(log_focal: np.ndarray) -> float:
    """Stability of the focal length over a video from per-frame log focal lengths.

    ``spread = std_t(log f_t)`` (the relative spread: 0.05 is about 5 %), normalised as
    ``exp(-spread / FOCAL_SPREAD_SCALE)``: 1 = constant focal length, 0.37 at a 5 % spread,
    towards 0 for zooming videos.

    Args:
        log_focal: (N,) natural log of the focal length per frame (any common unit or offset).
    """
    return float(np.exp(-np.std(np.asarray(log_focal, dtype=np.float64)) / FOCAL_SPREAD_SCALE))


def log_focal_of_intrinsics(K: np.ndarray) -> np.ndarray:
    """(T,) log of the mean focal length ``(fx + fy) / 2`` of (T, 3, 3) intrinsics (pixels)."""
    K = np.asarray(K, dtype=np.float64)
    return np.log(0.5 * (K[:, 0, 0] + K[:, 1, 1]))


def focal_scale_between(
    uv: np.ndarray, depth: np.ndarray, target: np.ndarray, K: np.ndarray, R_rel: np.ndarray, t_rel: np.ndarray
) -> float:
    """Focal length of frame b relative to the assumed one, from flow matches of frame a to b.

    The pixels ``uv`` (n, 2) of frame a with z-depth ``depth`` (n,) metres are moved by the camera
    motion a -> b (``X_b = R_rel X_a + t_rel``) and projected with intrinsics ``K`` (3, 3),
    giving ``p`` (n, 2); the flow puts them at ``target`` (n, 2). If frame b's focal length is
    ``s`` times ``K``'s, ``target - c = s (p - c)`` about the principal point ``c``; ``s`` is the
    least-squares fit after two rounds of dropping matches whose residual exceeds three
    times the median. For a camera that rotates more than it translates this is the ratio
    ``f_b / f_a`` of the frames' true focal lengths, whatever ``K`` assumes.

    Returns:
        ``s``, or NaN with fewer than 20 usable matches.
    """
    from dynamicverse.reconstruction.flow_refine import induced_flow

    flow, z = induced_flow(uv, depth, K, R_rel, t_rel)
    c = K[:2, 2]
    pred, obs = uv + flow - c, target - c
    keep = (z > 0) & np.isfinite(pred).all(1)
    pred, obs = pred[keep], obs[keep]
    for _ in range(2):
        if len(pred) < 20:
            return float("nan")
        residual = np.linalg.norm(obs - _scale_fit(pred, obs) * pred, axis=1)
        inlier = residual <= 3 * max(np.median(residual), 1e-3)
        pred, obs = pred[inlier], obs[inlier]
    return _scale_fit(pred, obs) if len(pred) >= 20 else float("nan")


def _scale_fit(pred: np.ndarray, obs: np.ndarray) -> float:
    """Least-squares ``s`` of ``obs = s pred`` over (n, 2) vectors."""
    return float(np.sum(pred * obs) / np.sum(pred * pred))


def reestimated_log_focal(clip: VideoClip, flow_model=None, *, max_points: int = 4000) -> np.ndarray:
    """(N,) log focal length of each sampled frame relative to the first, re-estimated from flow.

    For each pair of consecutive sampled frames (a, b): static pixels of a with valid depth on
    a grid (at most ``max_points``) are matched into b by optical flow (:func:`_flow_matches`),
    and :func:`focal_scale_between` gives ``f_b / f_a`` with the clip's poses, depth and shared
    intrinsics held fixed. The log ratios are summed along the video; a pair without enough
    matches counts as no change.
    """
    from dynamicverse.reconstruction.cameras import world2cam_of

    flow_model = flow_model or _default_flow()
    N, H, W = clip.frames.shape[:3]
    scale = min(1.0, FLOW_SHORT_SIDE / min(H, W))
    small = [_resize(frame, scale) for frame in clip.frames]
    h, w = small[0].shape[:2]
    step = max(1, int(np.ceil(np.sqrt(h * w / max_points))))
    grid = np.stack(np.mgrid[step // 2 : w : step, step // 2 : h : step].reshape(2, -1), 1).astype(np.float64)
    to_full = np.array([W / w, H / h])
    uv = (grid + 0.5) * to_full - 0.5
    ui, vi = np.clip(np.rint(uv).astype(int), 0, [W - 1, H - 1]).T
    R, t = world2cam_of(clip.cam2world[clip.indices])
    log_f = np.zeros(N)
    for b in range(1, N):
        a = b - 1
        target, ok = _flow_matches(flow_model, small[a], small[b], grid)
        d = clip.depth[a, vi, ui].astype(np.float64)
        ok &= d > 0
        if clip.dynamic_mask is not None:
            ok &= ~clip.dynamic_mask[a, vi, ui]
        R_rel = R[b] @ R[a].T
        s = focal_scale_between(uv[ok], d[ok], (target[ok] + 0.5) * to_full - 0.5, clip.K[clip.indices[a]], R_rel, t[b] - R_rel @ t[a])
        log_f[b] = log_f[a] + (np.log(s) if np.isfinite(s) and s > 0 else 0.0)
    return log_f


def _flow_matches(flow_model, frame_a: np.ndarray, frame_b: np.ndarray, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where the integer pixels ``grid`` (n, 2) ``(u, v)`` of frame a land in frame b by forward
    flow, (n, 2), and whether to trust that (n,) bool: inside frame b, and the backward flow
    brings it back within 1 pixel."""
    import cv2

    h, w = frame_a.shape[:2]
    forward = flow_model.flow(frame_a, frame_b)[grid[:, 1].astype(int), grid[:, 0].astype(int)].astype(np.float64)
    target = grid + forward
    backward = cv2.remap(flow_model.flow(frame_b, frame_a), target[:, 0].astype(np.float32), target[:, 1].astype(np.float32),
                         cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan).reshape(-1, 2)
    inside = (target[:, 0] >= 0) & (target[:, 0] <= w - 1) & (target[:, 1] >= 0) & (target[:, 1] <= h - 1)
    return target, inside & (np.linalg.norm(forward + backward, axis=1) <= 1.0)


def _focal_stability(clip: VideoClip, flow_model) -> tuple[float | str, str]:
    if clip.K is None:
        return "the video has no intrinsics", ""
    varies = not np.allclose(clip.K, clip.K[:1], rtol=1e-9, atol=0)
    if varies or clip.K_measured_per_frame:
        return focal_stability(log_focal_of_intrinsics(clip.K)), "per_frame_K"
    if clip.depth is None or clip.cam2world is None:
        return "a shared focal length needs depth and cameras to be re-estimated per frame", ""
    if len(clip.indices) < 3:
        return "fewer than 3 frames", ""
    flow_model = flow_model or _default_flow()
    return focal_stability(reestimated_log_focal(clip, flow_model)), f"flow_reestimate:{_flow_name(flow_model)}"


def _default_flow():
    from dynamicverse.models.flow import DISFlow

    return DISFlow("medium")


def _flow_name(flow_model) -> str:
    """A short name of a flow backend for provenance: ``dis:medium``, or its ``name`` or class."""
    if hasattr(flow_model, "preset"):
        return f"dis:{flow_model.preset}"
    return str(getattr(flow_model, "name", type(flow_model).__name__))


# -- blur ---------------------------------------------------------------------------------


def laplacian_variance(frame: np.ndarray) -> float:
    """Variance of the 3x3 Laplacian of a frame's grey image (grey levels 0-255, squared),
    after shrinking it so its short side is at most ``ANALYSIS_SHORT_SIDE`` pixels.

    Args:
        frame: (H, W, 3) uint8 RGB.
    """
    import cv2

    grey = cv2.cvtColor(_analysis_image(frame), cv2.COLOR_RGB2GRAY).astype(np.float32)
    return float(cv2.Laplacian(grey, cv2.CV_32F, ksize=1).var())


def blur(frames: np.ndarray) -> float:
    """How blurred a video is, from the variance of the Laplacian (Pech-Pacheco et al. 2000).

    ``v`` = median over frames of :func:`laplacian_variance`; normalised on a log scale
    between ``BLUR_VARIANCE_SHARP`` (1000, -> 0) and ``BLUR_VARIANCE_BLURRED`` (10, -> 1):
    ``(log10 SHARP - log10 v) / (log10 SHARP - log10 BLURRED)`` clipped to [0, 1].
    1 = blurred (or textureless), 0 = sharp. Depends on content: flat, textureless frames
    read as blurred.

    Args:
        frames: (N, H, W, 3) uint8 RGB.
    """
    v = float(np.median([laplacian_variance(f) for f in frames]))
    hi, lo = np.log10(BLUR_VARIANCE_SHARP), np.log10(BLUR_VARIANCE_BLURRED)
    return float(np.clip((hi - np.log10(max(v, 1e-6))) / (hi - lo), 0.0, 1.0))


def _blur(clip: VideoClip, flow_model) -> tuple[float | str, str]:
    return blur(clip.frames), f"laplacian_variance:log10[{BLUR_VARIANCE_BLURRED:g},{BLUR_VARIANCE_SHARP:g}]"


# -- camera-motion smoothness -------------------------------------------------------------


def motion_jerkiness(cam2world: np.ndarray) -> float:
    """Camera jerk relative to camera speed, per frame, from (T, 4, 4) OpenCV cam2world (metres).

    Translation: ``r_t = mean |d3 p| / (mean |d1 p| + MOTION_EPS_M)`` with ``d1``, ``d3`` the first
    and third differences of the camera centres ``p`` (T, 3). Rotation: with ``w_k`` (T-1, 3)
    the rotation vectors of ``R_k^T R_{k+1}`` (the per-frame rotation, radians),
    ``r_r = mean |d2 w| / (mean |w| + MOTION_EPS_RAD)``. Returns ``(r_t + r_r) / 2``: about 0 for
    a smooth trajectory (any speed), about 3 for a camera that only shakes (white-noise
    positions have ``|d3| / |d1| = sqrt(20 / 2)``).

    Raises:
        ValueError: fewer than 4 frames (no third difference).
    """
    import torch

    from dynamicverse.geometry.lie import so3_log

    cam2world = np.asarray(cam2world, dtype=np.float64)
    if len(cam2world) < 4:
        raise ValueError(f"motion smoothness needs at least 4 frames, got {len(cam2world)}")
    p = cam2world[:, :3, 3]
    r_t = np.linalg.norm(np.diff(p, n=3, axis=0), axis=1).mean() / (np.linalg.norm(np.diff(p, axis=0), axis=1).mean() + MOTION_EPS_M)
    R = cam2world[:, :3, :3]
    step = np.einsum("tji,tjk->tik", R[:-1], R[1:])
    w = so3_log(torch.from_numpy(step)).numpy()
    r_r = np.linalg.norm(np.diff(w, n=2, axis=0), axis=1).mean() / (np.linalg.norm(w, axis=1).mean() + MOTION_EPS_RAD)
    return float((r_t + r_r) / 2)


def motion_smoothness(cam2world: np.ndarray) -> float:
    """Smoothness of the camera motion: ``1 / (1 + j)`` with ``j`` = :func:`motion_jerkiness`.
    1 = smooth (or still), 0.25 for a camera that only shakes, towards 0 for jerkier motion."""
    return 1.0 / (1.0 + motion_jerkiness(cam2world))


def image_motion_jerkiness(frames: np.ndarray, flow_model=None, *, max_points: int = 2000) -> float:
    """Jerk of the image motion relative to its speed, from (N, H, W, 3) uint8 frames alone (no
    cameras): what :func:`motion_jerkiness` measures, seen through a chain of homographies.

    Each consecutive pair's homography ``H_k`` (frame k -> k + 1) is fitted with RANSAC to the
    forward-backward-consistent flow of a grid of at most ``max_points`` pixels
    (:func:`_flow_matches`, frames shrunk to ``FLOW_SHORT_SIDE``); its motion ``v_k`` is the
    displacement it gives a 3 x 3 grid of image points, in units of the image diagonal (a pair
    with fewer than 8 matches counts as no motion). Returns
    ``mean |d2 v| / (mean |v| + IMAGE_MOTION_EPS)``, the form of :func:`motion_jerkiness`'s
    rotation term: about 0 for a smooth pan, tilt, zoom or dolly (any speed), about 3 for a
    camera that only shakes. A homography is exact for a rotating or zooming camera and for a
    planar scene, and the dominant motion otherwise; moving objects are RANSAC's outliers.

    Raises:
        ValueError: fewer than 4 frames (no second difference of the motion).
    """
    import cv2

    if len(frames) < 4:
        raise ValueError(f"motion smoothness needs at least 4 frames, got {len(frames)}")
    flow_model = flow_model or _default_flow()
    H, W = frames.shape[1:3]
    scale = min(1.0, FLOW_SHORT_SIDE / min(H, W))
    small = [_resize(frame, scale) for frame in frames]
    h, w = small[0].shape[:2]
    step = max(1, int(np.ceil(np.sqrt(h * w / max_points))))
    grid = np.stack(np.mgrid[step // 2 : w : step, step // 2 : h : step].reshape(2, -1), 1).astype(np.float64)
    probes = np.stack(np.meshgrid(np.linspace(0.1, 0.9, 3) * (w - 1), np.linspace(0.1, 0.9, 3) * (h - 1)), -1).reshape(-1, 1, 2)
    motion = np.zeros((len(frames) - 1, probes.shape[0], 2))
    for k in range(len(frames) - 1):
        target, ok = _flow_matches(flow_model, small[k], small[k + 1], grid)
        if ok.sum() >= 8:
            homography, _ = cv2.findHomography(grid[ok], target[ok], cv2.RANSAC, 1.0)
            if homography is not None:
                motion[k] = cv2.perspectiveTransform(probes, homography)[:, 0] - probes[:, 0]
    v = motion.reshape(len(motion), -1) / np.hypot(h, w)
    speed = np.linalg.norm(v, axis=1) / np.sqrt(probes.shape[0])
    jerk = np.linalg.norm(np.diff(v, n=2, axis=0), axis=1) / np.sqrt(probes.shape[0])
    return float(jerk.mean() / (speed.mean() + IMAGE_MOTION_EPS))


def _motion_smoothness(clip: VideoClip, flow_model) -> tuple[float | str, str]:
    """From the cameras when the clip has them, else from the frames (before reconstruction)."""
    if clip.cam2world is not None:
        if len(clip.cam2world) < 4:
            return "fewer than 4 frames", ""
        return motion_smoothness(clip.cam2world), "cam2world_jerk"
    if len(clip.frames) < 4:
        return "fewer than 4 frames", ""
    flow_model = flow_model or _default_flow()
    return 1.0 / (1.0 + image_motion_jerkiness(clip.frames, flow_model)), f"homography_chain_jerk:{_flow_name(flow_model)}"


# -- non-perspective distortion -----------------------------------------------------------


def edge_curves(frame: np.ndarray, *, min_length: float = 0.08, min_pixels: int = 24, max_turn_deg: float = 25.0, step: int = 4) -> list[np.ndarray]:
    """Smooth edge curves of a frame: the pieces of its Canny edge contours between sharp turns.

    The frame is shrunk to a short side of at most ``ANALYSIS_SHORT_SIDE`` pixels; Canny runs
    with thresholds at the 90th and 45th percentiles of its Sobel gradient magnitude; each
    contour is cut where its direction turns by more than ``max_turn_deg`` over ``step``
    pixels (corners, the ends of a one-pixel chain), and pieces shorter than ``min_length``
    times the short side, or than ``min_pixels``, are dropped (a short run of pixels says
    nothing about curvature).

    Returns:
        A list of (n, 2) float64 pixel coordinates ``(u, v)`` in the ORIGINAL frame's pixels.
    """
    import cv2

    image = _analysis_image(frame)
    back = np.array([frame.shape[1] / image.shape[1], frame.shape[0] / image.shape[0]])
    grey = cv2.GaussianBlur(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), (3, 3), 0)
    magnitude = np.hypot(cv2.Sobel(grey, cv2.CV_32F, 1, 0), cv2.Sobel(grey, cv2.CV_32F, 0, 1))
    high = float(np.percentile(magnitude, 90))
    if high <= 0:
        return []
    edges = cv2.Canny(grey, 0.5 * high, high, L2gradient=True)
    contours, _ = cv2.findContours(edges, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    shortest = max(min_length * min(image.shape[:2]), min_pixels)
    curves = []
    for contour in contours:
        points = contour[:, 0, :].astype(np.float64)
        if len(points) < 2 * shortest:  # a one-pixel chain's contour goes there and back
            continue
        for piece in _split_at_turns(points, np.deg2rad(max_turn_deg), step):
            if len(piece) >= shortest:
                curves.append((piece + 0.5) * back - 0.5)
    return curves


def _split_at_turns(points: np.ndarray, max_turn: float, step: int) -> list[np.ndarray]:
    """Pieces of a closed contour (n, 2) between points where it turns by more than ``max_turn``
    radians over ``step`` points."""
    ahead = np.roll(points, -step, axis=0) - points
    angle = np.arctan2(ahead[:, 1], ahead[:, 0])
    turn = np.abs(np.angle(np.exp(1j * (np.roll(angle, -step) - angle))))
    sharp = turn > max_turn
    if not sharp.any():
        return [points]
    start = int(np.flatnonzero(sharp)[0])
    points, sharp = np.roll(points, -start, axis=0), np.roll(sharp, -start)
    ring = np.concatenate([points, points[: 2 * step]])
    cuts = np.flatnonzero(sharp)
    # a smooth window j covers points j .. j + 2 step: keep the centres of the smooth windows
    return [ring[a + 1 + step : b + step] for a, b in zip(cuts, np.r_[cuts[1:], len(points)]) if b - a > 2]


def curve_straightness(curves: Sequence[np.ndarray], size_hw: tuple[int, int], lambdas: np.ndarray = DISTORTION_LAMBDAS) -> np.ndarray:
    """(M, L) straightness residual of each curve after undistorting it with each division-model
    coefficient: the RMS distance of its points from their best-fitting (total least squares)
    line, measured in the original image, divided by the curve's RMS extent along the line.

    Division model: with ``x`` the pixel relative to the image centre divided by the half
    diagonal (so ``r <= 1``), the undistorted point is ``u = m x`` with ``m = 1 / (1 + lambda r^2)``;
    ``lambda < 0`` undoes barrel (fisheye) distortion, ``lambda > 0`` pincushion, 0 keeps the
    pinhole image. A point's distance ``d`` from the line in the undistorted image is taken back
    to the original one by the model's magnification across the line (normal ``n``),
    ``n . (du/dx) n = m - 2 lambda m^2 (x . n)^2``, so a coefficient that merely shrinks a curve
    across its direction does not make it straighter. A straight pixel chain of L pixels
    scores about ``1 / L``, an arc turning by ``phi`` radians about ``phi / 8``.
    """
    H, W = size_hw
    centre = np.array([(W - 1) / 2, (H - 1) / 2])
    radius = 0.5 * np.hypot(W, H)
    out = np.empty((len(curves), len(lambdas)))
    lam = np.asarray(lambdas, dtype=np.float64)[:, None]
    for i, curve in enumerate(curves):
        x = (curve - centre) / radius
        m = 1.0 / (1.0 + lam * np.sum(x * x, axis=1)[None, :])
        u = x[None] * m[..., None]
        u_mean = u.mean(axis=1, keepdims=True)
        centred = u - u_mean
        _, vectors = np.linalg.eigh(np.einsum("lni,lnj->lij", centred, centred))
        normal = vectors[:, :, 0]
        d = np.einsum("lni,li->ln", centred, normal)
        across = m - 2.0 * lam * m**2 * np.einsum("ni,li->ln", x, normal) ** 2
        x_centred = x - x.mean(axis=0)
        extent = np.sqrt(np.linalg.eigvalsh(x_centred.T @ x_centred / len(x))[1])
        out[i] = np.sqrt(np.mean((d / across) ** 2, axis=1)) / max(extent, 1e-12)
    return out


def distortion_coefficient(frames: np.ndarray, *, max_straightness: float = 0.02, min_curves: int = 10, min_gain: float = 0.03) -> float:
    """Plumb-line estimate of a video's lens distortion: the division-model coefficient that
    makes its nearly straight edge curves straightest.

    Straight lines of the world are straight in a pinhole image and bend under lens
    distortion. The edge curves of every frame (:func:`edge_curves`) that some coefficient of
    ``DISTORTION_LAMBDAS`` makes nearly straight (residual of :func:`curve_straightness` below
    ``max_straightness``; curves of round things are never straight and drop out) vote: the
    coefficient minimising the sum of their residuals weighted by squared length (long
    curves show the bending best) wins, if it lowers that
    sum by at least ``min_gain`` (a fraction) from ``lambda = 0``; otherwise the images give no
    evidence of distortion and 0 is returned.

    Args:
        frames: (N, H, W, 3) uint8 RGB frames of one video (one lens).

    Returns:
        lambda (0 for a pinhole camera, about -0.4 for a 120-degree fisheye), or NaN with
        fewer than ``min_curves`` nearly straight curves (nothing to measure).
    """
    H, W = frames.shape[1:3]
    curves = [c for frame in frames for c in edge_curves(frame)]
    if not curves:
        return float("nan")
    residual = curve_straightness(curves, (H, W))
    straight = residual.min(axis=1) < max_straightness
    if straight.sum() < min_curves:
        return float("nan")
    weight = np.array([len(c) for c in curves], dtype=np.float64)[straight] ** 2
    cost = weight @ residual[straight]
    best = int(np.argmin(cost))
    zero = int(np.argmin(np.abs(DISTORTION_LAMBDAS)))
    return float(DISTORTION_LAMBDAS[best]) if cost[best] <= (1 - min_gain) * cost[zero] else 0.0


def distortion(frames: np.ndarray) -> float:
    """Non-perspective distortion of a video: ``1 - exp(-|lambda| / DISTORTION_SCALE)`` with
    ``lambda`` = :func:`distortion_coefficient`. 0 = pinhole (straight lines stay straight),
    0.86 for a 120-degree fisheye (lambda about -0.4), towards 1 for stronger distortion.
    NaN when nothing straight could be measured."""
    lam = distortion_coefficient(frames)
    return float(1.0 - np.exp(-abs(lam) / DISTORTION_SCALE)) if np.isfinite(lam) else float("nan")


def _distortion(clip: VideoClip, flow_model) -> tuple[float | str, str]:
    value = distortion(clip.frames)
    return ("too few straight edges to measure lens distortion", "") if np.isnan(value) else (value, "plumb_line:division_model")


# -- shared helpers -----------------------------------------------------------------------


def _resize(frame: np.ndarray, scale: float) -> np.ndarray:
    """``frame`` scaled by ``scale`` <= 1 (area interpolation), unchanged at 1."""
    import cv2

    if scale >= 1.0:
        return np.ascontiguousarray(frame)
    h, w = frame.shape[:2]
    return cv2.resize(frame, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)


def _analysis_image(frame: np.ndarray) -> np.ndarray:
    """``frame`` with its short side at most ``ANALYSIS_SHORT_SIDE`` pixels."""
    return _resize(frame, min(1.0, ANALYSIS_SHORT_SIDE / min(frame.shape[:2])))


_FEATURES = {
    "proximal_depth": _proximal_depth,
    "focal_stability": _focal_stability,
    "blur": _blur,
    "motion_smoothness": _motion_smoothness,
    "distortion": _distortion,
}
