"""The decouple stage's geometric core against analytic truth: fields, conflicts, interior, Mesh2Gaussians."""
from __future__ import annotations

import math

import numpy as np
import open3d as o3d
import pytest
import torch

from decoupled_gaussian.restore.mesh2gaussians import crop_faces, mesh_to_gaussians, triangle_frames
from decoupled_gaussian.restore.poisson import (
    Grid,
    indicator_field,
    interior_points,
    logistic_width,
    marching_cubes,
    mean_curvature,
    poisson_mesh,
    resolve_conflicts,
    sample_field,
)
from decoupled_gaussian.restore.remesh import isotropic_remesh


def fibonacci_sphere(n: int, r: float) -> np.ndarray:
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = math.pi * (1 + 5**0.5) * i
    return r * np.c_[np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)]


def logistic(sdf_cells: np.ndarray, band: float = 1.0) -> np.ndarray:
    return 1 / (1 + np.exp(sdf_cells / logistic_width(band)))


@pytest.fixture(scope="module")
def sphere():
    pts = fibonacci_sphere(3000, 0.5)
    mesh = poisson_mesh(pts, pts / 0.5, depth=5)
    grid = Grid.around(-np.full(3, 0.5), np.full(3, 0.5), 32, scale=1.3)
    return pts, mesh, grid, indicator_field(mesh, grid)


def test_sphere_field_matches_analytic_ball_and_interior_is_inside_mesh(sphere):
    _, mesh, grid, x = sphere
    r = np.linalg.norm(grid.centres(), axis=1).reshape(x.shape)
    inside, truth = x > 0.5, r < 0.5
    iou = (inside & truth).sum() / (inside | truth).sum()
    assert iou > 0.93
    # the surface band is a shell of about one cell
    band = (x > 0.5) & (x < 0.6)
    assert np.abs(r[band] - 0.5).max() < 2 * grid.cell
    # every dense interior point lies inside the Poisson mesh, by Open3D's independent ray parity test
    pts = interior_points(x, grid)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    occ = scene.compute_occupancy(o3d.core.Tensor(pts.astype(np.float32)), nsamples=3).numpy()
    assert len(pts) > 1000 and occ.all()


def test_open_sheet_field_is_inside_below_its_normals():
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-1, 1, (3000, 2)), np.zeros(3000)]
    mesh = poisson_mesh(pts, np.tile([0, 0, 1.0], (3000, 1)), depth=5)
    grid = Grid.around(np.array([-0.4, -0.4, -0.4]), np.array([0.4, 0.4, 0.4]), 24)
    x = indicator_field(mesh, grid)
    z = grid.centres()[:, 2].reshape(x.shape)
    assert (x[z < -2 * grid.cell] > 0.5).all() and (x[z > 2 * grid.cell] < 0.5).all()
    # the 0.5 crossing is within a fifth of a cell of z = 0 along the central column
    col = x[12, 12, :]
    k = np.nonzero((col[:-1] > 0.5) & (col[1:] <= 0.5))[0][0]
    z0 = grid.to_world(np.array([0, 0, k + (col[k] - 0.5) / (col[k] - col[k + 1])]))[2]
    assert abs(z0) < 0.2 * grid.cell


def test_mean_curvature_of_a_sphere_field_is_one_over_radius():
    n, rad = 40, 12.0
    i = np.arange(n) - (n - 1) / 2
    r = np.linalg.norm(np.stack(np.meshgrid(i, i, i, indexing="ij")), axis=0)
    h = mean_curvature(logistic(r - rad))
    shell = np.abs(r - rad) < 0.5
    assert np.median(h[shell]) == pytest.approx(1 / rad, rel=0.1)
    flat = mean_curvature(logistic(np.broadcast_to(i[None, None, :], (n, n, n))))
    assert np.abs(flat[5:-5, 5:-5, 15:25]).max() < 1e-6


def _plane_and_ball(n: int = 32, bump: float = 0.0):
    """X_S of the half-space z < 0 (plus an optional bump of radius ``bump`` cells at the ball's foot) and
    X_O of a ball of radius 8 cells centred 4 cells above the plane, all on one grid (cells as units)."""
    i = np.arange(n) - n / 2 + 0.5
    x, y, z = np.meshgrid(i, i, i, indexing="ij")
    sdf_s = z
    if bump:
        sdf_s = np.minimum(z, np.sqrt(x**2 + y**2 + z**2) - bump)
    sdf_o = np.sqrt(x**2 + y**2 + (z - 4) ** 2) - 8
    return logistic(sdf_s), logistic(sdf_o), z


def test_conflicts_resolved_scene_wins_and_object_above_kept():
    x_s, x_o, z = _plane_and_ball()
    assert ((x_s > 0.5) & (x_o > 0.5)).any()
    new_s, new_o, rep = resolve_conflicts(x_s, x_o, tau=0.1)
    # step 5: no object cell inside the scene or next to it
    from scipy import ndimage
    near_scene = ndimage.binary_dilation(new_s > 0.5, structure=np.ones((3, 3, 3), bool))
    assert not ((new_o > 0.5) & near_scene).any()
    # a flat scene has no curvature jump: nothing carved from it; the object above z = 1 stays whole
    assert rep.carved_scene_cells == 0 and np.array_equal(new_s, x_s)
    assert np.array_equal(new_o[z > 1.5] > 0.5, x_o[z > 1.5] > 0.5)
    assert rep.discarded_object_cells == int(((x_o > 0.5) & (z < 1.5)).sum())


