"""The segment stage's hyperparameters in one typed config, saved in report.json."""
from __future__ import annotations

from dataclasses import asdict, dataclass

from ..configs import config_from_json
from ..errors import UserError


@dataclass
class SegmentConfig:
    """Everything that shapes a segment run (paper §4.1.2, §4.2 first paragraph)."""

    feature_dim: int = 32
    """Length of each Gaussian's affinity feature ξ_g (paper: 32)."""
    feature_iterations: int = 300
    """Optimisation steps of the affinity features and the class head (one training view each)."""
    feature_lr: float = 0.05
    """Adam learning rate of the per-Gaussian features."""
    head_lr: float = 0.01
    """Adam learning rate of the linear class head ζ."""
    smooth_k: int = 8
    """Neighbours (self included) averaged by the local feature smoothing after training; 1 turns it off."""
    tau: float = 0.5
    """Cosine similarity a Gaussian's feature needs with the clicked α-blended feature to join the object.
    Trained object features spread over cos 0.6-0.95 to the click, the rest sit below -0.6 (duck scene)."""
    outlier_k: int = 16
    """Neighbours of the statistical outlier removal on the selected centres."""
    outlier_std_ratio: float = 4.0
    """A selected Gaussian whose mean neighbour distance exceeds mean + ratio·std of all of them is dropped.
    On the duck scene 2.0 dropped only true object Gaussians (surface edges have long-tailed spacing)."""
    mask_threshold: float = 0.5
    """Accumulated object opacity above which a pixel belongs to the projected mask M_O^proj."""
    footprint_scale: float = 1.5
    """The support plane is fitted to scene Gaussians within this times the object's radius of its centre."""
    max_contact_gap: float = 0.15
    """The object must touch its support: its closest Gaussian may lie at most this fraction of its size off the plane."""
    ransac_distance: float = 0.01
    """RANSAC inlier distance, as a fraction of the scene's camera extent."""
    ransac_iterations: int = 1000
    """RANSAC trials of Open3D's segment_plane."""
    min_plane_opacity: float = 0.1
    """Scene Gaussians fainter than this take no part in the plane fit."""
    grabcut_rounds: int = 2
    """Lift → render → GrabCut rounds of the click source (the issue asks for two)."""
    grabcut_iterations: int = 5
    """cv2.grabCut iterations per view."""
    lift_depth_tolerance: float = 0.03
    """A Gaussian counts as seen in a view when its camera depth is within this fraction behind the rendered depth."""
    click_radius: int = 2
    """Pixels around a click marked as certain foreground (or background for negative clicks)."""
    test_every: int = 8
    """Views with index % test_every == 0 are held out from feature training (as in prepare)."""
    seed: int = 0
    """Seeds the feature initialisation, view order and RANSAC."""

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict) -> "SegmentConfig":
        return config_from_json(cls, data, "segment config")

    def validate(self) -> None:
        if not -1.0 <= self.tau <= 1.0:
            raise UserError(f"segment config: tau must be in [-1, 1], got {self.tau}")
        for name in ("feature_dim", "smooth_k", "outlier_k", "ransac_iterations"):
            if getattr(self, name) < 1:
                raise UserError(f"segment config: {name} must be at least 1, got {getattr(self, name)}")
        if self.feature_iterations < 0 or self.grabcut_rounds < 1:
            raise UserError("segment config: feature_iterations must be ≥ 0 and grabcut_rounds ≥ 1")
