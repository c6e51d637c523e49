"""The surface the object rests on, and gravity (paper §4.3: RANSAC plane → z-axis alignment).

A RANSAC plane (:func:`ransac_plane`) is fitted to the scene Gaussians near the object
(within ``footprint_scale`` × its radius of its centre), so the plane found is
the contact surface, not the largest wall in the capture. Gravity is along the
plane normal, pointing from the side the cameras are on into the surface; a
wall-mounted object needs ``--up`` instead, since its wall is not the floor.

The segment stage fits the support of the object it selected; ``dgs simulate --into`` fits the support of a
scene PLY it inserts objects into, with the same settings (:class:`SupportSearch`, which ``SegmentConfig``
extends). Both stages import it from here.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .cameras import perpendicular
from .errors import UserError


@dataclass(frozen=True)
class SupportSearch:
    """How the support plane under an object is searched: where, how RANSAC fits it, and how close the object
    must be. ``SegmentConfig`` extends it, so its fields stay flat in a saved segment config."""

    footprint_scale: float = 1.5
    """The support plane is fitted to scene Gaussians within this times the object's radius of its centre."""
    max_contact_gap: float = 0.25
    """The object must touch its support: its closest Gaussian may lie at most this fraction of its size off the plane.
    Its underside is hidden, so the lowest Gaussians sit above the contact (``docs/decisions.md``, "How far off
    its support an object may sit")."""
    ransac_distance: float = 0.01
    """RANSAC inlier distance, as a fraction of the scene's camera extent."""
    ransac_iterations: int = 1000
    """RANSAC trials of :func:`ransac_plane`."""
    min_plane_opacity: float = 0.1
    """Scene Gaussians fainter than this take no part in the plane fit."""
    seed: int = 0
    """Seeds the RANSAC (and, in ``SegmentConfig``, the feature initialisation and view order)."""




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
    """RANSAC plane of ``points [M, 3]``: unit normal (cameras on its positive side), offset, inlier indices.

    ``iterations`` planes through three points drawn with ``seed``; the one with the most points within
    ``threshold`` is refitted to its inliers by least squares, whose inliers are returned. Our own loop, not
    Open3D's ``segment_plane``, because that one runs its trials in parallel and is not reproducible under a
    fixed seed (the same fox view gave 45543 and 47258 wall inliers in two calls)."""
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 3:
        raise UserError(f"a plane needs at least 3 points, got {len(pts)}")
    trio = pts[np.random.default_rng(seed).integers(0, len(pts), (iterations, 3))]
    normals = np.cross(trio[:, 1] - trio[:, 0], trio[:, 2] - trio[:, 0])
    lengths = np.linalg.norm(normals, axis=1)
    ok = lengths > 1e-12 * max(float(np.ptp(pts, axis=0).max()), 1e-12) ** 2  # three distinct, non-collinear points
    if not ok.any():
        raise UserError(f"the {len(pts)} points lie on a line or a point: no plane to fit")
    normals, anchors = normals[ok] / lengths[ok, None], trio[ok, 0]
    offsets = -(normals * anchors).sum(1)
    chunk = max(1, int(2e7 // len(pts)))  # trials scored at a time: a [M, chunk] distance block of ≤ 160 MB
    best, best_count = 0, -1
    for start in range(0, len(normals), chunk):
        counts = (np.abs(pts @ normals[start:start + chunk].T + offsets[start:start + chunk]) <= threshold).sum(0)
        k = int(counts.argmax())
        if counts[k] > best_count:
            best, best_count = start + k, int(counts[k])
    inliers = np.abs(pts @ normals[best] + offsets[best]) <= threshold
    centroid = pts[inliers].mean(0)
    normal = np.linalg.svd(pts[inliers] - centroid, full_matrices=False)[2][-1]
    offset = -float(normal @ centroid)
    if np.median(np.atleast_2d(camera_centres) @ normal + offset) < 0:
        normal, offset = -normal, -offset
    return normal, offset, np.nonzero(np.abs(pts @ normal + offset) <= threshold)[0].astype(np.int64)


def fit_support_plane(scene_points: np.ndarray, object_points: np.ndarray, camera_centres: np.ndarray,
                      extent: float, config: SupportSearch, up: np.ndarray | None = None,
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


def support_rim(object_points: np.ndarray, plane: SupportPlane, band: float, slab: float,
                 normals: np.ndarray | None = None, up_deg: float = 40.0) -> np.ndarray:
    """``[K]`` bool: the selected Gaussians that are the support's, not the object's.

    An object resting on a surface has nothing below it, and on the surface only what lies under its own base.
    So a selected Gaussian more than ``band`` below the plane, or within ``band`` of it and more than ``band``
    outside the convex footprint of the object's base (its Gaussians from ``band`` to ``band + slab × height``
    above the plane), belongs to the surface: the click masks keep the contact rim on purpose (GrabCut decides
    it), and on the bonsai a ring of the cloth around the stand came along with it. A curved bottom touching
    the plane inside its footprint (the duck's belly) stays.

    With the Gaussians' oriented ``normals [K, 3]`` (facing the cameras that saw them), one within ``band`` of
    the plane that faces up, within ``up_deg`` of its normal, is the surface too, inside the footprint or not:
    what the object has there are its sides, facing out, and its underside, facing down. On the bonsai 69 of
    the 113 selected Gaussians in the band faced up, big flat cloth splats at the stand's foot whose centres
    lay within ``band`` of its footprint: they rendered as a skirt of cloth in the selection's masks.
    """
    from scipy.spatial import ConvexHull, QhullError

    pts = np.asarray(object_points, dtype=np.float64)
    d = plane.distance(pts)
    rim = d < -band
    base = (d > band) & (d <= band + slab * max(float(d.max()), 0.0))
    on_plane = np.abs(d) <= band
    if base.sum() < 3 or not on_plane.any():
        return rim
    e1 = perpendicular(plane.normal)
    e1 /= np.linalg.norm(e1)
    flat = np.stack([pts @ e1, pts @ np.cross(plane.normal, e1)], axis=1)
    try:
        facets = ConvexHull(flat[base]).equations  # [F, 3]: unit outward normal and offset of each edge
    except QhullError:  # the base's points on a line: no area to stand on
        return rim
    outside = (flat @ facets[:, :2].T + facets[:, 2] > band).any(axis=1)
    if normals is not None:
        outside |= np.asarray(normals, np.float64) @ plane.normal >= math.cos(math.radians(up_deg))
    return rim | (on_plane & outside)
