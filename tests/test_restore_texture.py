"""UNCE carving, isometric object Gaussians, inpainting and the patch texture initialisation."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from decoupled_gaussian import log
from decoupled_gaussian.errors import UserError
from decoupled_gaussian.render.helpers import camera_tensors
from decoupled_gaussian.render.rasterize import rasterize
from decoupled_gaussian.restore.config import DecoupleConfig
from decoupled_gaussian.restore.inpaint import TeleaInpainter, dilate_mask, make_inpainter
from decoupled_gaussian.restore.object import (
    blend_colors,
    carve_with_unce,
    carving_mask,
    isometric_gaussians,
    unce,
)
from decoupled_gaussian.restore.scene_texture import texture_from_nearest
from decoupled_gaussian.sh import sh0_to_rgb
from synthetic_restore import RADIUS, ball_on_plane, plane


def test_unce_is_the_unilateral_cross_entropy_and_ignores_object_pixels():
    alpha = torch.tensor([[0.2, 0.7], [0.0, 0.5]], requires_grad=True)
    mask = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    value = unce(alpha, mask)
    assert float(value) == pytest.approx(-math.log(1 - 0.7) - math.log(1.0), rel=1e-6)
    value.backward()
    assert alpha.grad[0, 0] == 0 and alpha.grad[1, 1] == 0  # inside the mask: no push either way
    assert float(alpha.grad[0, 1]) == pytest.approx(1 / (1 - 0.7), rel=1e-5)


def test_carving_mask_adds_missed_parts_of_the_projection_but_not_its_rim_band():
    mask = np.zeros((20, 20), bool)
    mask[5:15, 5:15] = True
    projected = np.zeros_like(mask)
    projected[4:16, 4:16] = True          # the projection one pixel fat all round: blur, not a missed part
    projected[7:11, 15:20] = True         # a 4x5 part the mask misses (a beak), touching the mask
    got = carving_mask(mask, projected, 3)
    beak = np.zeros_like(mask)
    beak[7:11, 15:20] = True
    assert np.array_equal(got, mask | beak)
    assert np.array_equal(carving_mask(mask, projected, 1), mask | projected)
    assert not carving_mask(np.zeros_like(mask), np.zeros_like(mask), 3).any()


def test_isometric_gaussians_follow_the_paper():
    cfg = DecoupleConfig(sh_degree=2)
    surf = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]], np.float32)
    cols = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1.0]], np.float32)
    inner = np.array([[0.01, 0, 0], [0.3, 0.3, 0]], np.float32)
    g = isometric_gaussians(surf, cols, inner, cell=0.2, config=cfg)
    assert len(g) == 5 and g.sh.shape[1] == 9 and (g.sh[:, 1:] == 0).all()
    np.testing.assert_allclose(g.scales.numpy(), 0.2 * (3 / (4 * math.pi)) ** (1 / 3), rtol=1e-6)
    np.testing.assert_allclose(g.opacities.numpy(), 0.1, rtol=1e-5)
    rgb = sh0_to_rgb(g.sh[:, 0])
    np.testing.assert_allclose(rgb[:3].numpy(), cols, atol=1e-6)
    # an interior point next to the red proxy is mostly red; colours are convex blends of the 3
    assert rgb[3, 0] > 0.5 and rgb[3, 0] > rgb[3, 1]
    np.testing.assert_allclose(rgb[3:].sum(1).numpy(), 1.0, atol=1e-5)
    assert g.extras["interior"].tolist() == [0, 0, 0, 1, 1]
    # equal distances give equal weights
    np.testing.assert_allclose(blend_colors(np.array([[0.5, 0.5, 0.0]]), surf[1:], cols[1:], 2), [[0, 0.5, 0.5]],
                               atol=1e-9)


def _outside_alpha(cloud, cams, masks) -> float:
    total = 0.0
    for cam, m in zip(cams, masks):
        viewmat, K, w, h = camera_tensors(cam)
        with torch.no_grad():
            _, alpha, _ = rasterize(cloud.means, cloud.quats, cloud.scales, cloud.opacities,
                                    torch.ones(len(cloud), 1), viewmat, K, w, h)
        total += float((alpha[..., 0] * torch.from_numpy(~m).float()).sum())
    return total / len(cams)


def test_unce_lowers_the_opacity_that_renders_outside_the_masks():
    log.set_quiet(True)
    s = ball_on_plane(views=4, res=32)
    # an over-expanded object, as Poisson smoothness leaves it: a ball 1.4x too large
    step = 0.06
    g = np.arange(-1.4 * RADIUS, 1.4 * RADIUS + 1e-9, step)
    pts = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3) + [0, 0, RADIUS]
    pts = pts[np.linalg.norm(pts - [0, 0, RADIUS], axis=1) < 1.4 * RADIUS].astype(np.float32)
    cfg = DecoupleConfig(prune_every=10_000, sh_degree=0)
    cloud = isometric_gaussians(pts, np.full((len(pts), 3), 0.5, np.float32), np.zeros((0, 3), np.float32), step, cfg)
    masks = [torch.from_numpy(m) for m in s.masks]
    # the random backgrounds alone carve a little; UNCE (the paper's weight, and 10x) carves more
    out = {w: _outside_alpha(carve_with_unce(cloud, s.cameras, s.images, masks, cfg, iterations=30,
                                             unce_weight=w).cloud, s.cameras, s.masks)
           for w in (0.0, 1e-4, 1e-3)}
    assert out[1e-3] < out[1e-4] < out[0.0] < _outside_alpha(cloud, s.cameras, s.masks)
    assert out[1e-3] < 0.92 * out[0.0]
    # pruning: with σ ≤ 0.05 removed every few steps, the carved Gaussians go
    cfg_p = DecoupleConfig(prune_every=4, sh_degree=0, lr_opacity=0.2, prune_outside_masks_only=False)  # paper's rule
    pruned = carve_with_unce(cloud, s.cameras, s.images, masks, cfg_p, iterations=8, unce_weight=1e-3)
    assert pruned.pruned > 0 and len(pruned.cloud) == len(cloud) - pruned.pruned
    assert (pruned.cloud.opacities > 0.05).all()  # 8 steps: the last prune ran after the last update


def test_telea_fills_a_smooth_image_and_dilation_is_square():
    y, x = np.mgrid[0:40, 0:40] / 40.0
    img = np.stack([x, y, 0.5 * np.ones_like(x)], -1).astype(np.float32)
    mask = np.zeros((40, 40), bool)
    mask[15:25, 15:25] = True
    out = TeleaInpainter(3).inpaint(np.where(mask[..., None], 0.0, img), mask)
    err = np.abs(out[mask] - img[mask])
    assert err.mean() < 0.04 and err.max() < 0.12  # a linear ramp: Telea blends the border it marches in from
    np.testing.assert_array_equal(out[~mask], (np.round(img[~mask] * 255) / 255).astype(np.float32))
    dot = np.zeros((40, 40), bool)
    dot[20, 20] = True
    d = dilate_mask(dot, 21)
    assert d.sum() == 21 * 21 and d[10, 10] and d[30, 30] and not d[9, 20]


def test_lama_without_its_checkpoint_fails_naming_the_flag(tmp_path):
    with pytest.raises(UserError, match="--lama-checkpoint"):
        make_inpainter("lama", str(tmp_path / "big-lama.pt"))
    with pytest.raises(UserError, match="--lama-checkpoint"):
        make_inpainter("lama", None)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a model")
    with pytest.raises(UserError, match="TorchScript"):
        make_inpainter("lama", str(bad))


def test_patch_texture_comes_from_the_nearest_scene_gaussian():
    from decoupled_gaussian.restore.mesh2gaussians import mesh_to_gaussians

    scene = plane(cells=10)
    v = np.array([[0.05, 0.05, 0], [0.15, 0.05, 0], [0.05, 0.15, 0],
                  [-0.55, -0.55, 0], [-0.45, -0.55, 0], [-0.55, -0.45, 0.0]])
    patch = texture_from_nearest(mesh_to_gaussians(v, np.array([[0, 1, 2], [3, 4, 5]]), sh_degree=3), scene)
    d = torch.cdist(patch.means, scene.means)
    j = d.argmin(1)
    torch.testing.assert_close(patch.opacity_logits, scene.opacity_logits[j])
    torch.testing.assert_close(patch.sh[:, :1], scene.sh[j, :1])
    assert patch.sh.shape[1] == 16 and (patch.sh[:, 1:] == 0).all()
    opaque = texture_from_nearest(mesh_to_gaussians(v, np.array([[0, 1, 2], [3, 4, 5]]), sh_degree=3), scene, 0.99)
    torch.testing.assert_close(opaque.opacities, torch.full((2,), 0.99))
    torch.testing.assert_close(opaque.sh, patch.sh)
