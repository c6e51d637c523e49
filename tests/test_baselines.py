"""The benchmark's baselines (paper §5.3) against analytic truth: spheres, open shells, a plane with a hole."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest
import torch

from decoupled_gaussian.bench.baselines import (
    GICFill,
    VRGSConfig,
    gic_object,
    hole_gaussians,
    scene_depth,
    shown_outside_regions,
    vrgs_scene,
)
from decoupled_gaussian.errors import UserError
from decoupled_gaussian.gaussians import GaussianCloud
from decoupled_gaussian.render.helpers import render_sh
from decoupled_gaussian.render.losses import psnr
from decoupled_gaussian.restore.inpaint import dilate_mask
from decoupled_gaussian.sh import rgb_to_sh0
from decoupled_gaussian.simulate.filling import (
    FILLED,
    Grid,
    PhysGaussianFill,
    box_grid,
    opacity_field,
    physgaussian_object,
    seen_along_all_axes,
)
from synthetic_objects import sphere_gaussians
from synthetic_restore import HOLE, ball_on_plane, plane

CENTRE = torch.tensor([0.1, -0.1, 0.22])
RADIUS = 0.22
VOLUME = 4 / 3 * math.pi * RADIUS**3
LEFT, RIGHT = (0.9, 0.1, 0.1), (0.1, 0.1, 0.9)


def sphere(n: int = 800, keep=None, shrink: float = 1.0) -> GaussianCloud:
    """Flat Gaussians on the sphere |x − CENTRE| = RADIUS, red where x < centre, blue elsewhere."""
    m, q, s = sphere_gaussians(n, CENTRE.numpy(), RADIUS)
    s = s * torch.tensor([shrink, shrink, 1.0])
    rgb = torch.where((m[:, :1] < CENTRE[0]), torch.tensor(LEFT), torch.tensor(RIGHT))
    c = GaussianCloud(m, q, torch.log(s), torch.full((n,), 3.0), rgb_to_sh0(rgb)[:, None, :])
    return c if keep is None else c.subset(keep(m))


def red_side(sh: torch.Tensor) -> torch.Tensor:
    return sh[:, 0, 0] > sh[:, 0, 2]


# --------------------------------------------------------------------------- field and rays


def test_opacity_field_matches_every_gaussian_at_every_cell():
    gen = torch.Generator().manual_seed(0)
    n = 6
    quats = torch.randn(n, 4, generator=gen)
    log_scales = torch.log(0.05 + 0.1 * torch.rand(n, 3, generator=gen))
    cloud = GaussianCloud(torch.rand(n, 3, generator=gen), quats, log_scales, torch.randn(n, generator=gen),
                          torch.zeros(n, 1, 3))
    grid = Grid(torch.tensor([-0.1, -0.2, 0.0]), 0.1, (12, 13, 11))
    field = opacity_field(cloud, grid, sigmas=100.0, min_scale_cells=0.3, budget=500)  # small chunks, no cut-off
    idx = torch.stack(torch.meshgrid(*(torch.arange(d) for d in grid.dims), indexing="ij"), -1).reshape(-1, 3)
    x = (grid.origin.double() + (idx.double() + 0.5) * 0.1).numpy()
    truth = np.zeros(len(x))
    for i in range(n):
        cov = cloud.covariances[i].double().numpy() + (0.3 * 0.1) ** 2 * np.eye(3)
        d = x - cloud.means[i].double().numpy()
        truth += float(cloud.opacities[i]) * np.exp(-0.5 * np.einsum("ki,ij,kj->k", d, np.linalg.inv(cov), d))
    np.testing.assert_allclose(field.reshape(-1).numpy(), truth, atol=1e-5)


def test_rays_see_a_closed_box_shell_all_round_and_an_open_one_not():
    shell = torch.zeros(9, 9, 9)
    shell[1:8, 1:8, 1:8] = 1.0
    shell[2:7, 2:7, 2:7] = 0.0
    inside = (shell < 0.5) & seen_along_all_axes(shell, 0.5)
    expected = torch.zeros(9, 9, 9, dtype=torch.bool)
    expected[2:7, 2:7, 2:7] = True
    assert torch.equal(inside, expected)
    shell[2:7, 2:7, 7] = 0.0  # open the top face
    assert not ((shell < 0.5) & seen_along_all_axes(shell, 0.5)).any()


# --------------------------------------------------------------------------- PhysGaussian


def test_physgaussian_fills_a_closed_sphere_with_inside_particles():
    obj = sphere()
    config = PhysGaussianFill(resolution=32)
    t0 = time.perf_counter()
    out = physgaussian_object(obj, config)
    wall = time.perf_counter() - t0
    flag = out.cloud.extras[FILLED] > 0.5
    assert torch.equal(flag[: len(obj)], torch.zeros(len(obj), dtype=torch.bool)) and flag[len(obj):].all()
    assert torch.allclose(out.cloud.means[: len(obj)], obj.means) and len(out.interior) == 0
    pts, cell = out.cloud.means[flag], box_grid(obj.means, 32).cell
    r = (pts - CENTRE).norm(dim=1)
    assert float(r.max()) < RADIUS
    volume = len(pts) * cell**3  # the field's shell is a few cells thick, the rest is filled
    assert 4 / 3 * math.pi * (RADIUS - 3 * cell) ** 3 < volume < VOLUME
    # appearance copied from the nearest surface Gaussian: the red half inside is red
    red = red_side(out.cloud.sh[flag])
    assert red[pts[:, 0] < CENTRE[0] - 2 * cell].all() and not red[pts[:, 0] > CENTRE[0] + 2 * cell].any()
    assert 0.5 * wall < out.seconds <= wall  # the fill's own time: 97 % of the call here, the input checks outside


def test_physgaussian_fill_can_be_simulation_only():
    obj = sphere(400)
    rendered = physgaussian_object(obj, PhysGaussianFill(resolution=24))
    hidden = physgaussian_object(obj, PhysGaussianFill(resolution=24, render_fill=False))
    assert len(hidden.cloud) == len(obj) and not (hidden.cloud.extras[FILLED] > 0).any()
    assert torch.allclose(hidden.interior, rendered.cloud.means[len(obj):])


def test_physgaussian_does_not_fill_an_open_bowl():
    closed = physgaussian_object(sphere(), PhysGaussianFill(resolution=32))
    bowl_obj = sphere(keep=lambda m: m[:, 2] < CENTRE[2])
    bowl = physgaussian_object(bowl_obj, PhysGaussianFill(resolution=32))
    n_closed = int((closed.cloud.extras[FILLED] > 0).sum())
    added = bowl.cloud.means[bowl.cloud.extras[FILLED] > 0.5]
    cell = box_grid(bowl_obj.means, 32).cell
    # all six rays see the bowl only in the few cells that its rim discs overhang
    assert len(added) < 0.005 * n_closed
    assert (added[:, 2] > CENTRE[2] - 3 * cell).all()


def test_fills_reject_an_empty_object_and_bad_settings():
    empty = sphere().subset(torch.zeros(800, dtype=torch.bool))
    with pytest.raises(UserError, match="empty"):
        physgaussian_object(empty)
    with pytest.raises(UserError, match="empty"):
        gic_object(empty)
    restored = sphere(50)
    restored.extras["interior"] = torch.zeros(50)
    with pytest.raises(UserError, match="'interior' flag"):
        physgaussian_object(restored)
    with pytest.raises(UserError, match="threshold"):
        physgaussian_object(sphere(50), PhysGaussianFill(threshold=0.0))
    with pytest.raises(UserError, match="interior_opacity"):
        gic_object(sphere(50), GICFill(interior_opacity=1.0))


# --------------------------------------------------------------------------- GIC


def test_gic_continuum_reproduces_the_sphere_volume():
    obj = sphere()
    config = GICFill(coarse_resolution=8, levels=3)
    out = gic_object(obj, config)
    cell = box_grid(obj.means, 8).cell / 4
    volume = (len(out.cloud) + len(out.interior)) * cell**3
    assert abs(volume - VOLUME) < 4 * math.pi * RADIUS**2 * 2 * cell  # within a two-cell shell
    # surface particles: isotropic, half a cell, on the sphere, coloured by their side
    r = (out.cloud.means - CENTRE).norm(dim=1)
    assert (r - RADIUS).abs().max() < 2.5 * cell
    torch.testing.assert_close(out.cloud.scales, torch.full_like(out.cloud.scales, cell / 2))
    red = red_side(out.cloud.sh)
    x = out.cloud.means[:, 0]
    assert red[x < CENTRE[0] - 2 * cell].all() and not red[x > CENTRE[0] + 2 * cell].any()
    # interior particles: simulation only, strictly inside
    assert len(out.interior) > len(out.cloud)
    assert float((out.interior - CENTRE).norm(dim=1).max()) < RADIUS + cell
    assert not (out.cloud.extras[FILLED] > 0).any()


def test_gic_interior_with_opacity_renders_with_zero_colour():
    out = gic_object(sphere(400), GICFill(coarse_resolution=6, levels=3, interior_opacity=0.3))
    flag = out.cloud.extras[FILLED] > 0.5
    assert len(out.interior) == 0 and flag.sum() > (~flag).sum()
    torch.testing.assert_close(out.cloud.opacities[flag], torch.full((int(flag.sum()),), 0.3))
    assert (out.cloud.sh[flag] == 0).all()


def test_gic_coarse_levels_close_a_gappy_shell_that_the_fine_grid_alone_leaks():
    obj = sphere(200, shrink=0.5)  # discs half as wide: gaps between them at the fine grid
    fine_only = gic_object(obj, GICFill(coarse_resolution=32, levels=1))
    coarse_to_fine = gic_object(obj, GICFill(coarse_resolution=8, levels=3))
    cell = box_grid(obj.means, 32).cell

    def volume(o):
        return (len(o.cloud) + len(o.interior)) * cell**3

    assert volume(fine_only) < 0.3 * VOLUME
    assert abs(volume(coarse_to_fine) - VOLUME) < 0.2 * VOLUME


# --------------------------------------------------------------------------- VR-GS


class TruthInpainter:
    """Inpaints each view, in order, with the intact plane's render: the ideal 2D inpainter."""

    name = "truth"

    def __init__(self, truths: list[torch.Tensor]):
        self.truths = list(truths)

    def inpaint(self, image: np.ndarray, mask: np.ndarray) -> np.ndarray:
        return np.where(mask[..., None], self.truths.pop(0).numpy(), image)


