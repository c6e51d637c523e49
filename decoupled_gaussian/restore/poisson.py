"""Joint Poisson fields W (paper §4.2.1, suppl. "Joint Poisson Fields").

Screened Poisson reconstruction (Open3D's build of Kazhdan's solver) gives a
surface for S and for O, each from points with normals. Open3D returns the
mesh, not its implicit function, so the indicator X of each is evaluated on
its canonical grid from the mesh (any smooth field consistent with the
reconstructed surface serves the conflict resolution). Our choice,
:func:`indicator_field`:

* the surface cells are those holding dense samples of the mesh; each keeps
  the mean sample position p and mean face normal n there;
* every cell takes its nearest surface cell (scipy's Euclidean distance
  transform, which returns that cell's index), and its signed distance is
  the plane distance nᵀ(x − p) within two cells of the surface and
  sign(nᵀ(x − p))·|x − p| beyond. The sign comes from the outward face normal,
  so it also holds for an open mesh (the scene sheet cut out of a room),
  where the parity test of ``RaycastingScene.compute_occupancy`` fails;
* X = 1 / (1 + exp(sdf / w)), so X > 0.5 inside. The width w makes the
  supplement's surface band 0.5 < X < 0.6 ``band_cells`` thick (w = band/ln 1.5),
  a one-cell shell of the grid: with w = 1 cell the band is 0.4 cells thick
  and leaves most grid columns without a surface cell.

This costs about as much as occupancy plus a distance transform, against
20 s for ``compute_signed_distance`` on a 128³ grid.
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree
from skimage import measure

from ..errors import UserError


@dataclass
class Grid:
    """A cubic grid of ``size``³ cells; cell (i, j, k) has its centre at origin + (i, j, k)·cell."""

    origin: np.ndarray  # [3]
    cell: float
    size: int

    @staticmethod
    def around(lo: np.ndarray, hi: np.ndarray, size: int, scale: float = 1.0) -> "Grid":
        """The cube of side ``scale`` × the longest side of box [lo, hi], centred on it."""
        lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        side = scale * float((hi - lo).max())
        if side <= 0:
            raise UserError("a Poisson grid needs a box of non-zero size (are all points equal?)")
        cell = side / size
        return Grid((lo + hi) / 2 - side / 2 + cell / 2, cell, size)

    def centres(self) -> np.ndarray:
        """World centres ``[size³, 3]`` in C order of the ``[size]*3`` arrays."""
        i = np.arange(self.size) * self.cell
        g = np.stack(np.meshgrid(i, i, i, indexing="ij"), -1).reshape(-1, 3)
        return g + self.origin

    def to_index(self, points: np.ndarray) -> np.ndarray:
        """Continuous cell coordinates ``[M, 3]`` of world ``points``."""
        return (np.asarray(points, np.float64) - self.origin) / self.cell

    def to_world(self, index: np.ndarray) -> np.ndarray:
        return np.asarray(index, np.float64) * self.cell + self.origin

    def to_json(self) -> dict:
        return {"origin": self.origin.tolist(), "cell": self.cell, "size": self.size}


def poisson_mesh(points: np.ndarray, normals: np.ndarray, depth: int, threads: int = 1):
    """Screened Poisson surface (legacy Open3D mesh) of oriented points (Kazhdan & Hoppe 2013).

    ``threads`` beyond the free cores slows Open3D's solver down many times (its
    threads spin), so the default is one.
    """
    import open3d as o3d

    if len(points) < 10:
        raise UserError(f"Poisson reconstruction needs at least 10 points, got {len(points)}")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, np.float64))
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh, _ = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=depth, n_threads=threads)
    return mesh


def drop_small_components(mesh, min_fraction: float = 0.01):
    """The mesh without connected pieces smaller than ``min_fraction`` of its largest (in triangles).

    Poisson closes every stray input point into a little blob; their normals
    would flip the sign of the field around them (PGSR's mesh clean-up also
    keeps only the large clusters).
    """
    clusters, counts, _ = mesh.cluster_connected_triangles()
    clusters, counts = np.asarray(clusters), np.asarray(counts)
    if len(counts) <= 1:
        return mesh
    out = copy.deepcopy(mesh)
    out.remove_triangles_by_mask(counts[clusters] < min_fraction * counts.max())
    out.remove_unreferenced_vertices()
    return out


def logistic_width(band_cells: float, band_high: float = 0.6) -> float:
    """w (cells) with X = band_high at sdf = −band_cells: w = band / ln(high / (1 − high))."""
    return band_cells / math.log(band_high / (1 - band_high))


def signed_distance(vertices: np.ndarray, triangles: np.ndarray, grid: Grid,
                    samples_per_cell: float = 8.0) -> np.ndarray:
    """Signed distance ``[size]*3`` (world units, > 0 outside) of a triangle mesh on ``grid`` (see module doc)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(triangles, np.int64)
    if len(f) == 0:
        raise UserError("the Poisson reconstruction returned an empty mesh")
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cross = np.cross(b - a, c - a)
    area2 = np.linalg.norm(cross, axis=1)
    fn = cross / np.maximum(area2, 1e-30)[:, None]
    # uniform samples: ceil(area·density) per triangle, barycentric by the square-root trick
    counts = np.ceil(0.5 * area2 / grid.cell**2 * samples_per_cell).astype(np.int64)
    tri = np.repeat(np.arange(len(f)), counts)
    rng = np.random.default_rng(0)
    r1, r2 = np.sqrt(rng.random(len(tri))), rng.random(len(tri))
    pts = (1 - r1)[:, None] * a[tri] + (r1 * (1 - r2))[:, None] * b[tri] + (r1 * r2)[:, None] * c[tri]
    pts = np.concatenate([pts, v])
    nrm = np.concatenate([fn[tri], _vertex_normals(v, f, fn)])
    idx = np.floor(grid.to_index(pts) + 0.5).astype(np.int64)
    ok = ((idx >= 0) & (idx < grid.size)).all(1)
    n = grid.size
    if not ok.any():
        # the surface misses the grid: every cell is on one side; take the side of the grid centre
        centre = grid.to_world(np.full(3, (n - 1) / 2))
        tree = cKDTree(pts)
        _, j = tree.query(centre)
        s = np.sign(nrm[j] @ (centre - pts[j])) or 1.0
        return np.full((n, n, n), s * np.inf, np.float32)
    flat = np.ravel_multi_index(idx[ok].T, (n, n, n))
    cnt = np.bincount(flat, minlength=n**3).astype(np.float64)
    mean_p = np.stack([np.bincount(flat, pts[ok][:, k], n**3) for k in range(3)], -1)
    mean_n = np.stack([np.bincount(flat, nrm[ok][:, k], n**3) for k in range(3)], -1)
    surf = cnt > 0
    mean_p[surf] /= cnt[surf, None]
    mean_n[surf] /= np.maximum(np.linalg.norm(mean_n[surf], axis=1, keepdims=True), 1e-30)
    dist, nearest = ndimage.distance_transform_edt(~surf.reshape(n, n, n), return_indices=True)
    near_flat = np.ravel_multi_index(nearest.reshape(3, -1), (n, n, n))
    x = grid.centres()
    d = x - mean_p[near_flat]
    plane = (d * mean_n[near_flat]).sum(-1)
    far = np.sign(plane) * np.linalg.norm(d, axis=1)
    sdf = np.where(dist.ravel() <= 2.0, plane, far)
    return sdf.reshape(n, n, n).astype(np.float32)


