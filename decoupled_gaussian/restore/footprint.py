"""Where the object stands on its support plane: the part of the plane no view saw.

Screened Poisson closes a hole smoothly when the surface around it is wide and
flat, as on the demo's table. On a real capture the object often covers most
of a small support (the bonsai's stand fills its table top), and what is left
is a narrow ring whose outer edge bends down into the table's sides: Poisson
then closes the volume through the floor or over the object, and the patch has
a hole where the object stood. The segment stage already fitted the support
plane (RANSAC, paper §4.3), so where the object's base meets it the surface is
known: oriented points on the plane over that footprint join the scene's
Poisson inputs, and the patch M_S is the part of the scene surface over the
footprint, near the plane, rather than everything in the object's box (which,
on a capture, also holds the wall, the bike and the table's sides behind the
object). The same footprint tells, in each view, which pixels show the support
around it (:func:`support_pixels`): the scene texture's inpainting is seeded
from them (scene_texture.py).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy import ndimage
from scipy.spatial import Delaunay, QhullError

from .. import log
from ..cameras import Camera
from ..gaussians import GaussianCloud
from ..render.helpers import render_planar
from .scene_texture import SupportPixels


@dataclass(frozen=True)
class Footprint:
    """The object's footprint on the plane nᵀx + offset = 0, as a 2D occupancy grid in the plane's coordinates."""

    normal: np.ndarray  # [3] unit, towards the object
    offset: float
    basis: np.ndarray  # [2, 3] unit in-plane axes
    origin: np.ndarray  # [2] plane coordinates of cell (0, 0)'s centre
    cell: float
    mask: np.ndarray  # [H, W] bool, indexed [i along basis[0], j along basis[1]]
    band: float
    """How far off the plane (either side) the support's surface counts as the plane."""

    def heights(self, points: np.ndarray) -> np.ndarray:  # [M, 3] -> [M]
        return np.asarray(points, np.float64) @ self.normal + self.offset

    def _cells(self, points: np.ndarray) -> np.ndarray:  # [M, 3] -> [M, 2] integer cells (may be outside)
        uv = np.asarray(points, np.float64) @ self.basis.T
        return np.round((uv - self.origin) / self.cell).astype(np.int64)

    def covers(self, points: np.ndarray) -> np.ndarray:
        """[M] bool: the points lie over the footprint and within ``band`` of the plane."""
        ij = self._cells(points)
        inside = ((ij >= 0) & (ij < self.mask.shape)).all(1)
        hit = np.zeros(len(ij), bool)
        hit[inside] = self.mask[ij[inside, 0], ij[inside, 1]]
        return hit & (np.abs(self.heights(points)) <= self.band)

    def onto_plane(self, points: np.ndarray) -> np.ndarray:
        """The points ``[M, 3]`` moved along the normal onto the plane."""
        points = np.asarray(points, np.float64)
        return points - self.heights(points)[:, None] * self.normal

    def ring(self, points: np.ndarray, reach: float) -> np.ndarray:
        """[M] bool: the points of the support's visible surface around the footprint (:meth:`surrounds`, and
        not over the footprint itself, which no view saw)."""
        return self.surrounds(points, reach) & ~self.covers(points)

    def surrounds(self, points: np.ndarray, reach: float) -> np.ndarray:
        """[M] bool: the points lie within ``band`` of the plane and, in it, within ``reach`` times the
        footprint's radius of its centre: the support's surface around the object, which the views see."""
        uv = np.asarray(points, np.float64) @ self.basis.T
        cells = self.origin + np.argwhere(self.mask) * self.cell
        centre = cells.mean(0)
        radius = float(np.linalg.norm(cells - centre, axis=1).max()) + self.cell
        return (np.linalg.norm(uv - centre, axis=1) <= reach * radius) & (np.abs(self.heights(points)) <= self.band)

    def points(self) -> tuple[np.ndarray, np.ndarray]:
        """Oriented points ``[K, 3]`` (cell centres on the plane) and their normals ``[K, 3]`` (the plane's)."""
        ij = np.argwhere(self.mask)
        uv = self.origin + ij * self.cell
        p = uv @ self.basis - self.offset * self.normal
        return p, np.tile(self.normal, (len(p), 1))


