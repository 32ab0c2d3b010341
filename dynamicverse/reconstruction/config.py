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
    """Residuals over all ordered frame pairs within a sliding window of this many frames (at
    most ``camera_init.MAX_PAIR_RESIDUALS`` of them, a seeded random subsample beyond)."""
    smoothness_weight: float = 1.0
    """Weight of the camera smoothness prior (relative to one pixel of reprojection error)."""
    optimize_focal: bool = True
    """Estimate fx and fy (shared by all frames); principal point stays at the prior."""
    focal_prior_sigma: float = 0.2
    """Standard deviation of the prior on log focal length around the input guess (0 = none):
    focal is unobservable for a purely translating camera, and this keeps it at the prior there."""
    focal_observability_std: float = 0.05
    """If the data alone leave log focal more uncertain than this (marginal standard deviation),
    the focal length is declared unobservable: the input guess is kept and poses re-solved."""
    focal_min_rotation_deg: float = 2.0
    """Focal length is also declared unobservable when the camera turns less than this over the
    video (largest rotation between any frame and the first): only rotation makes focal length
    visible in the flow, and below this the estimate follows the prior's errors instead."""
    loss: str = "huber"
    """Robust loss of the reprojection residuals, applied by the solver's iteratively reweighted
    least squares (:func:`dynamicverse.reconstruction.solver.robust_weight`): "linear",
    "huber", "soft_l1" or "cauchy"."""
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
    focal_prior_sigma: float = 0.2
    """Standard deviation of the prior on log focal length around the stage's input (0 = none)."""
    loss: str = "huber"
    """Robust loss (as in :class:`CameraInitConfig`)."""
    loss_scale_px: float = 1.5
    """Residual scale of the robust loss, pixels."""
    outlier_threshold_px: float = 3.0
    """Observations reprojecting worse than this after the first solve are removed, and tracks
    left with fewer than two observations, pixels."""
    focal_observability_std: float = 0.05
    """Without an informative depth prior (the ``constant`` backend), if the views leave log focal
    more uncertain than this after the solve (data-only marginal standard deviation), the focal
    length is settled as in camera initialisation and the solve repeated with it fixed."""
    depth_prior_sigma: float = 0.1
    """Standard deviation of each static point's depth around the depth prior, log depth (an
    addition to the paper, 0 = none): without it a rotating camera leaves points free along
    their rays and the focal length drifts with them (docs/reconstruction.md, "Stage 3")."""
    max_points: int = 1500
    """Most static tracks in the joint solve (the longest, thinned evenly); the others are
    triangulated afterwards with the cameras fixed (0 = all)."""
    min_track_length: int = 5
    """Tracks seen in fewer frames are left out of the solve and triangulated afterwards."""
    max_iterations: int = 60
    """Most solver iterations."""


@dataclass
class NonRigidConfig:
    """Stage 4: per-frame dynamic points with ARAP and temporal smoothness, cameras frozen.

    Residual weights are relative to one pixel of reprojection error. See
    ``dynamicverse.reconstruction.nonrigid_ba`` and docs/reconstruction.md ("Stage 4").
    """

    max_static_depth_error: float = 0.02
    """Static points correct the prior's scale only if their triangulation determines depth
    better than this relative error (reprojection error / (focal x parallax angle)); points seen
    by a rotating or near-static camera do not, and the prior is kept there."""
    max_control_points: int = 128
    """Most dynamic tracks used as control points (the longest, thinned evenly; 0 = all): the
    ARAP coupling makes the solve grow fast with their number. Dense depth interpolates between them."""
    knn: int = 6
    """Neighbours per control point for the as-rigid-as-possible term (kNN in 3D at a
    reference frame, see :func:`dynamicverse.reconstruction.nonrigid_ba.arap_edges`)."""
    arap_max_distance_factor: float = 3.0
    """Neighbour pairs farther apart than this times the median neighbour distance are dropped
    (keeps ARAP from tying separate objects together); ratio."""
    arap_weight: float = 20.0
    """Weight of the ARAP term, per unit of RELATIVE change of a neighbour distance between
    consecutive frames (change / mean distance; scale-invariant, see nonrigid_ba)."""
    smooth_weight: float = 20.0
    """Weight of the temporal smoothness term, per unit of displacement between consecutive
    frames RELATIVE to the point's camera depth (metres per metre)."""
    depth_prior_weight: float = 10.0
    """Weight of the log-depth anchor ``log z_cam - log d_prior`` (an addition to the paper:
    depth along each viewing ray is otherwise unconstrained), per unit of log depth."""
    anchor_static_scale: bool = True
    """Correct the depth prior of each frame by the median scale ``z / d_prior`` of the static
    points seen in it before lifting and anchoring (1 where a frame sees none)."""
    loss: str = "huber"
    """Robust loss of the reprojection term (as in :class:`CameraInitConfig`)."""
    loss_scale_px: float = 1.5
    """Residual scale of the robust loss, pixels."""
    prior_loss: str = "huber"
    """Robust loss of the ARAP, smoothness and anchor terms (tracks crossing occlusion edges
    give a few huge prior residuals that a quadratic loss would spread over their neighbours)."""
    arap_loss_scale: float = 0.1
    """Scale of the ARAP robust loss, relative distance change (before the weight)."""
    smooth_loss_scale: float = 0.05
    """Scale of the smoothness robust loss, displacement / depth (before the weight)."""
    anchor_loss_scale_log: float = 0.1
    """Scale of the anchor robust loss, log depth."""
    depth_median_window: int = 5
    """Observations whose prior log depth differs from the running median over this many
    visible frames of the track by more than ``depth_jump_log`` get the median instead (for
    the start and the anchor): the prior at an occlusion edge belongs to the other surface."""
    depth_jump_log: float = 0.15
    """See ``depth_median_window``; log depth."""
    energy_quantile: float = 0.95
    """Control points above this quantile of energy (and above ``energy_floor``) are filtered."""
    energy_floor: float = 1.0
    """Energies below this are never filtered (pixels + weighted prior residuals)."""
    max_iterations: int = 20
    """Most solver iterations (each a truncated conjugate-gradient step, see the solver)."""
    static_field: bool = True
    """Dense static depth: the prior times per-frame smooth log-scale fields fitted to the static
    points (``nonrigid_ba.static_field``, every point weighted by its triangulation depth error
    against ``max_static_depth_error``); False: the normalised-convolution scale map of the
    points that pass ``max_static_depth_error``."""
    field_spacing_factor: float = 2.0
    """Node spacing of the static field's grid, times the mean spacing of the static samples in a frame."""
    field_smoothness: tuple[float, ...] = (0.1, 0.3, 1.0, 3.0, 30.0)
    """Candidate weights of the difference of adjacent nodes of a frame's field (per unit of log
    scale; each sample has weight 1); the one that predicts held-out static points best is used
    (two-fold cross-validation), or none (the prior's field kept) when none predicts better."""
    field_point_offsets: bool = True
    """Fit the static field with a free log-scale offset per static point: only how a point's
    samples differ between the frames that see it corrects the prior, not their level, which
    carries the point's own error (a focal-length error compresses or stretches the depth of the
    whole reconstruction; docs/reconstruction.md, "Structured depth priors")."""
    field_temporal: float = 0.05
    """Weight of the difference of a node between consecutive frames (per unit of log scale)."""
    field_loss_scale: float = 0.1
    """Huber scale of the field's fit to the samples, log scale."""
    interp_sigma_factor: float = 1.5
    """Dense depth: the Gaussian of the normalised-convolution interpolation of the scale map
    has sigma = this times the mean spacing of the control points, ``sqrt(area / count)``."""
    interp_min_sigma_px: float = 4.0
    """Dense depth: smallest interpolation sigma, pixels."""