def _vertex_normals(v: np.ndarray, f: np.ndarray, fn: np.ndarray) -> np.ndarray:
    vn = np.zeros_like(v)
    for k in range(3):
        np.add.at(vn, f[:, k], fn)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-30)


def indicator_field(mesh, grid: Grid, band_cells: float = 1.0, band_high: float = 0.6) -> np.ndarray:
    """X ``[size]*3`` in (0, 1), > 0.5 inside the Poisson surface ``mesh`` (see module doc)."""
    sdf = signed_distance(np.asarray(mesh.vertices), np.asarray(mesh.triangles), grid)
    w = logistic_width(band_cells, band_high) * grid.cell
    return (1.0 / (1.0 + np.exp(np.clip(sdf / w, -60, 60)))).astype(np.float32)


def sample_field(field: np.ndarray, grid: Grid, points: np.ndarray, outside: float = 0.0) -> np.ndarray:
    """Trilinear samples ``[M]`` of a grid field at world ``points``; ``outside`` beyond the grid."""
    idx = grid.to_index(points).T
    return ndimage.map_coordinates(field, idx, order=1, mode="constant", cval=outside)


def map_field(field: np.ndarray, source: Grid, target: Grid) -> np.ndarray:
    """X_O → X_O^S: the field of ``source`` resampled at the cell centres of ``target`` (world coordinates)."""
    n = target.size
    return sample_field(field, source, target.centres()).reshape(n, n, n).astype(np.float32)


