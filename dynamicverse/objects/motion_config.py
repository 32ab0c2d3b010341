"""Settings of the offline motion grouping (:mod:`dynamicverse.objects.motion`), a light module:
the objects stage's configuration reads them without loading OpenCV."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class MotionConfig:
    """Offline motion grouping (``objects.motion``; :mod:`dynamicverse.objects.motion`).

    The flow is resized so that its longer side is ``work_side`` pixels, and every length
    here is in pixels of that size (the same share of the image at any resolution: 1.7 px at
    480 are 3 px of an 854 x 480 video)."""

    high_px: float = 1.7
    """Seed threshold on the residual motion (flow the rigid background does not explain),
    at least this, pixels per frame."""
    low_px: float = 0.85
    """Region threshold on the residual motion (hysteresis), at least this, pixels per frame."""
    high_frac: float = 0.5
    """Seed threshold, at least this fraction of the frame's 99.5th percentile residual."""
    low_frac: float = 0.25
    """Region threshold, at least this fraction of the frame's 99.5th percentile residual."""
    coherence: float = 0.5
    """A pixel belongs to a part when its residual vectors lie within this fraction of the
    length of the motion its seeds predict there (``local_px``); parts of one frame and
    linked parts agree likewise on their median residual vectors."""
    local_px: float | None = 10.0
    """Scale of the Gaussian spreading the seeds' residual over their region (what motion a
    pixel should have, from the seeds near it: non-rigid movers), pixels; None: the seeds'
    median residual for the whole region."""
    min_part_px: int = 64
    """Parts (and their seeds) smaller than this are ignored, pixels."""
    merge_px: int = 7
    """Parts of one frame closer than this that move alike are one part, pixels."""
    link_px: int = 14
    """A part links to the parts of the previous frames within this distance of it once
    carried back by the flow, pixels."""
    min_overlap: float = 0.3
    """Link threshold: fraction of the smaller of the two parts (after ``link_px``)."""
    max_missing: int = 8
    """Frames an object may go unseen (missed, or hidden by a failure of the background fit)
    and still be linked again."""
    link_coherence: float | None = 1.0
    """Parts of consecutive frames link only when their residual vectors agree within this
    fraction (None: overlap alone decides)."""
    target_px: float = 4.0
    """The residual of a frame is measured over a gap of 1, 2, 4, ... frames, widened while
    its 99.5th percentile is under this, pixels (slow movers)."""
    max_gap: int = 4
    """Widest gap for ``target_px``, frames."""
    persistence_frac: float = 0.5
    """Confidence: an object seen in this fraction of the frames or more is fully persistent."""
    min_area_frac: float = 0.005
    """Confidence: an object whose median area is this fraction of the image or more is
    fully sized."""
    min_confidence: float = 0.5
    """Objects with a lower confidence (persistence x area x motion) are not written."""
    work_side: int | None = 480
    """Longer side of the resized flow the grouping works on, pixels (None: the video's own)."""
    epipolar: bool = False
    """Let the two-view epipolar geometry explain motion too (a fundamental matrix fitted to the
    flow, where it has parallax): near static structure seen from a translating camera stops
    counting as moving, but on the DAVIS sample a spurious fit explains the movers away
    (blackswan best IoU 0.43 -> 0.0, kite-surf 0.21 -> 0.03), so it is off by default."""
    refine: bool = True
    """Refine each object's mask from the frames' colour (:mod:`dynamicverse.objects.refine`):
    a colour model of the object against a ring around it over the whole video, the motion
    evidence, an edge-aware guided filter (needs the frames: ``motion_objects(frames=...)``)."""
    refine_ring_px: int = 15
    """Refinement: width of the ring of background around each object's mask, pixels."""
    refine_colour_weight: float = 0.7
    """Refinement: weight of the colour posterior against the motion evidence, in [0, 1]."""
    refine_radius_px: int = 8
    """Refinement: radius of the guided filter's windows, pixels (0: no filter)."""
    refine_iterations: int = 2
    """Refinement: rounds, the colour model learnt again from the previous round's masks."""
    refine_motion_frac: float = 1.0
    """Refinement: the motion evidence is full where the residual reaches this fraction of the
    object's median residual in the frame."""
    refine_consistency_px: float = 1.0
    """Refinement: the object's pixels count in its colour model with the weight
    ``exp(-(e / this)^2)``, ``e`` the flow's forward-backward error, pixels."""
    refine_max_cut: float = 0.75
    """Refinement: each object's scores are cut at their most stable threshold in
    ``[0.5, this]`` (:func:`dynamicverse.objects.refine.stable_cut`); 0.5: always at 0.5."""

    def __post_init__(self) -> None:
        for name in ("high_px", "low_px", "high_frac", "low_frac", "coherence", "persistence_frac", "min_area_frac", "refine_motion_frac", "refine_consistency_px"):
            if not float(getattr(self, name)) > 0:
                raise ValueError(f"motion.{name} must be > 0, got {getattr(self, name)}")
        if not 0 < self.min_overlap <= 1:
            raise ValueError(f"motion.min_overlap must be in (0, 1], got {self.min_overlap}")
        if not 0 <= self.min_confidence <= 1:
            raise ValueError(f"motion.min_confidence must be in [0, 1], got {self.min_confidence}")
        if not 0 <= self.refine_colour_weight <= 1:
            raise ValueError(f"motion.refine_colour_weight must be in [0, 1], got {self.refine_colour_weight}")
        if not 0.5 <= self.refine_max_cut < 1:
            raise ValueError(f"motion.refine_max_cut must be in [0.5, 1), got {self.refine_max_cut}")
        for name in ("min_part_px", "merge_px", "link_px", "max_missing", "max_gap", "refine_ring_px", "refine_radius_px", "refine_iterations"):
            least = 1 if name in ("min_part_px", "max_gap", "refine_ring_px", "refine_iterations") else 0
            if int(getattr(self, name)) < least:
                raise ValueError(f"motion.{name} must be >= {least}, got {getattr(self, name)}")
        for name in ("local_px", "link_coherence"):
            if getattr(self, name) is not None and not float(getattr(self, name)) > 0:
                raise ValueError(f"motion.{name} must be > 0 or None, got {getattr(self, name)}")
        if self.work_side is not None and int(self.work_side) < 16:
            raise ValueError(f"motion.work_side must be >= 16 or None, got {self.work_side}")