def test_scene_bulge_into_object_is_carved_by_curvature():
    x_s, x_o, z = _plane_and_ball(bump=4.0)
    new_s, _, rep = resolve_conflicts(x_s, x_o, tau=0.1)
    carved = new_s != x_s
    assert rep.carved_scene_cells > 0 and carved.sum() == rep.carved_scene_cells
    assert (x_o[carved] > 0.5).all()  # only cells inside the object are touched
    i = np.arange(32) - 16 + 0.5
    x, y = np.meshgrid(i, i, indexing="ij")
    rho = np.broadcast_to(np.hypot(x, y)[..., None], z.shape)
    assert (rho[carved] < 4.0 + 2.5).all()  # only on the bump and its crease, never on the flat plane
    assert (carved & (z > 2)).any()  # the top of the bump goes


def test_marching_cubes_faces_point_outwards(sphere):
    _, _, grid, x = sphere
    v, f = marching_cubes(x, grid)
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert ((n * tri.mean(1)).sum(1) > 0).mean() > 0.99


def test_sample_field_trilinear_is_exact_for_linear_fields():
    grid = Grid(np.array([1.0, -2.0, 0.5]), 0.25, 8)
    c = grid.centres()
    f = (c @ np.array([1.0, 2.0, -3.0])).reshape(8, 8, 8)
    q = grid.to_world(np.random.default_rng(1).uniform(0, 7, (50, 3)))
    np.testing.assert_allclose(sample_field(f, grid, q), q @ np.array([1.0, 2.0, -3.0]), atol=1e-9)


def test_mesh2gaussians_formulas_on_hand_built_triangles():
    v = np.array([[0.0, 0, 0], [3, 0, 0], [0, 3, 0], [0, 0, 2]])
    k, rot, s = triangle_frames(v, np.array([[0, 1, 2]]))
    np.testing.assert_allclose(k[0], [1, 1, 0])
    np.testing.assert_allclose(rot[0][:, 0], [0, 0, 1], atol=1e-12)  # r1: (v2-k)x(v3-k) = (0,0,3)
    np.testing.assert_allclose(rot[0][:, 1], np.array([2, -1, 0]) / 5**0.5)  # r2 along v2 - k
    np.testing.assert_allclose(abs(rot[0][:, 2] @ np.array([1, 2, 0]) / 5**0.5), 1)  # r3 ⊥ r2 in plane
    np.testing.assert_allclose(s[0], [1e-8, 5**0.5, 3 / 5**0.5])
    # a triangle in the x=0 plane with the other winding, and the Gaussians built from both
    faces = np.array([[0, 1, 2], [0, 3, 2]])
    cloud = mesh_to_gaussians(v, faces, eps=1e-8)
    for fi, face in enumerate(faces):
        p = v[face]
        kk = p.mean(0)
        a, b = p[1] - kk, p[2] - kk
        r1 = np.cross(a, b) / np.linalg.norm(np.cross(a, b))
        r2 = a / np.linalg.norm(a)
        r3 = b - (b @ r1) * r1 - (b @ r2) * r2
        r3 /= np.linalg.norm(r3)
        R = np.stack([r1, r2, r3], 1)
        S = np.diag([1e-8, np.linalg.norm(a), abs(r3 @ b)]) ** 2
        cov = cloud.covariances[fi].double().numpy()
        np.testing.assert_allclose(cov, R @ S @ R.T, atol=1e-6)
        np.testing.assert_allclose(cloud.means[fi].numpy(), kk, atol=1e-6)
        assert np.linalg.det(cloud.rotations[fi].double().numpy()) == pytest.approx(1.0, abs=1e-5)
        np.testing.assert_allclose(cloud.extras["normals"][fi].numpy(), r1, atol=1e-6)


def test_remesh_and_crop_keep_a_plane_flat():
    u = np.linspace(-1, 1, 21)
    x, y = np.meshgrid(u, u)
    v = np.c_[x.ravel(), y.ravel(), np.zeros(x.size)]
    idx = np.arange(x.size).reshape(21, 21)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    f = np.r_[np.c_[a, b, d], np.c_[a, d, c]]
    v2, f2 = isotropic_remesh(v, f, edge=0.05)
    assert np.abs(v2[:, 2]).max() < 1e-9
    e = np.linalg.norm(v2[f2[:, 0]] - v2[f2[:, 1]], axis=1)
    assert 0.03 < np.median(e) < 0.07
    v3, f3 = crop_faces(v2, f2, np.array([-0.5, -0.5, -1]), np.array([0.5, 0.5, 1]))
    assert np.abs(v3[f3].mean(1)[:, :2]).max() <= 0.5 and len(f3) > 100
    assert torch.isfinite(mesh_to_gaussians(v3, f3).log_scales).all()