def mean_curvature(field: np.ndarray) -> np.ndarray:
    """Mean curvature H = −½ ∇·(∇X/|∇X|) of the level sets of X, in 1/cell (> 0 where the inside is convex)."""
    g = np.stack(np.gradient(field.astype(np.float64)), 0)
    unit = g / np.maximum(np.linalg.norm(g, axis=0), 1e-12)
    div = sum(np.gradient(unit[k], axis=k) for k in range(3))
    return -0.5 * div


@dataclass
class ConflictReport:
    intersecting_cells: int  # scene surface cells inside the object at the first iteration
    carved_scene_cells: int  # of those (over all iterations) set to carved_value by step 3
    discarded_object_cells: int  # object cells dropped by step 5
    object_cells_before: int
    object_cells_after: int

    def to_json(self) -> dict:
        return dict(self.__dict__)


def resolve_conflicts(x_s: np.ndarray, x_os: np.ndarray, tau: float, iterations: int = 10,
                      band: tuple[float, float] = (0.5, 0.6), carved: float = 0.49,
                      margin: int = 3) -> tuple[np.ndarray, np.ndarray, ConflictReport]:
    """The supplement's five steps on the scene field X_S and the mapped object field X_O^S (same grid).

    1. Scene surface cells 0.5 < X_S < 0.6, split into those inside the object
       (X_O^S > 0.5, intersection) and outside it (non-intersection).
    2. Mean curvature H of X_S at each (:func:`mean_curvature`).
    3. An intersection cell whose nearest non-intersection cell differs in H
       by more than τ gets X_S = 0.49: the scene's bulge into the object goes.
    4. Steps 1–3, ``iterations`` times.
    5. Object cells X_O^S > 0.5 with any of their 26 neighbours (or
       themselves) at X_S > 0.5 get X_O^S = 0.49: the scene wins.

    Steps 1–3 work on the box around the conflicts (plus ``margin`` cells).
    """
    x_s, x_os = x_s.copy(), x_os.copy()
    lo, hi = band
    obj_before = int((x_os > 0.5).sum())
    first_intersections, carved_total = None, 0
    for _ in range(iterations):
        in_obj = x_os > 0.5
        surface = (x_s > lo) & (x_s < hi)
        inter = surface & in_obj
        if first_intersections is None:
            first_intersections = int(inter.sum())
        non = surface & ~in_obj
        if not inter.any() or not non.any():
            break
        box = _box(inter, margin, x_s.shape)
        h = mean_curvature(x_s[box])
        off = np.array([s.start for s in box])
        pi, pn = np.argwhere(inter[box]), np.argwhere(non[box])
        if len(pn) == 0:
            pn = np.argwhere(non) - off  # no outside surface in the box: search the whole grid
            h_n = mean_curvature(x_s)[tuple((pn + off).T)]
        else:
            h_n = h[tuple(pn.T)]
        _, j = cKDTree(pn).query(pi)
        bad = np.abs(h[tuple(pi.T)] - h_n[j]) > tau
        if not bad.any():
            break
        cells = tuple((pi[bad] + off).T)
        x_s[cells] = carved
        carved_total += int(bad.sum())
    scene_in = ndimage.binary_dilation(x_s > 0.5, structure=np.ones((3, 3, 3), bool))
    drop = (x_os > 0.5) & scene_in
    x_os[drop] = carved
    report = ConflictReport(first_intersections or 0, carved_total, int(drop.sum()), obj_before,
                            int((x_os > 0.5).sum()))
    return x_s, x_os, report


def _box(mask: np.ndarray, margin: int, shape: tuple) -> tuple[slice, ...]:
    idx = np.argwhere(mask)
    lo = np.maximum(idx.min(0) - margin, 0)
    hi = np.minimum(idx.max(0) + margin + 1, shape)
    return tuple(slice(int(a), int(b)) for a, b in zip(lo, hi))


def interior_points(field: np.ndarray, grid: Grid) -> np.ndarray:
    """Dense interior points P_O ``[M, 3]``: centres of the cells with X > 0.5 (§4.2.1 (3))."""
    return grid.to_world(np.argwhere(field > 0.5)).astype(np.float32)


def marching_cubes(field: np.ndarray, grid: Grid, level: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """World vertices ``[V, 3]`` and faces ``[F, 3]`` of the level set X = ``level`` (outward normals)."""
    if not (field.min() < level < field.max()):
        raise UserError("the scene field has no surface inside its grid; is the object on a visible surface?")
    verts, faces, _, _ = measure.marching_cubes(field, level)
    # skimage orients faces towards increasing values (the inside here): flip them to face outwards
    return grid.to_world(verts), faces[:, ::-1].copy()
