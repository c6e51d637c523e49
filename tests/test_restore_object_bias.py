"""The silhouette offset of the proxy surface (restore.proxy.silhouette_offset) against analytic spheres."""
from __future__ import annotations

import math

import numpy as np
import pytest

from decoupled_gaussian.restore.proxy import ProxyPoints, offset_points, silhouette_offset
from synthetic_restore import ring

CENTRE = np.array([0.0, 0.0, 0.25])
RADIUS = 0.3


def sphere_masks(cameras, radius: float) -> list[np.ndarray]:
    """Exact silhouettes of the ball |x − CENTRE| ≤ radius: the pixel-centre ray passes within radius."""
    out = []
    for cam in cameras:
        E = np.asarray(cam.world_to_camera, np.float64)
        v, u = np.mgrid[0:cam.height, 0:cam.width]
        pix = np.stack([u + 0.5, v + 0.5, np.ones_like(u)], -1).astype(np.float64)
        d = pix @ np.linalg.inv(np.asarray(cam.K, np.float64)).T @ E[:3, :3]
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        o = -E[:3, :3].T @ E[:3, 3]
        w = CENTRE - o
        along = d @ w
        miss = np.linalg.norm(w - along[..., None] * d, axis=-1)
        out.append((miss < radius) & (along > 0))
    return out


def sphere_mesh(radius: float):
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh.create_sphere(radius, resolution=60)
    mesh.translate(CENTRE)
    mesh.compute_vertex_normals()
    return np.asarray(mesh.vertices), np.asarray(mesh.vertex_normals), np.asarray(mesh.triangles)


@pytest.mark.parametrize("inset", [0.0, 0.012, -0.008])
def test_offset_moves_a_shrunk_or_grown_sphere_onto_its_silhouettes(inset):
    """A sphere fused ``inset`` inside the true one (a pixel here is ≈ 0.017 at the ball) comes back to
    the true radius within one search step, and a correct one stays."""
    cameras = ring(12, 64)
    cameras += ring(6, 64, height=-0.4)  # some from below, so every side of the ball bounds a silhouette
    masks = sphere_masks(cameras, RADIUS)
    v, n, f = sphere_mesh(RADIUS - inset)
    step = 0.002
    steps = step * np.arange(-10, 11)
    delta, ious = silhouette_offset(v, n, f, cameras, masks, steps)
    assert abs(delta - inset) <= step + 1e-9
    assert ious[delta] > 0.97 and ious[delta] >= max(ious.values())
    if inset:
        assert ious[delta] > ious[0.0]


def test_offset_points_moves_along_normals():
    g = np.random.default_rng(0)
    normals = g.normal(size=(20, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    points = CENTRE + (RADIUS - 0.01) * normals
    moved = offset_points(ProxyPoints(points.astype(np.float32), normals.astype(np.float32),
                                      np.zeros((20, 3), np.float32), 20), 0.01)
    np.testing.assert_allclose(np.linalg.norm(moved.points - CENTRE, axis=1), RADIUS, atol=1e-6)
    assert math.isclose(float(np.abs(moved.normals - normals).max()), 0.0, abs_tol=1e-7) and moved.fused == 20


def test_outside_masks_is_the_visual_hull_of_the_masks_with_a_pixel_of_tolerance():
    import torch

    from decoupled_gaussian.restore.object import outside_masks

    cameras = ring(8, 48)
    masks = [torch.from_numpy(m) for m in sphere_masks(cameras, RADIUS)]
    d = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [0.6, 0.8, 0]])
    pixel = 1.1 * 1.0 / (0.5 * 48 / math.tan(math.radians(55) / 2))  # ≈ one pixel at the ball's distance
    pts = np.concatenate([CENTRE + 0.9 * RADIUS * d, CENTRE + (RADIUS + 0.3 * pixel) * d[:2],
                          CENTRE + (RADIUS + 4 * pixel) * d[:2]])
    got = outside_masks(torch.as_tensor(pts, dtype=torch.float32), cameras, masks, tolerance=1).numpy()
    np.testing.assert_array_equal(got, [False] * 4 + [False, False] + [True, True])
    strict = outside_masks(torch.as_tensor(pts, dtype=torch.float32), cameras, masks, tolerance=0).numpy()
    assert not strict[:4].any() and strict[6:].all()


