"""The carving's visibility pass and hold-out (issue 22, item 4): what no view shows is not fitted and not changed."""
from __future__ import annotations

import math

import numpy as np
import torch

from decoupled_gaussian import log
from decoupled_gaussian.gaussians import GaussianCloud
from decoupled_gaussian.render import reference
from decoupled_gaussian.render.helpers import camera_tensors
from decoupled_gaussian.restore import object as object_module
from decoupled_gaussian.restore.config import DecoupleConfig
from decoupled_gaussian.restore.object import carve_with_unce, visibility_weights
from decoupled_gaussian.restore.texture import TextureParams
from synthetic_restore import RADIUS, _render, ball, ring

CENTRE = torch.tensor([0.0, 0.0, RADIUS])


def logit(p: float) -> float:
    return math.log(p / (1 - p))


def shell(layers: int, opacity: float) -> GaussianCloud:
    """Concentric spheres of flat Gaussians around the ball's centre, each 3 % smaller than the last."""
    parts = []
    for k in range(layers):
        b = ball(n=1600, cap_z=-1.0)
        f = 1 - 0.03 * k
        parts.append(GaussianCloud((b.means - CENTRE) * f + CENTRE, b.quats, b.log_scales + math.log(f),
                                   torch.full((len(b),), logit(opacity)), b.sh, {}))
    return GaussianCloud.concat(parts)


def isotropic(points, scale: float, opacity: float, rgb=(0.3, 0.6, 0.2)) -> GaussianCloud:
    n = len(points)
    quats = torch.zeros(n, 4)
    quats[:, 0] = 1
    sh = torch.zeros(n, 1, 3)
    sh[:, 0] = (torch.tensor(rgb) - 0.5) / 0.28209479177387814
    return GaussianCloud(torch.as_tensor(np.asarray(points), dtype=torch.float32), quats,
                         torch.full((n, 3), math.log(scale)), torch.full((n,), logit(opacity)), sh, {})


def views(cloud: GaussianCloud, cams, rgb=(0.8, 0.3, 0.2)):
    """Training images of ``cloud`` in one colour, and its alpha > 0.5 as the masks."""
    colors = torch.tensor(rgb).expand(len(cloud), 3).contiguous()
    renders = [_render(cloud, cam, colors) for cam in cams]
    return [img.clamp(0, 1) for img, _ in renders], [a[..., 0] > 0.5 for _, a in renders]


def test_visibility_weights_are_the_summed_blending_weights_of_the_reference_renderer():
    gen = torch.Generator().manual_seed(3)
    n = 40
    means = CENTRE + 0.25 * (torch.rand(n, 3, generator=gen) - 0.5)
    means[0] = torch.tensor([0.0, 0.0, 5.0])  # above every camera of the ring: behind them, never drawn
    quats = torch.randn(n, 4, generator=gen)
    log_scales = torch.log(0.01 + 0.05 * torch.rand(n, 3, generator=gen))
    logits = torch.logit(0.05 + 0.9 * torch.rand(n, generator=gen))
    cloud = GaussianCloud(means, quats, log_scales, logits, torch.zeros(n, 1, 3), {})
    cams = ring(3, 32)
    got = visibility_weights(cloud, cams)
    # truth: the dense float64 twin with colours the identity, so channel i of its image is Gaussian i's weight
    expected = torch.zeros(n, dtype=torch.float64)
    for cam in cams:
        viewmat, K, w, h = camera_tensors(cam)
        image, _, _ = reference.rasterize(cloud.means.double(), cloud.quats.double(), cloud.scales.double(),
                                          cloud.opacities.double(), torch.eye(n, dtype=torch.float64),
                                          viewmat.double(), K.double(), w, h)
        expected = torch.maximum(expected, image.sum((0, 1)))
    assert got[0] == 0 and expected[0] == 0
    assert (expected[1:] > 0).sum() > 30  # most are seen, several partly behind others
    np.testing.assert_allclose(got.numpy(), expected.numpy(), rtol=2e-4, atol=1e-6)


def test_a_gaussian_inside_the_shell_is_held_out_and_unchanged_one_outside_is_fitted():
    log.set_quiet(True)
    cams = ring(4, 32)
    cover = shell(1, 0.6)
    # a faint one just inside the shell (blended a little, below 1/255 in total) and one beside the ball
    probes = isotropic([[0.0, 0.0, RADIUS], [0.5, 0.0, RADIUS]], 0.03, 0.1)
    cloud = GaussianCloud.concat([cover, probes])
    weights = visibility_weights(cloud, cams)
    inside, outside = len(cover), len(cover) + 1
    assert 0 < weights[inside] < 1 / 255 < weights[outside]
    images, masks = views(cloud, cams)
    cfg = DecoupleConfig(sh_degree=0, prune_every=1000, carve_visibility_every=100)
    culled = carve_with_unce(cloud, cams, images, masks, cfg, iterations=6)
    dense = carve_with_unce(cloud, cams, images, masks, DecoupleConfig(sh_degree=0, prune_every=1000,
                                                                       carve_visibility_every=0), iterations=6)
    assert culled.held_out >= 1 and dense.held_out == 0
    for field in ("opacity_logits", "sh", "means", "log_scales", "quats"):
        before, after = getattr(cloud, field), getattr(culled.cloud, field)
        assert torch.equal(after[inside], before[inside]), field  # bit for bit
    assert not torch.equal(culled.cloud.opacity_logits[outside], cloud.opacity_logits[outside])
    assert not torch.equal(culled.cloud.sh[outside], cloud.sh[outside])
    # without the hold-out Adam, which divides by the gradient's own size, does move the hidden one
    assert not torch.equal(dense.cloud.sh[inside], cloud.sh[inside])