@dataclass
class FlowRefineConfig:
    """Stage 5: static depth refined to agree with optical flow in sliding windows, cameras frozen.

    See ``dynamicverse.reconstruction.flow_refine`` and docs/reconstruction.md ("Stage 5").
    """

    window: int = 5
    """Window length in frames, centred on each frame t: t is compared with every t' with
    ``0 < |t' - t| <= window // 2``."""
    grid: tuple[int, int] = (12, 20)
    """Rows and columns of the per-frame log-depth correction grid (bilinear between nodes)."""
    sample_step: int = 8
    """Pixels sampled every ``sample_step`` pixels in confidently static regions."""
    max_samples_per_frame: int = 3000
    """The step grows (for large frames) until a frame has at most this many samples."""
    loss: str = "huber"
    """Robust loss on the flow residual (L1-like above the scale)."""
    loss_scale_px: float = 1.0
    """Residual scale of the robust loss, pixels."""
    fb_threshold_px: float = 1.0
    """Confidence: forward-backward flow inconsistency above this rejects a sample, pixels."""
    min_parallax_px: float = 1.0
    """Confidence: samples whose induced flow changes by less than this per unit of log depth
    (0.01 px for a 1 % depth change) carry no depth information and are left out, pixels."""
    agree_threshold_px: float = 3.0
    """Confidence: induced-minus-estimated flow above ``max(agree_threshold_px,
    agree_factor * median of the pair)`` rejects a sample, pixels."""
    agree_factor: float = 3.0
    """See ``agree_threshold_px``; ratio to the median flow disagreement of the frame pair."""
    regularization: float = 30.0
    """Weight of the smoothness of the correction grid (per unit of log depth between nodes).
    30 rather than 10: at 96 x 160 the weaker smoothing fitted flow noise (AbsRel 15 % worse than
    the stage's input on one suite case); at 436 x 1024 it costs a third of the gain (9 % -> 6 %)."""
    prior_weight: float = 0.01
    """Weight pulling each grid node to 0 (keeps nodes without data, or frames without
    parallax, at the input depth), per unit of log depth."""
    rounds: int = 2
    """Solve, recompute the confident samples with the refined depth, solve again (rounds)."""
    max_frame_correction: float = 0.1
    """A frame whose correction exceeds this in median absolute log depth keeps its input depth
    (flow noise or camera errors, not refinement); log units."""
    max_point_disagreement_growth: float | None = 1.0
    """A frame whose refined depth is more than this many times farther from the static points of
    static BA than its input depth (``flow_refine.point_disagreement``: mean absolute log
    difference at the points' pixels, less each point's mean over the frames that see it) keeps
    its input depth: flow noise and camera errors are not refinement (None: no check). Stage 4's
    static field is fitted to those same points, so this leans toward refusing
    (docs/reconstruction.md, "Stage 5": 1.2 let the harmful corrections of weak structured priors
    through)."""
    max_iterations: int = 30
    """Most solver iterations per round."""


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