@pytest.fixture(scope="module")
def layout():
    return ball_on_plane(views=6, res=32)


def _hole_psnr(cloud: GaussianCloud, s) -> float:
    vals = []
    for cam, truth, m in zip(s.cameras, s.scene_images, s.masks):
        img = render_sh(cloud.means, cloud.quats, cloud.scales, cloud.opacities, cloud.sh, cam)[0].clamp(0, 1)
        vals.append(psnr(img, truth, torch.from_numpy(m)))
    return float(np.mean(vals))


def test_vrgs_new_gaussians_start_on_the_plane_inside_the_hole(layout):
    s = layout
    new = hole_gaussians(s.scene, s.obj, s.cameras, s.scene_images, s.masks, VRGSConfig())
    assert len(new) > 10
    assert float(new.means[:, 2].abs().max()) < 0.02  # the plane z = 0, from inpainted depth alone
    assert float(torch.hypot(new.means[:, 0], new.means[:, 1]).max()) < HOLE + 0.05


def test_vrgs_hole_through_which_a_lower_floor_shows_is_filled_at_the_table_height(layout):
    s = layout
    floor = plane()
    floor.means[:, 2] -= 0.3
    table = GaussianCloud.concat([s.scene, floor])
    assert len(hole_gaussians(table, s.obj, s.cameras, s.scene_images, s.masks, VRGSConfig())) == 0
    new = hole_gaussians(table, s.obj, s.cameras, s.scene_images, s.masks, VRGSConfig(see_through=True))
    assert len(new) > 10 and float(new.means[:, 2].abs().max()) < 0.02


