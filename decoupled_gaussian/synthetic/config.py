"""What one synthetic scene is made of: its objects, support, cameras and point budget."""
from __future__ import annotations

import math
from dataclasses import dataclass

from ..errors import UserError

SUPPORTS = ("plane", "table", "tray")


@dataclass(frozen=True)
class SceneConfig:
    """One benchmark scene. The defaults make the small duck-on-a-table scene of ``dgs demo``."""

    objects: tuple[str, ...] = ("duck",)
    """Object names from pybullet_data (duck, teddy, bunny, soccerball, torus, random_urdfs/NNN) or OBJ/URDF paths."""
    support: str = "table"
    """What the objects rest on: 'plane' (textured ground), 'table' or 'tray' (both on the ground)."""
    views: int = 48
    """Number of training views, on rings around the objects at 15-60 degrees elevation."""
    novel_views: int = 16
    """Number of object ground-truth views, at poses outside the training set."""
    resolution: int = 128
    """Width and height of every image in pixels."""
    supersample: int = 4
    """Colour samples per pixel along each axis, box-filtered into the pixel (masks and depth keep one, at the
    pixel centre): the ground truth's silhouettes are anti-aliased, as a camera's are. 1 renders one sample a
    pixel (aliased edges). Cost in ``docs/decisions.md``, "Anti-aliased ground truth"."""
    seed: int = 0
    """Seeds the yaw and placement of the objects."""
    object_scale: float = 1.0
    """Size multiplier: each object is scaled so its longest side is 0.2 m times this."""
    fov_deg: float = 50.0
    """Horizontal and vertical field of view of every camera."""
    fill: float = 0.4
    """Fraction of the frame the objects' bounding sphere spans: 0.3–0.5 keeps the objects large in view with
    their support round them."""
    max_points: int = 20000
    """Size of the initial point cloud sampled from the training depth maps."""
    far_points: float = 0.25
    """Fraction of the initial points drawn from the far ground (beyond twice the orbit radius). Without
    them nothing seeds the checkered floor the low views see up to the horizon, and prepare leaves it
    white (``docs/decisions.md``, "Far ground points in the generated scenes")."""

    def validate(self) -> None:
        """Raise :class:`UserError` naming the flag of the first bad field."""
        if not self.objects or any(not str(o).strip() for o in self.objects):
            raise UserError("--objects: give at least one object name")
        if self.support not in SUPPORTS:
            raise UserError(f"--support must be one of {', '.join(SUPPORTS)}, got '{self.support}'")
        if self.views < 1:
            raise UserError(f"--views must be at least 1, got {self.views}")
        if self.novel_views < 0:
            raise UserError(f"--novel-views must be 0 or more, got {self.novel_views}")
        if not 16 <= self.resolution <= 2048:
            raise UserError(f"--res must be between 16 and 2048, got {self.resolution}")
        if not 1 <= self.supersample <= 8 or self.resolution * self.supersample > 4096:
            raise UserError(f"supersample must be 1 to 8 with resolution x supersample at most 4096, got "
                            f"{self.supersample} at {self.resolution} px")
        if not (math.isfinite(self.object_scale) and 0.05 <= self.object_scale <= 5.0):
            raise UserError(f"--object-scale must be between 0.05 and 5, got {self.object_scale}")
        if not 10.0 <= self.fov_deg <= 120.0 or not 0.05 <= self.fill <= 0.95:
            raise UserError("fov_deg must be in [10, 120] and fill in [0.05, 0.95]")
        if self.max_points < 1:
            raise UserError(f"max_points must be positive, got {self.max_points}")
        if not 0.0 <= self.far_points < 1.0:
            raise UserError(f"far_points must be in [0, 1), got {self.far_points}")
