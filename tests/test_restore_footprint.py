"""The support plane under the object: its footprint, and the patch it gives where Poisson alone cannot.

The hard case is the bonsai's: the object covers most of a small table top, so the visible top is a narrow
ring whose outer edge bends down into the table's sides. Poisson alone then closes the table over the object
or through it; with the plane points over the footprint the patch is the flat disc the object stood on.
"""
from __future__ import annotations

import importlib

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from decoupled_gaussian.cameras import Camera, look_at
from decoupled_gaussian.gaussians import GaussianCloud
from decoupled_gaussian.restore.config import DecoupleConfig
from decoupled_gaussian.restore.footprint import object_footprint, support_pixels
from decoupled_gaussian.restore.inpaint import TeleaInpainter, dilate_mask
from decoupled_gaussian.restore.poisson import Grid
from decoupled_gaussian.restore.proxy import centre_points, object_box
from decoupled_gaussian.restore.scene_texture import inpaint_views
from decoupled_gaussian.sh import rgb_to_sh0, sh0_to_rgb
from synthetic_restore import HOLE, RADIUS, _render, ball, flat_cloud, plane, ring

decouple_module = importlib.import_module("decoupled_gaussian.restore.decouple")


def _tilted_frame(seed: int = 3):
    """A random rotation and offset, so that nothing relies on the plane being z = 0."""
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q)), np.array([0.4, -1.2, 2.5])


def test_footprint_of_a_standing_cylinder_is_its_disc_grown_by_two_cells():
    R, t = _tilted_frame()
    rng = np.random.default_rng(0)
    a, z = rng.uniform(0, 2 * np.pi, 4000), rng.uniform(0, 0.5, 4000)
    local = np.c_[0.3 * np.cos(a), 0.3 * np.sin(a), z]
    points = local @ R.T + t
    normal = R[:, 2]
    cell = 0.01
    f = object_footprint(points, normal, -float(normal @ t), cell)
    assert f is not None
    area = f.mask.sum() * cell**2
    assert area == pytest.approx(np.pi * (0.3 + 2 * cell) ** 2, rel=0.04)
    q, n = f.points()
    np.testing.assert_allclose(f.heights(q), 0, atol=1e-9)  # on the plane
    np.testing.assert_allclose(n, np.tile(normal, (len(q), 1)))
    assert np.hypot(*((q - t) @ R[:, :2]).T).max() < 0.3 + 3 * cell
    probes = np.array([[0, 0, 0], [0, 0, 0.2], [0.45, 0, 0], [0.2, 0.1, -0.01]]) @ R.T + t
    assert f.covers(probes).tolist() == [True, False, False, True]


def test_no_footprint_for_an_object_off_the_plane():
    rng = np.random.default_rng(1)
    points = rng.uniform([-0.2, -0.2, 0.3], [0.2, 0.2, 0.8], (2000, 3))  # 0.3 above z = 0, 0.5 tall
    assert object_footprint(points, np.array([0, 0, 1.0]), 0.0, 0.01) is None
    assert object_footprint(points - [0, 0, 0.3], np.array([0, 0, 1.0]), 0.0, 0.01) is not None


def _small_table(top: float, step: float = 0.02, depth: float = 0.6):
    """A table top of radius ``top`` with the ball's hole, and its sides going down ``depth``."""
    u = np.arange(-top, top + 1e-9, step)
    x, y = np.meshgrid(u, u)
    r = np.hypot(x, y)
    keep = (r <= top) & (r >= HOLE)
    top_pts = np.c_[x[keep], y[keep], np.zeros(keep.sum())]
    a, z = np.meshgrid(np.arange(0, 2 * np.pi, step / top), np.arange(-depth, 0, step))
    side = np.c_[top * np.cos(a.ravel()), top * np.sin(a.ravel()), z.ravel()]
    points = np.r_[top_pts, side]
    normals = np.r_[np.tile([0, 0, 1.0], (len(top_pts), 1)), np.c_[side[:, :2] / top, np.zeros(len(side))]]
    return flat_cloud(points, normals, np.tile([0.5, 0.3, 0.6], (len(points), 1)), step)


