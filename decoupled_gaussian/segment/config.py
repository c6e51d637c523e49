"""The segment stage's hyperparameters in one typed config, saved in report.json."""
from __future__ import annotations

from dataclasses import asdict, dataclass

from ..configs import config_from_json
from ..errors import UserError
from ..support import SupportSearch

RANSAC_TRIAL_BYTES = 300
"""Memory of one RANSAC trial of :func:`~decoupled_gaussian.support.ransac_plane`, which draws all of them at once
(three points, a normal, an offset): its traced peak was 457 MB at 10^6 trials on 2000 points, 160 MB of it the
fixed scoring block (``docs/decisions.md``, "Upper bounds of the decouple and segment grid sizes")."""

MAX_RANSAC_ITERATIONS = 10**6
"""The most RANSAC trials (about 300 MB): enough to draw an all-inlier triple with 95% probability from a plane of
1.4% of the points (1 - (1 - w³)^T), where the default 1000 needs 14%. Each trial also scores every point, so 10^6
took 45 s on 2000 points."""


@dataclass(frozen=True)
class SegmentConfig(SupportSearch):
    """Everything that shapes a segment run (paper §4.1.2, §4.2 first paragraph); the support plane's search
    (footprint, RANSAC, contact gap, seed) comes from :class:`~decoupled_gaussian.support.SupportSearch`."""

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
    """Cosine similarity a Gaussian's feature needs with the clicked α-blended feature to join the object: below
    the whole spread of the trained object features, far above the rest (``docs/decisions.md``, "Selection
    thresholds")."""
    outlier_k: int = 16
    """Neighbours of the statistical outlier removal on the selected centres."""
    outlier_std_ratio: float = 4.0
    """A selected Gaussian whose mean neighbour distance exceeds mean + ratio·std of all of them is dropped. Wide:
    the spacing along a surface's edges is long-tailed, and a tight ratio drops object Gaussians there
    (``docs/decisions.md``, "Selection thresholds")."""
    connect_reach: float = 16.0
    """Selected centres closer than this many times their median nearest-neighbour spacing are connected; only the
    selection's parts connected to a click stay (``select.connected_to_clicks``; 0 keeps every part). At 16 the
    bonsai's tree, pot and stand are one part (2,006 of its 2,009 selected), and the fox's frame and wall pieces
    (4,238 Gaussians, 0.17–2.2 units from the head) are others (``docs/decisions.md``, "Selections connected to
    the click")."""
    mask_threshold: float = 0.5
    """Accumulated object opacity above which a pixel belongs to the projected mask M_O^proj."""
    grabcut_rounds: int = 2
    """Lift → render → GrabCut rounds of the click source: the first lifts the clicked views' masks only, the
    next every view's, so what the clicked views did not see joins the object."""
    grabcut_iterations: int = 5
    """cv2.grabCut iterations per view."""
    lift_depth_tolerance: float = 0.03
    """A Gaussian counts as seen in a view when its camera depth is within this fraction behind the rendered depth."""
    label_veto: float = 0.1
    """A selected Gaussian seen in some views but inside the object's masks in fewer than this fraction of them is
    dropped (0 turns it off)."""
    click_radius: int = 2
    """Pixels around a click marked as certain foreground (or background for negative clicks)."""
    plane_prior: bool = True
    """Click masks use the dominant plane the object sticks out of (table, wall) as a GrabCut prior: colour
    alone cannot tell a fox from a wallpaper of the same hues, its height above the wall can. False turns it off."""
    plane_tolerance: float = 0.15
    """Pixels and Gaussians less than this fraction of the click's height above the plane count as on the plane
    (floored at the RANSAC distance); the object's own contact rim lies within it, and GrabCut keeps that rim."""
    plane_certain_height: float = 0.2
    """Probable-object pixels higher than this fraction of the click's height, reached from the object without
    crossing a depth edge, are certain foreground: geometry, not colour, decides them."""
    plane_margin: float = 0.02
    """On-plane pixels within this fraction of the image's shorter side (at least 1 px) of the probable object
    stay uncertain for GrabCut (the object's contact rim); farther ones are certain background."""
    plane_grow_scale: float = 1.25
    """In the other views, off-plane regions next to the lifted mask grow into it within this times the lifted
    Gaussians' radius of their centre (parts the clicked view never saw); other things off the plane lie farther."""
    selection_reach: float = 2.0
    """Selected Gaussians farther from the click masks' object than this times its radius (the 95th percentile
    of the lifted Gaussians' distances from their median) are floaters, not the object: bonsai's selection held
    Gaussians 15 units out, which made the support search span the room. The masks lift nothing beyond this
    times the clicked masks' lateral radius either (``masks.click_ball``): through the gaps of bonsai's canopy
    its click mask showed the wall, and the lifted wall grew into every view's mask."""
    plane_search_scale: float = 3.0
    """The prior's plane is fitted to the clicked view's surface points within this times the rough object
    radius of the click (the first GrabCut's), so a nearby table wins over a distant floor."""
    plane_level_deg: float = 30.0
    """The prior first looks for a level plane below the click: surface points whose normal lies within this
    angle of the cameras' up (:func:`cameras.camera_up`). An object on a table stands on a level surface, and
    the bigger planes near it may be a cloth's draped sides or a wall; only when no level plane lies under the
    click (a wall-mounted object) does the dominant plane serve. 0 turns the level search off."""
    plane_level_min_fraction: float = 0.01
    """A level plane serves only when its inliers are at least this fraction of the surface points searched:
    a table top under the object, not a ledge or a shelf edge beside a wall-mounted one."""
    rim_band: float = 2.0
    """Selected Gaussians within this many RANSAC distances of the support plane outside the object's base, or
    farther below it, are the support's and go to the scene (:func:`~decoupled_gaussian.support.support_rim`);
    0 keeps every selected Gaussian."""
    base_slab: float = 0.1
    """The object's base is its part within this fraction of its height above that band."""
    rim_up_deg: float = 40.0
    """A selected Gaussian in that band whose oriented normal lies within this angle of the plane's is the
    support's surface, wherever it lies (:func:`~decoupled_gaussian.support.support_rim`)."""
    test_every: int = 8
    """Views with index % test_every == 0 are held out from feature training (as in prepare)."""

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
        if not 0.0 < self.plane_tolerance < self.plane_certain_height or not 0 <= self.plane_margin < 0.5 \
                or min(self.plane_search_scale, self.plane_grow_scale, self.selection_reach) <= 0 \
                or not 0 <= self.plane_level_deg < 90 or not 0 <= self.plane_level_min_fraction <= 1:
            raise UserError("segment config: need 0 < plane_tolerance < plane_certain_height, 0 ≤ plane_margin < 0.5 "
                            "and plane_search_scale, plane_grow_scale, selection_reach > 0, 0 ≤ plane_level_deg < 90, "
                            "0 ≤ plane_level_min_fraction ≤ 1")
        if not 0.0 <= self.label_veto <= 0.5:
            raise UserError(f"segment config: label_veto must be in [0, 0.5], got {self.label_veto}")
        if not 0 <= self.rim_up_deg <= 90:
            raise UserError(f"segment config: rim_up_deg must be in [0, 90], got {self.rim_up_deg}")
        if self.connect_reach < 0:
            raise UserError(f"segment config: connect_reach must be ≥ 0, got {self.connect_reach}")
        if self.rim_band < 0 or not 0 < self.base_slab <= 1:
            raise UserError(f"segment config: need rim_band ≥ 0 and 0 < base_slab ≤ 1, got {self.rim_band}, "
                            f"{self.base_slab}")
        if self.ransac_iterations > MAX_RANSAC_ITERATIONS:
            raise UserError(f"segment config: ransac_iterations {self.ransac_iterations} would draw about "
                            f"{self.ransac_iterations * RANSAC_TRIAL_BYTES / 1e9:.3g} GB of trial planes "
                            f"({RANSAC_TRIAL_BYTES} bytes a trial) at once; at most {MAX_RANSAC_ITERATIONS} "
                            "(default 1000)")
        if self.feature_iterations < 0 or self.grabcut_rounds < 1:
            raise UserError("segment config: feature_iterations must be ≥ 0 and grabcut_rounds ≥ 1")