def plane_basis(normal: np.ndarray) -> np.ndarray:
    """Two unit axes ``[2, 3]`` spanning the plane of unit ``normal``."""
    helper = np.eye(3)[int(np.argmin(np.abs(normal)))]
    a = np.cross(normal, helper)
    a /= np.linalg.norm(a)
    return np.stack([a, np.cross(normal, a)])


def object_footprint(object_points: np.ndarray, normal: np.ndarray, offset: float, cell: float,
                     base_fraction: float = 0.25, reach_fraction: float = 0.15, band_fraction: float = 0.05,
                     grow_cells: int = 2) -> Footprint | None:
    """The plane cells the object's base hides: the convex hull of its points in the lowest ``base_fraction`` of
    its height, projected onto the plane along the normal, grown by ``grow_cells``.

    The base is a slice, not the contact: a ball touches its plane at a point, yet no view sees the disc under
    its lower half. None when the object's lowest point is more than ``reach_fraction`` of its height off the
    plane (it sits on something else, or floats): then the plane says nothing about the surface under it. The
    footprint's ``band`` is ``band_fraction`` of the height, and at least two cells."""
    normal = np.asarray(normal, np.float64)
    scale = np.linalg.norm(normal)
    normal, offset = normal / scale, float(offset) / scale
    pts = np.asarray(object_points, np.float64)
    h = pts @ normal + offset
    height = float(h.max() - min(h.min(), 0.0))
    if height <= 0 or h.min() > reach_fraction * height:
        return None
    band = max(2 * cell, band_fraction * height)
    base = pts[h <= base_fraction * height]
    basis = plane_basis(normal)
    uv = base @ basis.T
    pad = grow_cells + 2
    origin = uv.min(0) - pad * cell
    shape = tuple(np.ceil((uv.max(0) - origin) / cell).astype(int) + pad + 1)
    # The convex hull of the base, not its outline: the views rarely see the whole outline (the back of a stand
    # is missing from the proxy points), and plane points where the plane is visible anyway do no harm.
    cells = np.stack(np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij"), -1).reshape(-1, 2)
    try:
        inside = Delaunay(uv).find_simplex(origin + cells * cell) >= 0
    except QhullError:  # the base is a line or a point: its cells alone
        inside = np.zeros(len(cells), bool)
    mask = inside.reshape(shape)
    ij = np.round((uv - origin) / cell).astype(np.int64)
    mask[ij[:, 0], ij[:, 1]] = True
    mask = ndimage.binary_dilation(mask, iterations=grow_cells)
    return Footprint(normal, offset, basis, origin, cell, mask, band)


@torch.no_grad()
def support_pixels(restored: GaussianCloud, photographed: GaussianCloud, cameras: list[Camera],
                   footprint: Footprint, reach: float) -> SupportPixels:
    """The pixels whose median surface lies on the footprint's plane within ``reach`` footprint radii of it
    (:meth:`Footprint.surrounds`), in ``restored`` (the kept scene and the patch) and in ``photographed`` (the
    segmented object and the raw scene)."""
    out = SupportPixels([], [])
    for cam in log.track(cameras, "finding the support in each view"):
        for cloud, masks in ((restored, out.restored), (photographed, out.photographed)):
            colors = torch.zeros(len(cloud), 1, device=cloud.device)
            r = render_planar(cloud.means, cloud.quats, cloud.scales, cloud.opacities, colors, cam)
            depth = r.median_depth[..., 0].cpu().numpy().astype(np.float64)
            v, u = np.nonzero(depth > 0)
            on = np.zeros(depth.shape, bool)
            on[v, u] = footprint.surrounds(cam.backproject(u, v, depth[v, u]), reach)
            masks.append(on)
    return out
