"""The tracker's configuration: every choice of the method is a named, documented option."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator


class FilterConfig(BaseModel):
    """Motion filter options (constant-acceleration model, 11-D state)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str = Field(
        "kf",
        description="Motion filter by registry name: 'kf', 'ukf' or 'dukf' (all within noise of each other on "
        "KITTI; the KF is the fastest, see docs/tracker.md).",
    )
    q_jerk_mps3: float = Field(
        15.0, gt=0, description="Spectral density of the white jerk driving x/y acceleration, (m/s^3)^2 * s."
    )
    q_z_m: float = Field(0.05, gt=0, description="Random-walk std of z per sqrt(second), metres.")
    q_yaw_rad: float = Field(0.5, gt=0, description="Random-walk std of the heading per sqrt(second), radians.")
    q_size_m: float = Field(0.02, gt=0, description="Random-walk std of w, l, h per sqrt(second), metres.")
    accel_tau_s: float = Field(
        2.0,
        gt=0,
        description="Time constant (s) of the acceleration's decay towards zero (a *= exp(-dt/tau)); "
        "large values give pure constant acceleration.",
    )
    r_pos_m: float = Field(0.15, gt=0, description="Initial measurement noise std of x, y, z, metres.")
    r_yaw_rad: float = Field(0.6, gt=0, description="Initial measurement noise std of the heading, radians.")
    r_size_m: float = Field(0.1, gt=0, description="Initial measurement noise std of w, l, h, metres.")
    p0_vel_mps: float = Field(3.0, gt=0, description="Initial velocity std of a new track, m/s.")
    init_velocity: Literal["zero", "scene_median"] = Field(
        "scene_median",
        description="Velocity of a new track: zero, or the median velocity of the established tracks "
        "(a moving sensor makes every static object appear to move alike).",
    )
    init_velocity_min_hits: int = Field(
        3, ge=1, description="Tracks with at least this many hits count as established for scene_median."
    )
    p0_acc_mps2: float = Field(2.0, gt=0, description="Initial acceleration std of a new track, m/s^2.")
    max_substep_s: float = Field(
        0.1, gt=0, description="Longest single prediction step, seconds; longer dt is split into sub-steps."
    )
    max_substeps: int = Field(20, ge=1, description="Cap on the sub-steps of one prediction (bounds the cost).")
    ukf_alpha: float = Field(1.0, gt=0, le=1, description="UKF sigma-point spread alpha (scaled UT), (0, 1].")
    ukf_beta: float = Field(0.0, ge=0, description="UKF prior-knowledge beta (2 is optimal for Gaussians).")
    ukf_kappa: float = Field(0.0, description="UKF kappa (lambda = alpha^2 (n + kappa) - n; n + lambda must stay > 0).")
    dukf_forgetting: float = Field(
        0.1,
        gt=0,
        lt=1,
        description="D-UKF forgetting factor alpha of the adaptive measurement noise, (0, 1).",
    )
    dukf_r_floor: float = Field(
        0.5,
        gt=0,
        description="D-UKF eigenvalue floor of the adaptive R relative to R_init (eigenvalues of "
        "R_init^-1/2 R R_init^-1/2), > 0.",
    )
    dukf_r_ceiling: float = Field(
        25.0,
        gt=1,
        description="D-UKF eigenvalue ceiling of the adaptive R relative to R_init (same whitening), > 1.",
    )
    dukf_min_confidence: float = Field(
        0.1,
        gt=0,
        le=1,
        description="Floor of the detection confidence used to scale R (R / confidence), (0, 1].",
    )


AffinityName = Literal["giou", "mciou_printed", "mciou_ciou", "iou", "centre_distance"]


