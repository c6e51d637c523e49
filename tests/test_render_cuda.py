"""Warp-CUDA against Warp-CPU, and gsplat against ours; skipped without CUDA."""
from __future__ import annotations

import pytest
import torch

from decoupled_gaussian.render import rasterize
from test_render import NAMES, make_scene

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


def _render(params, view, K, width, height, device):
    leaves = {k: v.float().to(device).requires_grad_() for k, v in params.items()}
    image, alpha, meta = rasterize(*[leaves[k] for k in NAMES], view.float().to(device), K.float().to(device),
                                   width, height)
    g = torch.Generator().manual_seed(1)
    cot = torch.randn(image.shape, generator=g).to(device)
    ((image * cot).sum() + alpha.sum() + meta["depth"].sum()).backward()
    grads = {k: leaves[k].grad.cpu() for k in NAMES}
    grads["means2d"] = meta["means2d"].grad.cpu()
    return image.detach().cpu(), alpha.detach().cpu(), meta, grads


@pytest.mark.parametrize("channels", [3, 35])
def test_cuda_matches_cpu(channels):
    params, view, K, _ = make_scene(0, 64, 48, 32, channels)
    image_c, alpha_c, meta_c, grads_c = _render(params, view, K, 48, 32, "cpu")
    image_g, alpha_g, meta_g, grads_g = _render(params, view, K, 48, 32, "cuda")
    torch.testing.assert_close(image_g, image_c, rtol=0, atol=1e-5)
    torch.testing.assert_close(alpha_g, alpha_c, rtol=0, atol=1e-5)
    assert torch.equal(meta_g["n_touched"].cpu(), meta_c["n_touched"])
    assert torch.equal(meta_g["radii"].cpu(), meta_c["radii"])
    for name, g in grads_c.items():  # atomics sum in another order on the GPU
        torch.testing.assert_close(grads_g[name], g, rtol=1e-4, atol=1e-4 * float(g.abs().max()), msg=name)


def test_gsplat_agrees_with_ours():
    """gsplat clamps α at 0.999 and sizes footprints slightly differently, so the scene
    keeps opacities ≤ 0.9 and the comparison allows small differences in far tails."""
    gsplat = pytest.importorskip("gsplat")
    params, view, K, _ = make_scene(1, 64, 48, 32, 3)
    params["opacities"] = params["opacities"].clamp_max(0.9)
    dev = "cuda"
    p = [params[k].float().to(dev) for k in NAMES]
    image, alpha, _ = rasterize(*p, view.float().to(dev), K.float().to(dev), 48, 32)
    colors, alphas, _ = gsplat.rasterization(
        p[0], p[1], p[2], p[3], p[4], view.float().to(dev)[None], K.float().to(dev)[None], 48, 32,
        near_plane=0.01, far_plane=1e10, eps2d=0.3, tile_size=16, packed=False,
    )
    assert (colors[0] - image).abs().mean() < 5e-3
    assert (alphas[0] - alpha).abs().mean() < 5e-3
