"""The prepare stage's settings in one typed config, saved in report.json (paper §4.1.1)."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

from ..configs import GeometryRates, PhotometricFit, config_from_json
from ..errors import UserError
from .densify import DensifyConfig
from .triangulate import TriangulateConfig


@dataclass(frozen=True)
class PrepareConfig(PhotometricFit, GeometryRates):
    """Everything that shapes a prepare run; saved in report.json so a run can be replayed.

    The photometric loss and the learning rates are 3DGS's (:class:`PhotometricFit`, :class:`GeometryRates`);
    the centres' rate is relative to the cameras' extent and decays to ``lr_means_final``."""

    iterations: int = 3000
    """Optimisation steps (one training view each)."""
    seed: int = 0
    """Seeds the view order, random init and densification sampling."""
    resolution_scale: float = 1.0
    """Train at this fraction of the dataset's resolution."""
    init: str = "points"
    """'points' (dataset point cloud / COLMAP points3D; a dataset without points is triangulated, and says so),
    'triangulate' (SIFT matches triangulated with the known poses, even if the dataset has points) or 'random'
    (uniform in the camera frusta's box)."""
    triangulate: TriangulateConfig = field(default_factory=TriangulateConfig)
    """Feature and filtering settings of the triangulated init."""
    random_init_count: int = 20_000
    """Number of Gaussians for random init."""
    sh_up_every: int | None = None
    """Training starts at SH degree 0 and adds one every this many steps up to ``sh_degree``. None: 3DGS's 1000,
    or iterations/6 in runs under 6000 steps, so that the full degree comes at half the run and view-dependent
    colour is not fitted to a handful of passes over the views."""
    background: tuple[float, float, float] | None = None
    """Colour behind all Gaussians; None takes the dataset's meta 'background' (benchmark scenes: white sky),
    else black."""
    lr_means_final: float = 1.6e-6
    """Final position learning rate (exponential decay), times the scene extent."""
    planar: bool = True
    """Enable the planar losses (flattening and depth-normal); --no-planar is plain 3DGS."""
    lambda_flat: float = 100.0
    """Weight of mean(min scale) (PGSR's scale loss weight)."""
    flat_from: int = 0
    """First step of the flattening loss."""
    lambda_normal: float = 0.015
    """Weight of the single-view depth-normal consistency (PGSR)."""
    normal_from_fraction: float = 7000 / 30000
    """The depth-normal loss starts at this fraction of the run (PGSR: 7k of 30k)."""
    exposure: bool | None = None
    """Learn a per-image affine colour transform (applied to training renders only); None: on, unless the
    dataset's meta says 'fixed_exposure' (rendered benchmark scenes): with no lighting change to absorb, the
    transform only absorbs model error, and the held-out views, rendered without it, lose (``docs/decisions.md``,
    "Exposure compensation on rendered scenes")."""
    lr_exposure: float = 0.001
    lambda_exposure: float = 0.01
    """Weight of the regulariser pulling each exposure transform towards identity."""
    test_every: int = 8
    """Hold out views with index % test_every == 0 (Mip-NeRF 360 convention)."""
    densify: DensifyConfig = field(default_factory=DensifyConfig)
    """Densification hyperparameters of 3DGS's 30k-step schedule; cut to `iterations` (DensifyConfig.for_iterations)."""

    def to_json(self) -> dict:
        return asdict(self)

    def validate(self) -> None:
        """The counts a run cannot take (a negative step count would train nothing and exit 0)."""
        for name in ("iterations", "test_every"):
            if getattr(self, name) < 0:
                raise UserError(f"prepare config: {name} must be ≥ 0, got {getattr(self, name)}")
        if self.random_init_count < 1:
            raise UserError(f"prepare config: random_init_count must be at least 1, got {self.random_init_count}")
        if self.sh_up_every is not None and self.sh_up_every < 1:
            raise UserError(f"prepare config: sh_up_every must be at least 1 or null, got {self.sh_up_every}")

    @classmethod
    def from_json(cls, data: dict) -> "PrepareConfig":
        return config_from_json(cls, data, "prepare config")

    def with_dataset_defaults(self, meta: dict) -> "PrepareConfig":
        """This config with the settings left to the dataset (None) filled from its meta: the background colour
        and exposure compensation."""
        background = self.background
        if background is None:
            background = tuple(float(v) for v in meta.get("background", (0.0, 0.0, 0.0)))
        exposure = self.exposure if self.exposure is not None else not meta.get("fixed_exposure", False)
        return replace(self, background=background, exposure=exposure)
