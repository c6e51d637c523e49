"""Differentiable N-channel Gaussian rasterizer (paper eq. 1) in NVIDIA Warp: the public call.

Laid out as gsplat's: the Warp kernels and their semantics are in :mod:`.kernels`, the
autograd wrapper that runs them on torch buffers in :mod:`.autograd`; here the inputs are
checked and the camera becomes the kernels' constants. ``backend="gsplat"`` hands the same call
to gsplat's CUDA rasterizer instead (:mod:`.gsplat_backend`), for parity checks on a GPU.
"""
from __future__ import annotations

import math

import torch
import warp as wp

from ..devices import to_device
from .autograd import RasterizeFunction
from .constants import TILE_SIZE
from .kernels import BLOCK_SIZE, ViewParams

BACKENDS = ("warp", "gsplat")


def _view_params(
    viewmat: torch.Tensor, K: torch.Tensor, width: int, height: int, near: float, far: float
) -> ViewParams:
    """The camera as launch constants, read on the host: a CPU ``viewmat`` and ``K`` cost no read-back (our
    renders pass them so, :func:`.helpers.camera_tensors`); device ones are copied over once."""
    v = viewmat.detach().double().cpu().tolist()
    k = K.detach().double().cpu().tolist()
    fx, fy, cx, cy = k[0][0], k[1][1], k[0][2], k[1][2]
    p = ViewParams()
    p.rot = wp.mat33(*(v[r][c] for r in range(3) for c in range(3)))
    p.trans = wp.vec3(v[0][3], v[1][3], v[2][3])
    p.fx, p.fy, p.cx, p.cy = fx, fy, cx, cy
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    p.lim_x_neg, p.lim_x_pos = cx / fx + 0.3 * tan_x, (width - cx) / fx + 0.3 * tan_x
    p.lim_y_neg, p.lim_y_pos = cy / fy + 0.3 * tan_y, (height - cy) / fy + 0.3 * tan_y
    p.near, p.far = float(near), float(far)
    p.tiles_x, p.tiles_y = math.ceil(width / TILE_SIZE), math.ceil(height / TILE_SIZE)
    p.blocks_x, p.blocks_y = math.ceil(width / BLOCK_SIZE), math.ceil(height / BLOCK_SIZE)
    return p


def _check(name: str, t: torch.Tensor, shape: tuple, device: torch.device) -> torch.Tensor:
    if t.dim() != len(shape) or any(s is not None and s != d for s, d in zip(shape, t.shape)):
        raise ValueError(f"rasterize: {name} has shape {tuple(t.shape)}, expected {shape} (None = any)")
    if t.device != device:
        raise ValueError(f"rasterize: {name} is on {t.device}, means are on {device}")
    return t.detach().float().contiguous() if not t.requires_grad else t.float().contiguous()


def rasterize(
    means: torch.Tensor,  # [N, 3] world space
    quats: torch.Tensor,  # [N, 4] wxyz, any norm (normalised inside)
    scales: torch.Tensor,  # [N, 3] activated (exp of log-scales)
    opacities: torch.Tensor,  # [N] activated (sigmoid of logits)
    colors: torch.Tensor,  # [N, C] any C ≥ 1
    viewmat: torch.Tensor,  # [4, 4] world-to-camera, OpenCV axes
    K: torch.Tensor,  # [3, 3] pinhole intrinsics in pixels
    width: int,
    height: int,
    background: torch.Tensor | None = None,  # [C], default zeros
    near: float = 0.01,
    far: float = 1e10,
    backend: str = "warp",
) -> tuple[torch.Tensor, torch.Tensor, dict]:
    """Blend any per-Gaussian quantity into an image (paper eq. 1), differentiably.

    Returns ``image [H, W, C]``, ``alpha [H, W, 1]`` and ``meta`` with

    * ``depth [H, W, 1]``: blended camera-space z, Σ z_i α_i T_i (differentiable;
      divide by alpha for the expected depth of the covered part),
    * ``means2d [N, 2]``: projected centres in pixels; after ``backward()`` its
      ``.grad`` holds ∂L/∂means2d (densification reads its norm),
    * ``radii [N]`` int32 pixel radius (0 = culled),
    * ``n_touched [H, W]`` int32: Gaussians blended into each pixel,
    * ``median_ids [H, W]`` int32: the Gaussian whose blend takes transmittance
      below 0.5 (−1 where it stays ≥ 0.5); its own depth is the median depth.

    Gradients flow to means, quats, scales, opacities and colors; the camera
    and background are constants (the background follows the means' device).
    The same call runs on CPU and CUDA tensors. ``backend="gsplat"`` rasterizes
    with gsplat on CUDA (optional package): the same outputs but ``n_touched``
    and ``median_ids``, which gsplat does not give (None).
    """
    if backend not in BACKENDS:
        raise ValueError(f"rasterize: backend {backend!r}, expected one of {', '.join(BACKENDS)}")
    device = means.device
    n = means.shape[0]
    means = _check("means", means, (None, 3), device)
    quats = _check("quats", quats, (n, 4), device)
    scales = _check("scales", scales, (n, 3), device)
    opacities = _check("opacities", opacities, (n,), device)
    colors = _check("colors", colors, (n, None), device)
    if colors.shape[1] < 1:
        raise ValueError("rasterize: colors needs at least one channel")
    if background is None:
        background = torch.zeros(colors.shape[1], dtype=torch.float32, device=device)
    background = _check("background", to_device(background, device), (colors.shape[1],), device).detach()
    if backend == "gsplat":
        from .gsplat_backend import rasterize_gsplat

        return rasterize_gsplat(means, quats, scales, opacities, colors, viewmat, K, int(width), int(height),
                                background, near, far)
    view = _view_params(viewmat, K, int(width), int(height), near, far)
    needs_grad = torch.is_grad_enabled() and any(t.requires_grad for t in (means, quats, scales, opacities, colors))
    means2d = torch.empty(n, 2, dtype=torch.float32, device=device, requires_grad=needs_grad)  # filled by projection
    image, alpha, depth, radii, n_touched, median_ids = RasterizeFunction.apply(
        means, quats, scales, opacities, colors, means2d, background, view, int(width), int(height)
    )
    meta = {"depth": depth, "means2d": means2d, "radii": radii, "n_touched": n_touched, "median_ids": median_ids}
    return image, alpha, meta