def test_vrgs_carving_drops_points_another_view_shows_in_front_of_the_scene(layout):
    s = layout
    config = VRGSConfig()
    depths = [scene_depth(s.full_scene, cam, config) for cam in s.cameras]
    regions = [dilate_mask(m, 5) for m in s.masks]  # 21 px would cover these 32 px views
    points = np.array([[0.0, 0.0, 0.0],  # under the ball: inside its mask in every view
                       [0.6, 0.6, 0.3],  # above the plane, away from the ball: in front of it in some view
                       [0.3, 0.3, 0.1],  # a floater just beside the ball
                       [0.5, -0.5, -0.2]])  # under the plane: hidden by it wherever it is outside the masks
    shown = shown_outside_regions(points, s.cameras, depths, regions, config.depth_tolerance)
    assert shown.tolist() == [False, True, True, False]


def test_vrgs_fits_every_attribute_and_fills_the_hole(layout):
    s = layout
    config = VRGSConfig(iterations=40)
    start = hole_gaussians(s.scene, s.obj, s.cameras, s.scene_images, s.masks, config)
    t0 = time.perf_counter()
    restored, seconds = vrgs_scene(s.scene, s.obj, s.cameras, s.images, s.masks, config, seed=0,
                                   inpainter=TruthInpainter(s.scene_images))
    wall = time.perf_counter() - t0
    assert 0.5 * wall < seconds <= wall  # the restore's own time: all of the call but its input checks
    assert len(restored) == len(s.scene) + len(start)
    torch.testing.assert_close(restored.means[: len(s.scene)], s.scene.means)
    new = restored.subset(torch.arange(len(s.scene), len(restored)))
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh"):
        assert not torch.allclose(getattr(new, name), getattr(start, name)), f"{name} was not optimised"
    initial = GaussianCloud.concat([s.scene.without_extras(), start])
    raw, initial, fitted = (_hole_psnr(c, s) for c in (s.scene, initial, restored))
    assert fitted > raw + 10 and fitted > initial + 1
    assert float(new.means[:, 2].abs().quantile(0.9)) < 0.03  # the fit keeps them near the plane's height


def test_vrgs_checks_its_inputs(layout):
    s = layout
    with pytest.raises(UserError, match="one image and one mask per camera"):
        vrgs_scene(s.scene, s.obj, s.cameras, s.images[:-1], s.masks)
    with pytest.raises(UserError, match="inpainter"):
        vrgs_scene(s.scene, s.obj, s.cameras, s.images, s.masks, VRGSConfig(inpainter="paint"))
    with pytest.raises(UserError, match="init_opacity"):
        vrgs_scene(s.scene, s.obj, s.cameras, s.images, s.masks, VRGSConfig(init_opacity=1.0))
    with pytest.raises(UserError, match="scene cloud is empty"):
        vrgs_scene(s.scene.subset(torch.zeros(len(s.scene), dtype=torch.bool)), s.obj, s.cameras, s.images, s.masks)
