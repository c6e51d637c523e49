"""gsplat's CUDA rasterizer behind :func:`.rasterize.rasterize` (``backend="gsplat"``), for parity on a GPU.

gsplat is optional and not a dependency: without it, asking for this backend is a one-line UserError naming
the package; it is never replaced by ours behind the caller's back. Its outputs are put in our layout:
``image [H, W, C]``, ``alpha [H, W, 1]``, ``meta["depth"]`` the blended camera z (gsplat's accumulated "D"),
``meta["means2d"]`` a ``[N, 2]`` leaf whose ``.grad`` holds ∂L/∂means2d after ``backward()``, ``meta["radii"]``
``[N]`` int32; ``n_touched`` and ``median_ids`` are None (gsplat does not give them).
"""
from __future__ import annotations

import torch

from ..errors import UserError


def _gsplat():
    try:
        import gsplat
    except ImportError:
        raise UserError("rasterize backend 'gsplat' needs the gsplat package, which is not installed "
                        "(pip install gsplat, on a CUDA machine); backend 'warp' needs nothing") from None
    return gsplat


def rasterize_gsplat(means, quats, scales, opacities, colors, viewmat, K, width: int, height: int,
                     background: torch.Tensor, near: float, far: float) -> tuple[torch.Tensor, torch.Tensor, dict]:
    """Inputs as :func:`.rasterize.rasterize` checked them (float32, contiguous, on the means' device)."""
    gsplat = _gsplat()
    if means.device.type != "cuda":
        raise UserError(f"rasterize backend 'gsplat' runs on CUDA tensors; the means are on {means.device}")
    device = means.device
    renders, alphas, meta = gsplat.rasterization(
        means, quats, scales, opacities, colors, viewmat.to(device, torch.float32)[None],
        K.to(device, torch.float32)[None], width, height, near_plane=near, far_plane=far, eps2d=0.3, tile_size=16,
        packed=False, backgrounds=background[None], render_mode="RGB+D")
    nc = colors.shape[1]
    image, depth = renders[0, ..., :nc], renders[0, ..., nc:]
    projected = meta["means2d"]  # [1, N, 2]
    means2d = projected.detach()[0].clone().requires_grad_(projected.requires_grad)
    if projected.requires_grad:  # our means2d is a leaf: gsplat's gradient lands in its .grad
        projected.register_hook(lambda g: setattr(means2d, "grad", g[0].detach().clone()))
    radii = meta["radii"][0]
    if radii.dim() == 2:  # gsplat >= 1.5 gives the x and y radii
        radii = radii.max(dim=-1).values
    return image, alphas[0], {"depth": depth, "means2d": means2d, "radii": radii.to(torch.int32),
                              "n_touched": None, "median_ids": None}