@pytest.mark.parametrize("only_outside", [True, False])
def test_carving_prunes_faint_gaussians_only_where_a_mask_rejects_them(only_outside):
    """A faint Gaussian in the middle of the ball survives the prune (every view sees object there) unless
    the paper's rule (every faint one) is asked for; one far outside the masks goes either way."""
    import torch

    from decoupled_gaussian.gaussians import GaussianCloud
    from decoupled_gaussian.restore.config import DecoupleConfig
    from decoupled_gaussian.restore.object import carve_with_unce

    cameras = ring(6, 24)
    masks = [torch.from_numpy(m) for m in sphere_masks(cameras, RADIUS)]
    images = [m.float()[..., None].expand(-1, -1, 3) * torch.tensor([0.9, 0.7, 0.1]) for m in masks]
    g = np.random.default_rng(1)
    inside = CENTRE + 0.5 * RADIUS * g.uniform(-1, 1, (40, 3)) / math.sqrt(3)
    means = np.concatenate([inside, [CENTRE + [0, 0, 1.5 * RADIUS]], [CENTRE]])  # last two: outside, faint centre
    n = len(means)
    opacity = np.full(n, 0.5)
    opacity[-2:] = [0.06, 0.01]
    quats = torch.zeros(n, 4)
    quats[:, 0] = 1
    sh = torch.zeros(n, 1, 3)
    cloud = GaussianCloud(torch.as_tensor(means, dtype=torch.float32), quats, torch.full((n, 3), math.log(0.05)),
                          torch.logit(torch.as_tensor(opacity, dtype=torch.float32)), sh,
                          {"tag": torch.arange(n, dtype=torch.float32)})
    config = DecoupleConfig(sh_degree=0, prune_every=5, prune_outside_masks_only=only_outside)
    out = carve_with_unce(cloud, cameras, images, masks, config, iterations=20)
    tags = set(out.cloud.extras["tag"].long().tolist())
    assert n - 2 not in tags, "the Gaussian above the ball is outside every mask's hull and fades: pruned"
    assert (n - 1 in tags) == only_outside


@pytest.mark.parametrize("fraction", [1.0, 0.5])
def test_fit_to_silhouettes_moves_the_proxy_points_by_the_fraction_asked(fraction):
    """decouple.fit_to_silhouettes: proxy points fused 0.012 inside the ball move out by ``fraction`` of the
    offset their Poisson surface needs to match the ball's silhouettes (within one search step)."""
    from dataclasses import replace

    from decoupled_gaussian.restore.config import DecoupleConfig
    from decoupled_gaussian.restore.decouple import fit_to_silhouettes

    cameras = ring(12, 64) + ring(6, 64, height=-0.4)
    inset, step = 0.012, 0.002
    normals = np.random.default_rng(1).normal(size=(4000, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    proxy = ProxyPoints((CENTRE + (RADIUS - inset) * normals).astype(np.float32), normals.astype(np.float32),
                        np.zeros((4000, 3), np.float32), 4000)
    config = replace(DecoupleConfig(), poisson_depth=6, silhouette_offset_voxels=10, silhouette_offset_step=1,
                     silhouette_offset_fraction=fraction)
    moved, offset, ious = fit_to_silhouettes(proxy, step, cameras, sphere_masks(cameras, RADIUS), config)
    best = max(ious, key=ious.get)
    assert abs(best - inset) <= step + 1e-9 and offset == pytest.approx(fraction * best)
    radii = np.linalg.norm(moved.points - CENTRE, axis=1)
    np.testing.assert_allclose(radii, RADIUS - inset + fraction * best, atol=1e-6)


@pytest.mark.parametrize("bad", [-0.1, 1.5])
def test_an_offset_fraction_outside_zero_to_one_is_refused_naming_the_key(bad):
    from decoupled_gaussian.errors import UserError
    from decoupled_gaussian.restore.config import DecoupleConfig

    with pytest.raises(UserError, match="silhouette_offset_fraction"):
        DecoupleConfig(silhouette_offset_fraction=bad).validate()
