"""Image losses and metrics shared by training, restoration and the benchmark.

Images are ``[H, W, C]`` float tensors in [0, 1] (the rasterizer's layout).
SSIM uses the 11x11 Gaussian window with σ = 1.5 and the constants of Wang et
al. 2004, as 3DGS does; the tests check it against scikit-image.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

_C1 = 0.01**2
_C2 = 0.03**2


def _window(size: int, sigma: float, like: torch.Tensor) -> torch.Tensor:
    """The 1D Gaussian ``[size]``, summing to 1: the 2D window is its outer product with itself."""
    x = torch.arange(size, dtype=like.dtype, device=like.device) - (size - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    return g / g.sum()


def ssim_map(a: torch.Tensor, b: torch.Tensor, size: int = 11, sigma: float = 1.5) -> torch.Tensor:
    """Per-pixel SSIM ``[H, W, C]`` of images ``a, b [H, W, C]`` (zero padding, as 3DGS).

    The five local means (of a, b, a², b², ab) are one blur of the stacked images, done as a row pass and a
    column pass of the 1D window: with zero padding that is the 11x11 window exactly, at 22 taps a pixel instead
    of 121, which halved the SSIM's share of a training step (``docs/decisions.md``)."""
    c = a.shape[-1]
    x, y = a.permute(2, 0, 1)[None], b.permute(2, 0, 1)[None]
    g = _window(size, sigma, a)
    k = 5 * c
    stack = torch.cat([x, y, x * x, y * y, x * y], 1)
    rows = F.conv2d(stack, g.view(1, 1, 1, size).expand(k, 1, 1, size), padding=(0, size // 2), groups=k)
    means = F.conv2d(rows, g.view(1, 1, size, 1).expand(k, 1, size, 1), padding=(size // 2, 0), groups=k)
    mx, my, exx, eyy, exy = means.split(c, 1)
    sxx = exx - mx * mx
    syy = eyy - my * my
    sxy = exy - mx * my
    s = ((2 * mx * my + _C1) * (2 * sxy + _C2)) / ((mx * mx + my * my + _C1) * (sxx + syy + _C2))
    return s[0].permute(1, 2, 0)


def ssim(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Mean SSIM of two ``[H, W, C]`` images."""
    return ssim_map(a, b).mean()


def l1(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a - b).abs().mean()


def psnr(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    """PSNR in dB for images in [0, 1]; ``mask [H, W]`` restricts it to some pixels."""
    err = (a - b) ** 2
    mse = err.mean() if mask is None else err[mask.bool()].mean()
    return float(-10.0 * math.log10(max(float(mse), 1e-12)))


def photometric_loss(render: torch.Tensor, target: torch.Tensor, lambda_dssim: float = 0.2) -> torch.Tensor:
    """The 3DGS loss (1-λ)·L1 + λ·(1 - SSIM) (paper §4.1.1 uses λ = 0.2)."""
    return (1 - lambda_dssim) * l1(render, target) + lambda_dssim * (1 - ssim(render, target))
