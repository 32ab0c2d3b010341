"""Parameters of every stage of dynamic bundle adjustment, as dataclasses with defaults.

A pipeline config file (YAML/TOML) maps onto these by field name; every field documents its
unit. Defaults were set on the synthetic accuracy suite (docs/reconstruction.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class MaskingConfig:
    """Stage 1: semantic masks united with epipolar (motion) masks; track labelling.

    See ``dynamicverse.reconstruction.masking`` and docs/reconstruction.md ("Stage 1").
    """

    frame_gap: int = 2
    """Smallest gap, frames: flow from frame t to t + gap (t - gap at the end of the video) gives
    the correspondences for the fundamental matrix. The gap doubles while the median flow
    stays below ``target_flow_px``, up to ``max_frame_gap``."""
    max_frame_gap: int = 8
    """Largest gap tried, frames (``frame_gap`` doubled until reaching it)."""
    target_flow_px: float = 6.0
    """Median flow magnitude at which the gap stops growing, pixels."""
    sample_step: int = 4
    """Flow correspondences are taken every ``sample_step`` pixels for the RANSAC fit."""
    ransac_threshold_px: float = 0.5
    """RANSAC inlier threshold, pixels (F: distance to the epipolar line; H: transfer error)."""
    max_homography_ratio: float = 0.8
    """F is degenerate (no parallax: static or rotating camera) when a homography has at least
    this many inliers relative to F, both at ``ransac_threshold_px``; ratio, 0..1+."""
    min_parallax_px: float = 0.4
    """F is also degenerate when the 75th percentile of the homography transfer error over the
    F inliers (the parallax the homography cannot explain) is below this, pixels."""
    sampson_threshold_px: float = 1.0
    """Pixels whose Sampson distance exceeds this are motion-dynamic, pixels."""
    sampson_low_threshold_px: float | None = 0.5
    """Hysteresis: regions above this Sampson distance that touch a pixel above
    ``sampson_threshold_px`` are dynamic too, pixels (None: plain threshold)."""
    homography_threshold_px: float = 1.5
    """Fallback for degenerate F: pixels whose flow misses the homography by more than this
    are motion-dynamic, pixels."""
    homography_low_threshold_px: float | None = None
    """Hysteresis low threshold of the fallback, pixels (None: plain threshold)."""
    open_px: int = 1
    """Radius of the square structuring element of the morphological opening, pixels (0: none)."""
    min_region_px: int = 64
    """Connected dynamic regions smaller than this are dropped (noise), pixels."""
    use_semantic: bool = True
    """Unite the semantic masks (when given) into the dynamic mask."""
    use_epipolar: bool = True
    """Unite the epipolar motion masks into the dynamic mask."""
    boundary_px: int = 3
    """Tracks within this many pixels of a mask boundary in any visible frame are discarded."""
    dynamic_fraction: float = 0.5
    """A track is dynamic if inside the mask in at least this fraction of its visible frames."""


@dataclass
class CameraInitConfig:
    """Stage 2: poses and shared focal lengths from tracks lifted with the depth prior."""

    window: int = 5
    """Residuals over all ordered frame pairs within a sliding window of this many frames."""
    smoothness_weight: float = 1.0
    """Weight of the camera smoothness prior (relative to one pixel of reprojection error)."""
    optimize_focal: bool = True
    """Estimate fx and fy (shared by all frames); principal point stays at the prior."""
    loss: str = "huber"
    """Robust loss of scipy.optimize.least_squares: "linear", "huber", "soft_l1", "cauchy"."""
    loss_scale_px: float = 2.0
    """Residual scale at which the robust loss bends, pixels."""
    max_iterations: int = 60
    """Most solver iterations."""


@dataclass
class StaticBAConfig:
    """Stage 3: poses, static points and focal lengths jointly."""

    smoothness_weight: float = 1.0
    """Weight of the adaptive camera smoothness prior of appendix A.2."""
    optimize_focal: bool = True
    """Refine the shared fx and fy."""
    loss: str = "huber"
    """Robust loss (as in :class:`CameraInitConfig`)."""
    loss_scale_px: float = 1.5
    """Residual scale of the robust loss, pixels."""
    outlier_threshold_px: float = 3.0
    """Points whose mean reprojection error exceeds this after the solve are removed, pixels."""
    min_track_length: int = 5
    """Tracks seen in fewer frames are left out of the solve and triangulated afterwards."""
    max_iterations: int = 60
    """Most solver iterations."""


@dataclass
class NonRigidConfig:
    """Stage 4: per-frame dynamic points with ARAP and temporal smoothness, cameras frozen."""

    knn: int = 6
    """Neighbours per control point for the as-rigid-as-possible term."""
    arap_weight: float = 10.0
    """Weight of the ARAP term (per metre of distance change)."""
    smooth_weight: float = 2.0
    """Weight of the temporal smoothness term (per metre of displacement)."""
    depth_prior_weight: float = 0.5
    """Weight of a log-depth anchor to the depth prior, keeping the ill-posed depth near it."""
    energy_quantile: float = 0.95
    """Control points above this quantile of energy (and above ``energy_floor``) are filtered."""
    energy_floor: float = 1.0
    """Energies below this are never filtered."""
    max_iterations: int = 40
    """Most solver iterations."""


@dataclass
class FlowRefineConfig:
    """Stage 5: static depth refined to agree with optical flow in sliding windows, cameras frozen."""

    window: int = 5
    """Window length in frames; each frame is compared with the others of its window."""
    grid: tuple[int, int] = (12, 20)
    """Rows and columns of the per-frame log-depth correction grid (bilinear between nodes)."""
    sample_step: int = 8
    """Pixels sampled every ``sample_step`` pixels in confidently static regions."""
    loss: str = "huber"
    """Robust loss on the flow residual (L1-like above the scale)."""
    loss_scale_px: float = 1.0
    """Residual scale of the robust loss, pixels."""
    regularization: float = 1.0
    """Weight of the smoothness of the correction grid (per unit of log depth)."""
    max_iterations: int = 30
    """Most solver iterations."""


@dataclass
class ReconstructionConfig:
    """All stages. ``stages`` lists which run, in order; a stage left out keeps its input."""

    masking: MaskingConfig = field(default_factory=MaskingConfig)
    camera_init: CameraInitConfig = field(default_factory=CameraInitConfig)
    static_ba: StaticBAConfig = field(default_factory=StaticBAConfig)
    nonrigid: NonRigidConfig = field(default_factory=NonRigidConfig)
    flow_refine: FlowRefineConfig = field(default_factory=FlowRefineConfig)
    stages: tuple[str, ...] = ("masking", "camera_init", "static_ba", "nonrigid", "flow_refine")
    """Stages to run, in order."""
    seed: int = 0
    """Seed of every random choice (RANSAC, subsampling), for deterministic results."""
    keep_history: bool = False
    """Keep a snapshot of cameras, depth and masks after each stage (memory: one depth video per stage)."""