def _patch(scene, with_plane: bool):
    config = DecoupleConfig(poisson_depth=6)
    obj = ball()
    box = object_box(obj)
    proxy = centre_points(obj, obj.extras["normals"])
    w_o = decouple_module.object_field(proxy, config)
    selection = decouple_module.select_scene_inputs(scene, box, w_o, [], [], config)
    grid = Grid.around(*box, 2**config.poisson_depth, config.scene_grid_scale)
    footprint = object_footprint(proxy.points, np.array([0, 0, 1.0]), 0.0, grid.cell) if with_plane else None
    w_s = decouple_module.scene_field(scene, [], selection, grid, config, footprint)
    fields = decouple_module.joint_fields(w_s, w_o, config)
    patch = decouple_module.patch_under_object(fields, grid, proxy.points, scene, config, footprint)
    return patch.vertices[patch.faces].mean(1), grid.cell


def _hole_samples() -> np.ndarray:
    u = np.linspace(-HOLE, HOLE, 21)
    x, y = np.meshgrid(u, u)
    keep = np.hypot(x, y).ravel() < HOLE
    return np.c_[x.ravel()[keep], y.ravel()[keep], np.zeros(keep.sum())]


def _fills_the_hole_flat(centres: np.ndarray, cell: float) -> bool:
    near_plane = centres[np.abs(centres[:, 2]) < 0.5 * cell]
    if len(near_plane) == 0:
        return False
    d, _ = cKDTree(near_plane).query(_hole_samples())
    return bool(d.max() < 2 * cell)


def test_the_plane_fills_the_hole_in_a_narrow_table_top():
    scene = _small_table(top=HOLE + 0.1)
    centres, cell = _patch(scene, with_plane=True)
    assert _fills_the_hole_flat(centres, cell)
    assert np.abs(centres[:, 2]).max() < 1e-6  # the disc on the plane: nothing of the sides, nothing over the ball
    assert np.hypot(centres[:, 0], centres[:, 1]).max() < RADIUS + 4 * cell
    # Poisson alone on the same inputs does not: the patch arches over the ball instead
    centres, cell = _patch(scene, with_plane=False)
    assert not _fills_the_hole_flat(centres, cell)
    assert centres[:, 2].max() > RADIUS


def test_the_patch_replaces_what_lay_hidden_under_the_object_in_the_ring_s_median_colour():
    """A knitted table top (light and dark Gaussians alternating) with dark, never-seen Gaussians where the ball
    stands: those go from the restored scene, the rest of the top and its sides stay, and the patch over the
    footprint is one colour, the ring's median, not its nearest ring Gaussian's light or dark."""
    table = _small_table(top=HOLE + 0.25)
    pts = table.means.numpy()
    light, dark = torch.tensor([0.6, 0.4, 0.7]), torch.tensor([0.2, 0.05, 0.25])
    knit = (np.round(pts[:, 0] / 0.02) + np.round(pts[:, 1] / 0.02)) % 2 == 0
    table.sh[:, 0] = rgb_to_sh0(torch.where(torch.from_numpy(knit)[:, None], light, dark))
    u = np.arange(-HOLE, HOLE, 0.03)
    x, y = np.meshgrid(u, u)
    under = np.c_[x.ravel(), y.ravel(), np.zeros(x.size)][np.hypot(x, y).ravel() < HOLE - 0.03]
    hidden_cloth = flat_cloud(under, np.tile([0, 0, 1.0], (len(under), 1)), np.full((len(under), 3), 0.02), 0.03)
    scene = GaussianCloud.concat([hidden_cloth.without_extras(), table.without_extras()])
    config = DecoupleConfig(poisson_depth=6)
    obj = ball()
    box, proxy = object_box(obj), centre_points(obj, obj.extras["normals"])
    grid = Grid.around(*box, 2**config.poisson_depth, config.scene_grid_scale)
    footprint = object_footprint(proxy.points, np.array([0, 0, 1.0]), 0.0, grid.cell)
    hidden = decouple_module.hidden_under_object(scene, footprint)
    assert hidden[: len(under)].all()
    top = scene.means.numpy()[len(under):]
    reach = np.hypot(*footprint.onto_plane(proxy.points)[:, :2].T).max() + 3 * grid.cell
    assert not hidden[len(under):][(np.hypot(top[:, 0], top[:, 1]) > reach) | (top[:, 2] < -0.1)].any()
    assert decouple_module.hidden_under_object(scene, None).sum() == 0

    kept = scene.subset(torch.from_numpy(~hidden))
    w_o = decouple_module.object_field(proxy, config)
    selection = decouple_module.select_scene_inputs(kept, box, w_o, [], [], config)
    w_s = decouple_module.scene_field(kept, [], selection, grid, config, footprint)
    patch = decouple_module.patch_under_object(decouple_module.joint_fields(w_s, w_o, config), grid, proxy.points,
                                               kept, config, footprint).gaussians
    ring = footprint.ring(kept.means.numpy(), config.support_reach)
    median = sh0_to_rgb(kept.sh[torch.from_numpy(ring), 0].median(dim=0).values)
    colours = sh0_to_rgb(patch.sh[:, 0])
    assert torch.allclose(colours, median.expand_as(colours), atol=1e-6)
    assert (median - dark).abs().max() < 1e-6 or (median - light).abs().max() < 1e-6  # a colour of the knit
    np.testing.assert_allclose(patch.opacities.numpy(), config.patch_opacity, rtol=1e-5)