class AssociationConfig(BaseModel):
    """Two-stage association options."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    metric: AffinityName = Field(
        "mciou_ciou",
        description="Stage-1 geometric affinity: 'giou' (3D GIoU), 'mciou_printed' (MCIoU as printed: GIoU + "
        "alpha with unsquared v), 'mciou_ciou' (CIoU-consistent: GIoU - alpha' v^2), 'iou' (3D IoU) or "
        "'centre_distance' (1 - d / 2 m).",
    )
    omega_affinity: float = Field(
        0.8,
        gt=0,
        lt=1,
        description="Weight of the geometric affinity against feature similarity FS when features exist; "
        "without features the geometric affinity is used alone.",
    )
    stage1_min_affinity: float = Field(
        -0.9, ge=-2, le=1, description="Lowest stage-1 affinity accepted as a match (GIoU scale, -1..1)."
    )
    stage1_min_affinity_relax_per_s: float = Field(
        0.0,
        ge=0,
        description="The stage-1 threshold falls by this much per second a track has gone without an update beyond "
        "0.1 s (a coasting track, or all tracks after a restart, is predicted less precisely).",
    )
    gate_m: float = Field(
        2.0,
        gt=0,
        description="Stage-1 gate: largest BEV centre distance between prediction and detection, m.",
    )
    gate_sigma: float = Field(
        3.0,
        ge=0,
        description="Stage-1 gate in standard deviations of the predicted BEV position (largest axis of the "
        "position covariance plus R); the gate is the larger of this and gate_m (0 disables).",
    )
    gate_growth_mps: float = Field(
        1.5, ge=0, description="Stage-1 gate growth per second since the track's last update, m/s."
    )
    assignment: Literal["max_weight", "max_cardinality"] = Field(
        "max_weight",
        description="Hungarian objective: 'max_weight' (a match gains affinity - threshold, unmatched costs "
        "nothing) or 'max_cardinality' (as many matches as possible first; causes ID chains in crowds).",
    )
    priority_min_hits: int = Field(
        1,
        ge=1,
        description="Stage 1 in two rounds: tracks with at least this many hits are assigned first, younger "
        "tracks get the remaining detections (1 = one joint assignment).",
    )
    stage2_enabled: bool = Field(True, description="Run stage 2 (re-identification against the memory).")
    stage2_geometric_fallback: bool = Field(
        False,
        description="Without appearance features, run stage 2 on distance alone (nearest memory track inside "
        "the time-growing memory gate). Off by default: on KITTI it re-attaches wrong IDs (see docs/tracker.md).",
    )
    stage2_min_similarity: float = Field(
        1.8,
        ge=0.3,
        le=2.8,
        description="Lowest feature similarity FS = exp(cos) accepted in stage 2 ([1/e, e]).",
    )
    memory_gate_m: float = Field(
        1.5,
        gt=0,
        description="Stage-2 gate: BEV distance between a memory track's prediction and a detection, m.",
    )
    memory_gate_growth_mps: float = Field(
        0.5, ge=0, description="Stage-2 gate growth per second since the memory track's last update, m/s."
    )
    memory_predict_max_s: float = Field(
        1.0, ge=0, description="Memory tracks are moved by their velocity for at most this long, s."
    )
    feature_momentum: float = Field(
        0.9, ge=0, lt=1, description="EMA momentum of a track's appearance feature (0 = last detection only)."
    )


class LifeCycleConfig(BaseModel):
    """Track life-cycle options (scores are probabilities in [0, 1])."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    omega_lpf: float = Field(
        0.5, gt=0, lt=1, description="LPF weight of the track score: score = w T_score + (1 - w) D_score."
    )
    f1_threshold: float = Field(
        0.35, ge=0, le=1, description="Smoothed score at or above which a track is active (else candidate)."
    )
    birth_min_score: float = Field(
        0.5,
        ge=0,
        le=1,
        description="Unmatched detections below this score start no track at all (they can still update a track "
        "and re-attach one from memory).",
    )
    death_threshold: float = Field(
        0.2, ge=0, le=1, description="A track whose score falls below this leaves the live pool."
    )
    death_on_match: Literal["off", "candidates", "all"] = Field(
        "off",
        description="Matched tracks whose smoothed score is below death_threshold also leave the live pool: "
        "'candidates' (tracks never active: they live on clutter such as a wall or a screen), 'all' (also "
        "tracks that were active, which go to memory), 'off' (only unmatched tracks die).",
    )
    decay_per_frame: float = Field(
        0.1, ge=0, description="Score decay of an unmatched track per 0.1 s, independent of distance."
    )
    cdd_weight: float = Field(
        0.1, ge=0, description="Weight of the distance decay CDD = |p_track - p_ego| / max_range_m per 0.1 s."
    )
    max_range_m: float = Field(80.0, gt=0, description="MAX_RANGE of the distance decay, metres.")
    max_coast_s: float = Field(
        0.45,
        gt=0,
        description="An unmatched track leaves the live pool after this long without an update, s.",
    )
    active_coast_s: float = Field(
        0.45,
        ge=0,
        description="An unmatched track stays 'active' (published) for this long after its update, s.",
    )
    score_hits_scale: float = Field(
        1.0,
        ge=0,
        description="Published score = smoothed score * (1 - exp(-hits / score_hits_scale)): short tracks are "
        "less certain than long ones (0 disables).",
    )
    coast_score: Literal["decayed", "last_update", "blend"] = Field(
        "blend",
        description="Score published for a coasting track: its decayed life-cycle score, the score of its "
        "last update (the decay then only governs the life cycle), or 'blend': coast_score_blend * last update + "
        "(1 - coast_score_blend) * decayed (the published score falls more slowly than the life-cycle score).",
    )
    coast_score_blend: float = Field(
        0.5,
        ge=0,
        le=1,
        description="Weight of the last update's score in the 'blend' coasting score, 0..1 (0 = decayed, "
        "1 = last_update).",
    )
    coast_overlap_iou: float = Field(
        1.0,
        ge=0,
        le=1,
        description="A coasting track whose box overlaps a track updated in this step by more than this BEV IoU "
        "is not published as active (it duplicates a visible person); 1 disables.",
    )
    min_hits_active: int = Field(1, ge=1, description="Matched detections needed before a track can be active.")
    memory_enabled: bool = Field(True, description="Park tracks leaving the live pool in memory for stage 2.")
    memory_max_s: float = Field(3.0, ge=0, description="Longest time a track stays in memory, seconds.")
    memory_max_tracks: int = Field(256, ge=0, description="Most tracks held in memory (oldest dropped first).")
    memory_min_hits: int = Field(3, ge=1, description="Only tracks with at least this many hits are memorised.")
    max_live_tracks: int = Field(2048, ge=1, description="Cap of the live pool (lowest scores dropped first).")


class TrackerConfig(BaseModel):
    """Configuration of :class:`services.tracker.core.Tracker`."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    filter: FilterConfig = Field(default_factory=FilterConfig, description="Motion filter options.")
    association: AssociationConfig = Field(default_factory=AssociationConfig, description="Association options.")
    life: LifeCycleConfig = Field(default_factory=LifeCycleConfig, description="Life-cycle options.")
    nms_iou_threshold: float | None = Field(
        None, ge=0, le=1, description="BEV NMS of incoming detections at this IoU (None: no NMS), 0..1."
    )
    publish_box: Literal["filtered", "detection", "detection_position"] = Field(
        "detection",
        description="Box published for a track updated in this step: the filter posterior ('filtered'), the "
        "matched detection's box ('detection'), or the detection's x, y with the filtered z, size and heading "
        "('detection_position'); tracks not updated always publish the prediction.",
    )
    ego_xy_m: tuple[float, float] = Field(
        (0.0, 0.0), description="Default ego / sensor position for CDD when a step passes none, metres."
    )

    @model_validator(mode="after")
    def _check(self) -> TrackerConfig:
        if self.life.death_threshold > self.life.f1_threshold:
            raise ValueError("life.death_threshold must not exceed life.f1_threshold")
        return self
