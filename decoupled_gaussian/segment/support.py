"""The surface the object rests on, and gravity (paper §4.3: RANSAC plane → z-axis alignment).

Open3D's RANSAC ``segment_plane`` runs on the scene Gaussians near the object
(within ``footprint_scale`` × its radius of its centre), so the plane found is
the contact surface, not the largest wall in the capture. Gravity is along the
plane normal, pointing from the side the cameras are on into the surface; a
wall-mounted object needs ``--up`` instead, since its wall is not the floor.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import UserError
from .config import SegmentConfig


@dataclass
class SupportPlane:
    """Plane nᵀx + d = 0 (n unit, cameras on the side nᵀx + d > 0), gravity, and the fit's evidence."""

    normal: np.ndarray  # [3]
    offset: float  # d
    gravity: np.ndarray  # [3] unit
    gravity_source: str  # "plane" or "--up"
    inliers: np.ndarray  # indices into the scene points given to the fit
    candidates: int  # scene points near the object that the fit saw
    threshold: float  # RANSAC inlier distance used (world units)

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Signed distances ``[M]`` of ``points [M, 3]``, positive on the cameras' side."""
        return points @ self.normal + self.offset

    def to_json(self) -> dict:
        return {"normal": self.normal.tolist(), "offset": self.offset, "gravity": self.gravity.tolist(),
                "gravity_source": self.gravity_source, "inliers": int(len(self.inliers)),
                "candidates": self.candidates, "ransac_threshold": self.threshold}


def parse_up(text: str) -> np.ndarray:
    """``"x,y,z"`` → unit vector; raises :class:`UserError` naming ``--up``."""
    try:
        v = np.array([float(s) for s in text.split(",")], dtype=np.float64)
    except ValueError:
        v = np.zeros(0)
    if v.shape != (3,) or not np.isfinite(v).all() or np.linalg.norm(v) < 1e-12:
        raise UserError(f"--up {text!r}: expected three numbers x,y,z, not all zero")
    return v / np.linalg.norm(v)


def ransac_plane(points: np.ndarray, camera_centres: np.ndarray, threshold: float, iterations: int,
                 seed: int) -> tuple[np.ndarray, float, np.ndarray]:
    """Open3D RANSAC plane of ``points [M, 3]``: unit normal (cameras on its positive side), offset, inlier indices."""
    import open3d as o3d

    o3d.utility.random.seed(seed)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    model, inl = pcd.segment_plane(distance_threshold=threshold, ransac_n=3, num_iterations=iterations)
    normal, offset = np.asarray(model[:3], dtype=np.float64), float(model[3])
    norm = np.linalg.norm(normal)
    normal, offset = normal / norm, offset / norm
    if np.median(np.atleast_2d(camera_centres) @ normal + offset) < 0:
        normal, offset = -normal, -offset
    return normal, offset, np.asarray(inl, dtype=np.int64)


def fit_support_plane(scene_points: np.ndarray, object_points: np.ndarray, camera_centres: np.ndarray,
                      extent: float, config: SegmentConfig, up: np.ndarray | None = None,
                      prior: tuple[np.ndarray, float, float] | None = None) -> SupportPlane:
    """RANSAC plane of ``scene_points [M, 3]`` around ``object_points [K, 3]``; ``extent`` sets the scale.

    The object's radius is the 95th percentile of its centres' distances from
    their median, so a few stray Gaussians do not inflate the search region.
    ``prior`` (unit normal, offset, band), the plane the click masks stood the
    object on, keeps the search to the scene points within ``band`` of it:
    near an object on a draped table the cloth's sides are larger planes than
    its top, and only the prior knows which one the object stands on.
    """
    if len(object_points) == 0:
        raise UserError("the selection is empty: no object to find a support for")
    centre = np.median(object_points, axis=0)
    radius = float(np.percentile(np.linalg.norm(object_points - centre, axis=1), 95))
    near = np.nonzero(np.linalg.norm(scene_points - centre, axis=1) <= config.footprint_scale * max(radius, 1e-9))[0]
    if len(near) < 10:
        raise UserError(f"only {len(near)} scene Gaussians within {config.footprint_scale}x the object's radius: "
                        "no support surface to fit (raise footprint_scale)")
    threshold = config.ransac_distance * extent
    if prior is not None:
        prior_normal, prior_offset, band = prior
        on_prior = near[np.abs(scene_points[near] @ prior_normal + prior_offset) <= max(band, threshold)]
        near = on_prior if len(on_prior) >= 10 else near
    normal, offset, inl = ransac_plane(scene_points[near], camera_centres, threshold, config.ransac_iterations,
                                       config.seed)
    gap, size = float(np.min(np.abs(object_points @ normal + offset))), 2 * max(radius, 1e-9)
    if gap > config.max_contact_gap * size:
        raise UserError(f"the object does not touch the plane found under it (closest Gaussian {gap:.3g} away, "
                        f"{gap / size:.0%} of its size): check the selection, or raise max_contact_gap")
    gravity, source = (-normal, "plane") if up is None else (-np.asarray(up, dtype=np.float64), "--up")
    return SupportPlane(normal, offset, gravity, source, near[inl], len(near), threshold)