def _sphere_silhouette(cam, centre: np.ndarray, radius: float) -> np.ndarray:
    """``[H, W]`` bool: pixels whose ray passes within ``radius`` of ``centre`` (analytic)."""
    v, u = np.mgrid[0 : cam.height, 0 : cam.width]
    rays = cam.backproject(u, v, np.ones(u.shape)) - cam.center
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    to_centre = centre - cam.center
    return np.linalg.norm(to_centre) ** 2 - (rays @ to_centre) ** 2 <= radius**2


def test_leftovers_are_scene_gaussians_inside_both_the_objects_surface_and_the_masks_hull():
    """The object's Poisson surface (the ball) closed over more than the views show as object (a sphere of half
    its radius, as the fox's strays stretched its surface over the wall): scene Gaussians deep inside the true
    object are leftovers, those inside the surface that the views show beside the object are scene."""
    config = DecoupleConfig(poisson_depth=6)
    obj = ball()
    w_o = decouple_module.object_field(centre_points(obj, obj.extras["normals"]), config)
    centre = np.array([0.0, 0.0, RADIUS])
    cameras = ring(12, 64)
    masks = [_sphere_silhouette(cam, centre, 0.5 * RADIUS) for cam in cameras]
    a = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    deep = centre + 0.2 * RADIUS * np.c_[np.cos(a), np.sin(a), np.zeros(8)]
    beside = centre + 0.85 * RADIUS * np.c_[np.cos(a), np.sin(a), np.zeros(8)]
    probes = flat_cloud(np.r_[deep, beside], np.tile([0, 0, 1.0], (16, 1)), np.full((16, 3), 0.5), 0.01)
    scene = GaussianCloud.concat([probes, plane(hole=HOLE)])
    selection = decouple_module.select_scene_inputs(scene, object_box(obj), w_o, cameras, masks, config)
    assert selection.leftovers[:16].tolist() == [True] * 8 + [False] * 8
    assert selection.inputs[:16].tolist() == [False] * 8 + [True] * 8
    # without views, the surface alone decides: all sixteen lie inside it
    alone = decouple_module.select_scene_inputs(scene, object_box(obj), w_o, [], [], config)
    assert alone.leftovers[:16].all()


def _disc(radius: float, step: float, rgb) -> GaussianCloud:
    u = np.arange(-radius, radius + 1e-9, step)
    x, y = np.meshgrid(u, u)
    p = np.c_[x.ravel(), y.ravel(), np.zeros(x.size)]
    p = p[np.hypot(p[:, 0], p[:, 1]) <= radius]
    return flat_cloud(p, np.tile([0, 0, 1.0], (len(p), 1)), np.tile(rgb, (len(p), 1)), 1.2 * step)


def _wall(y: float, step: float, rgb) -> GaussianCloud:
    u, z = np.arange(-2, 2 + 1e-9, step), np.arange(-1.5, 2 + 1e-9, step)
    x, zz = np.meshgrid(u, z)
    p = np.c_[x.ravel(), np.full(x.size, y), zz.ravel()]
    return flat_cloud(p, np.tile([0, -1.0, 0], (len(p), 1)), np.tile(rgb, (len(p), 1)), 1.2 * step)