def test_carving_with_the_hold_out_matches_carving_without_it_where_the_held_out_draw_nothing(monkeypatch):
    log.set_quiet(True)
    cams = ring(4, 32)
    cover = shell(2, 0.95)
    gen = torch.Generator().manual_seed(0)
    d = torch.randn(300, 3, generator=gen)
    inner = isotropic((CENTRE + 0.6 * RADIUS * d / d.norm(dim=1, keepdim=True) * torch.rand(300, 1, generator=gen)),
                      0.02, 0.1)
    cloud = GaussianCloud.concat([cover, inner])
    interior = torch.arange(len(cloud)) >= len(cover)
    assert (visibility_weights(cloud, cams)[interior] == 0).all()  # nothing of them reaches any pixel
    images, masks = views(cover, cams)
    passes = []

    def recorded(c, cameras):
        passes.append(visibility_weights(c, cameras))
        return passes[-1]

    monkeypatch.setattr(object_module, "visibility_weights", recorded)
    base = dict(sh_degree=0, prune_every=5, prune_outside_masks_only=False)
    # a threshold of ~0 holds out only what no view blends at all, at every step
    culled = carve_with_unce(cloud, cams, images, masks,
                             DecoupleConfig(carve_visibility_every=1, carve_visibility_weight=1e-30, **base),
                             iterations=12, unce_weight=1e-3)
    dense = carve_with_unce(cloud, cams, images, masks, DecoupleConfig(carve_visibility_every=0, **base),
                            iterations=12, unce_weight=1e-3)
    assert len(passes) == 12 and culled.pruned == dense.pruned == 0  # rows keep their indices
    assert culled.held_out >= interior.sum()
    assert not torch.equal(dense.cloud.sh[:len(cover)], cover.sh)  # the shell was fitted
    # The one difference: a Gaussian some view blended a little before it went out of sight. Held out, it keeps
    # its value; in the dense fit Adam goes on moving it by its momentum while its gradient is 0.
    weights = torch.stack(passes)
    seen_before = torch.cummax(weights > 0, 0).values
    drifted = ((weights == 0) & torch.cat([torch.zeros_like(seen_before[:1]), seen_before[:-1]])).any(0)
    assert drifted.sum() <= 5 and weights[:, drifted].max() < 1e-5
    for field in ("means", "opacity_logits", "sh"):
        a, b = getattr(culled.cloud, field), getattr(dense.cloud, field)
        torch.testing.assert_close(a[~drifted], b[~drifted], rtol=0, atol=1e-6)
    assert abs(culled.final_psnr - dense.final_psnr) < 1e-3


def test_held_out_rows_come_back_in_place_with_their_adam_moments_through_a_prune():
    n = 10
    cloud = isotropic(np.arange(3 * n).reshape(n, 3) * 0.1, 0.02, 0.5)
    cloud.extras["id"] = torch.arange(n, dtype=torch.float32)
    cfg = DecoupleConfig(sh_degree=0)
    tex = TextureParams(cloud, cfg)
    tex.step((tex.cloud().opacities * torch.arange(n)).sum() + tex.cloud().sh.sum())  # moments for every row
    moments = {k: {m: v.clone() for m, v in tex.optimizer.state[p].items()} for k, p in tex.params.items()}
    values = {k: p.detach().clone() for k, p in tex.params.items()}
    held = torch.zeros(n, dtype=torch.bool)
    held[[1, 4, 5, 8]] = True
    tex.hold_out(held)
    assert len(tex) == 6 and tex.total() == n
    assert torch.equal(tex.extras["id"], torch.tensor([0.0, 2, 3, 6, 7, 9]))
    tex.step(tex.cloud().opacities.sum() - tex.cloud().sh.sum())  # only the six in the fit move
    tex.prune(tex.extras["id"] == 3)  # a row in the fit goes; the held rows keep their places
    tex.hold_out(None)
    assert len(tex) == tex.total() == n - 1
    ids = tex.extras["id"].long()
    assert ids.tolist() == [0, 1, 2, 4, 5, 6, 7, 8, 9]
    back = torch.isin(ids, torch.tensor([1, 4, 5, 8]))
    for k, p in tex.params.items():
        if not p.numel():  # sh_rest at degree 0
            continue
        assert torch.equal(p.detach()[back], values[k][ids[back]])
        assert not torch.equal(p.detach()[~back], values[k][ids[~back]])
        state = tex.optimizer.state[p]
        for key in ("exp_avg", "exp_avg_sq"):
            assert torch.equal(state[key][back], moments[k][key][ids[back]])
