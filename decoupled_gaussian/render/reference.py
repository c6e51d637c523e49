"""Dense pure-PyTorch twin of the Warp rasterizer, for tests only.

Every Gaussian is evaluated against every pixel (no tiles are *used* for
speed), in whatever dtype the inputs have (tests use float64), and autograd
supplies the gradients. It applies exactly the culling and clamping rules of
:mod:`decoupled_gaussian.render.kernels` (3DGS semantics, gsplat pixel
convention), including the rule that a Gaussian reaches only the pixels of the
16x16 tiles its 3-sigma square touches, so the two must agree to rounding.
Each ``_name`` here is the twin of the Warp kernel ``name_kernel``.
"""
from __future__ import annotations

import math

import torch

from ..gaussians import quat_to_rotmat
from .constants import ALPHA_MAX, ALPHA_MIN, LOW_PASS, T_MIN, TILE_SIZE


def _project(means, quats, scales, viewmat, K, width: int, height: int, near: float, far: float):
    """EWA projection. Returns means2d [N,2], conics [N,3] (a,b,c of Σ2d⁻¹), depths [N],
    radii [N] (int64, 0 = culled) and tile rectangles [N,4] (x0, y0, x1, y1), half-open."""
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    p = means @ R.T + t  # [N, 3] camera space
    z = p[:, 2]
    valid = (z > near) & (z < far)
    zs = torch.where(valid, z, torch.ones_like(z))  # keeps culled rows finite for autograd
    x, y = p[:, 0], p[:, 1]
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    tx = zs * torch.clamp(x / zs, -(cx / fx + 0.3 * tan_x), (width - cx) / fx + 0.3 * tan_x)
    ty = zs * torch.clamp(y / zs, -(cy / fy + 0.3 * tan_y), (height - cy) / fy + 0.3 * tan_y)
    zero = torch.zeros_like(zs)
    J = torch.stack(
        [torch.stack([fx / zs, zero, -fx * tx / zs**2], -1), torch.stack([zero, fy / zs, -fy * ty / zs**2], -1)], -2
    )  # [N, 2, 3]
    M = quat_to_rotmat(quats) * scales[:, None, :]  # R·S
    cov3 = R @ (M @ M.transpose(1, 2)) @ R.T
    cov2 = J @ cov3 @ J.transpose(1, 2)
    a, b, c = cov2[:, 0, 0] + LOW_PASS, cov2[:, 0, 1], cov2[:, 1, 1] + LOW_PASS
    det = a * c - b * b
    valid = valid & (det > 0)
    conics = torch.stack([c / det, -b / det, a / det], -1)
    means2d = torch.stack([fx * x / zs + cx, fy * y / zs + cy], -1)
    with torch.no_grad():
        mid = 0.5 * (a + c)
        lam = mid + torch.sqrt(torch.clamp_min(mid * mid - det, 0.1))
        radii = torch.ceil(3.0 * torch.sqrt(lam))
        tiles = torch.tensor([math.ceil(width / TILE_SIZE), math.ceil(height / TILE_SIZE)], dtype=means.dtype)
        lo = torch.minimum(torch.clamp_min(torch.floor((means2d - radii[:, None]) / TILE_SIZE), 0), tiles)
        hi = torch.minimum(torch.clamp_min(torch.ceil((means2d + radii[:, None]) / TILE_SIZE), 0), tiles)
        valid = valid & (hi > lo).all(-1)
        radii = torch.where(valid, radii, torch.zeros_like(radii)).long()
        rects = torch.where(valid[:, None], torch.cat([lo, hi], -1), torch.zeros(1, 4, dtype=lo.dtype)).long()
    return means2d, conics, z, radii, rects


def _rasterize_pixels(means2d, conics, opacities, colors, depths, rects, width: int, height: int, background):
    """Front-to-back compositing of every Gaussian at every pixel centre (u+0.5, v+0.5).

    Returns image [H,W,C], alpha [H,W,1], blended depth [H,W,1], contributors [H,W] and the
    median Gaussian [H,W] (int64 id of the one taking transmittance below 0.5, −1 if none).
    """
    v, u = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    u, v = u.reshape(-1), v.reshape(-1)
    pix = torch.stack([u, v], -1).to(means2d.dtype) + 0.5  # [P, 2]
    tile_u, tile_v = (u // TILE_SIZE)[:, None], (v // TILE_SIZE)[:, None]
    in_rect = (tile_u >= rects[:, 0]) & (tile_u < rects[:, 2]) & (tile_v >= rects[:, 1]) & (tile_v < rects[:, 3])
    order = torch.argsort(depths, stable=True)
    d = means2d[None, :, :] - pix[:, None, :]  # [P, N, 2]
    dx, dy = d[..., 0], d[..., 1]
    power = 0.5 * (conics[:, 0] * dx * dx + conics[:, 2] * dy * dy) + conics[:, 1] * dx * dy
    alpha = torch.clamp_max(opacities * torch.exp(-power), ALPHA_MAX)
    live = in_rect & (power >= 0) & (alpha >= ALPHA_MIN)
    live, alpha = live[:, order], torch.where(live, alpha, torch.zeros_like(alpha))[:, order]
    with torch.no_grad():  # early stop: the Gaussian that would take T below T_MIN, and all behind it, are dropped
        live &= torch.cumprod(1 - alpha, dim=1) >= T_MIN
    alpha = torch.where(live, alpha, torch.zeros_like(alpha))
    trans = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1 - alpha], 1), 1)  # [P, N+1]
    weights = alpha * trans[:, :-1]
    image = weights @ colors[order] + trans[:, -1:] * background
    depth = weights @ depths[order][:, None]
    with torch.no_grad():
        crossed = live & (trans[:, :-1] >= 0.5) & (trans[:, 1:] < 0.5)  # at most one per pixel
        median = torch.where(crossed.any(1), order[crossed.long().argmax(1)], torch.full_like(u, -1))
    shape = (height, width)
    return (image.reshape(*shape, -1), (1 - trans[:, -1]).reshape(*shape, 1), depth.reshape(*shape, 1),
            live.sum(1).reshape(shape), median.reshape(shape))


def rasterize(means, quats, scales, opacities, colors, viewmat, K, width, height, background=None, near=0.01, far=1e10):
    """Same contract as :func:`decoupled_gaussian.render.rasterize`, dense and slow."""
    means2d, conics, depths, radii, rects = _project(means, quats, scales, viewmat, K, width, height, near, far)
    if background is None:
        background = torch.zeros(colors.shape[1], dtype=colors.dtype)
    image, alpha, depth, n_touched, median_ids = _rasterize_pixels(
        means2d, conics, opacities, colors, depths, rects, width, height, background
    )
    meta = {"means2d": means2d, "conics": conics, "depths": depths, "radii": radii, "depth": depth,
            "n_touched": n_touched, "median_ids": median_ids}
    return image, alpha, meta