def test_inpainting_on_a_small_table_is_seeded_from_the_table_alone():
    """The bonsai's case: the object covers most of a small table top, and the dilated mask reaches over the
    table's far edge onto the wall behind. Telea over the whole border fills the hidden table with the wall's
    colour; seeded from the table's own pixels it stays table-coloured, and only table pixels carry loss."""
    table_rgb, wall_rgb = np.array([0.45, 0.2, 0.5]), np.array([0.1, 0.6, 0.9])
    table, wall, obj = _disc(0.45, 0.02, table_rgb), _wall(1.0, 0.04, wall_rgb), ball()
    res = 128
    f = 0.5 * res / np.tan(np.radians(25))
    cam = Camera("c", f, f, res / 2, res / 2, res, res, look_at([0, -1.6, 0.9], [0, 0, 0.2], [0, 0, 1]))

    def render(c: GaussianCloud, colors: torch.Tensor) -> torch.Tensor:
        return _render(c, cam, colors)[0]

    scene = GaussianCloud.concat([table.without_extras(), wall.without_extras()])
    layout = GaussianCloud.concat([obj.without_extras(), scene])
    scene_colors = torch.from_numpy(np.r_[np.tile(table_rgb, (len(table), 1)),
                                          np.tile(wall_rgb, (len(wall), 1))]).float()
    image = render(layout, torch.cat([torch.tensor([[1.0, 0.0, 0.0]]).expand(len(obj), 3), scene_colors]))
    truth = render(scene, scene_colors).numpy()  # the scene without the object
    mask = render(obj, torch.ones(len(obj), 1))[..., 0].numpy() > 0.5
    # which surface each restored pixel shows: the table (1) or the wall (0)
    on_table = render(scene, torch.cat([torch.ones(len(table), 1), torch.zeros(len(wall), 1)]))[..., 0].numpy() > 0.5
    hole = dilate_mask(mask, 21)
    assert (hole & ~on_table).sum() > 100  # the dilated mask does reach the wall in this view

    footprint = object_footprint(obj.means.numpy(), np.array([0, 0, 1.0]), 0.0, 0.02)
    pixels = support_pixels(scene, layout, [cam], footprint, reach=3.0)
    support, photographed = pixels.restored[0], pixels.photographed[0]
    assert (support & ~on_table).sum() == 0 and support[on_table].mean() > 0.95
    # the ball is not support, but where its foot meets the table, within the band
    assert (photographed & mask).sum() < 0.02 * mask.sum() and photographed[on_table & ~mask].mean() > 0.95

    seeded = inpaint_views([image], [mask], TeleaInpainter(), 21, pixels)
    plain = inpaint_views([image], [mask], TeleaInpainter(), 21)
    loss = seeded.masks[0].numpy()
    np.testing.assert_array_equal(loss, hole & support)
    hidden_table = hole & on_table
    green = [v.images[0].numpy()[hidden_table, 1] for v in (seeded, plain)]  # table 0.2, wall 0.6
    green_truth = truth[hidden_table, 1]
    # no hidden table pixel is more wall-coloured than the true scene's own rim, where the table thins out
    assert green[0].max() <= green_truth.max() and np.abs(green[0] - green_truth).mean() < 0.03
    assert green[1].max() > 0.5 and np.abs(green[1] - green_truth).mean() > 0.04  # the fault this replaces

    # a click mask that misses the ball's left part (as the bonsai's missed parts of its stand): those pixels beside
    # the dilated mask show the table once restored but the ball in the photo, and must not seed the fill with red
    cols = np.nonzero(mask.any(0))[0]
    partial = mask.copy()
    partial[:, : cols[0] + int(0.45 * (cols[-1] - cols[0]))] = False
    missed = mask & ~dilate_mask(partial, 21)
    assert missed.sum() > 50
    filled = inpaint_views([image], [partial], TeleaInpainter(), 21, pixels).images[0].numpy()
    unchecked = inpaint_views([image], [partial], TeleaInpainter(), 21,
                              type(pixels)(pixels.restored, pixels.restored)).images[0].numpy()
    region = dilate_mask(partial, 21) & on_table
    red = [np.quantile(np.abs(f[region, 0] - truth[region, 0]), 0.9) for f in (filled, unchecked)]
    assert red[0] < 0.15 and red[1] > 0.4, red  # 0.11 against 0.54: the rest is the table's translucent rim
