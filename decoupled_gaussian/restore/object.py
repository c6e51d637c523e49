"""Object Gaussians G_O and multi-view carving with UNCE (paper §4.2.3).

G_O are isometric Gaussians at P_O (proxy points) ∪ P_O (dense interior):
σ = 0.1, s = c·(3/4π)^(1/3) with c the Poisson grid cell (the radius of a ball
of the cell's volume, as PhysGaussian fills particles). Proxy points take the
TSDF colour; interior points a Gaussian-weighted blend of their 15 nearest
proxy points (bandwidth: the mean distance to those 15). Higher SH bands start
at zero.

Fine-tuning changes opacity and SH only, on training images masked by M_O^GT:
each step draws a view with a non-empty mask and a random background colour,
which replaces the image outside the mask and is the render's background.
The loss is (1−λ)L1 + λ(1−SSIM) + w·Σ_p UNCE(p), with
UNCE(p) = −(1 − M_O^GT(p))·log(1 − 1_O(p)) and 1_O the accumulated opacity:
it penalises only opacity where the mask says "not the object", so it carves
the Poisson expansion that no view sees. UNCE is summed over the pixels of
the view (the photometric terms are means), so w = 1e-4 carries weight at
any resolution. Every 100 steps Gaussians with σ ≤ 0.05 are removed.

Our change (``prune_outside_masks_only``): the prune removes only faint
Gaussians that some view's mask rejects (outside the masks' visual hull,
what UNCE carves). A Gaussian every view sees as object fades when others
already make its pixels opaque, or when its ≥ 0.55 px blur (the rasterizer's
0.3 px² low-pass) spills over the silhouette of the views where it is on the
rim: removing those hollows the interior that simulation fills with
particles and strips the surface layer (duck/table at 128 px: 37,479 of
37,678 surface Gaussians went, at 64 px all but 26 of 8,293).

Our change (``carve_visibility_every``): once the surface is opaque, most of
G_O (the dense interior) is hidden from every training view, yet each step
would project, sort and step all of it. Every k steps one visibility pass
renders every masked view and takes, per Gaussian, the most any view blends
of it (:func:`visibility_weights`); the fit holds out those below
``carve_visibility_weight`` until the next pass (:meth:`TextureParams.hold_out`):
they are not rendered and keep their opacity, SH and Adam moments, and stay
in G_O for the simulation. The prune still looks at all of G_O: a held-out
Gaussian is faint only if it already was when held out.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from scipy import ndimage
from scipy.spatial import cKDTree

from .. import log
from ..cameras import Camera
from ..devices import to_device
from ..gaussians import GaussianCloud
from ..render.helpers import camera_tensors, render_sh
from ..render.losses import photometric_loss, psnr
from ..render.rasterize import rasterize
from ..sh import num_coeffs, rgb_to_sh0
from .config import DecoupleConfig
from .texture import TextureParams


def isometric_scale(cell: float) -> float:
    """s = c·(3/4π)^(1/3)."""
    return cell * (3 / (4 * math.pi)) ** (1 / 3)


def blend_colors(queries: np.ndarray, points: np.ndarray, colors: np.ndarray, k: int) -> np.ndarray:
    """Gaussian-weighted mean ``[M, 3]`` of the colours of each query's ``k`` nearest ``points``."""
    k = min(k, len(points))
    d, j = cKDTree(points).query(queries, k=k)
    d, j = d.reshape(len(queries), k), j.reshape(len(queries), k)
    h = np.maximum(d.mean(1, keepdims=True), 1e-12)
    w = np.exp(-0.5 * (d / h) ** 2)
    return (w[..., None] * colors[j]).sum(1) / w.sum(1, keepdims=True)


def isometric_gaussians(surface: np.ndarray, surface_colors: np.ndarray, interior: np.ndarray, cell: float,
                        config: DecoupleConfig) -> GaussianCloud:
    """G_O before carving; ``extras['interior']`` is 1 for the dense interior points."""
    inner_colors = (blend_colors(interior, surface, surface_colors, config.color_neighbours)
                    if len(interior) else np.zeros((0, 3)))
    pts = np.concatenate([surface, interior]).astype(np.float32)
    rgb = torch.as_tensor(np.concatenate([surface_colors, inner_colors]), dtype=torch.float32).clamp(0, 1)
    n = len(pts)
    sh = torch.zeros(n, num_coeffs(config.sh_degree), 3)
    sh[:, 0] = rgb_to_sh0(rgb)
    quats = torch.zeros(n, 4)
    quats[:, 0] = 1
    logit = math.log(config.object_opacity / (1 - config.object_opacity))
    flag = torch.cat([torch.zeros(len(surface)), torch.ones(len(interior))])
    return GaussianCloud(torch.from_numpy(pts), quats, torch.full((n, 3), math.log(isometric_scale(cell))),
                         torch.full((n,), logit), sh, {"interior": flag})


def mask_votes(points: np.ndarray, cameras: list[Camera], masks: list, tolerance: int) -> tuple[np.ndarray, np.ndarray]:
    """``(inside, seen)`` counts ``[N]`` of world ``points [N, 3]``: the views whose image they project into, and
    those of them whose mask, grown by ``tolerance`` pixels, holds them (the masks' visual hull, vote by vote)."""
    inside, seen = np.zeros(len(points), np.int64), np.zeros(len(points), np.int64)
    for cam, mask in zip(cameras, masks):
        col, row, _, ok = cam.pixels(points)
        mask = torch.as_tensor(mask)
        grown = (F.max_pool2d(mask.float()[None, None], 2 * tolerance + 1, 1, tolerance)[0, 0] > 0).cpu().numpy()
        seen += ok
        inside += ok & grown[row, col]
    return inside, seen


def outside_masks(means: torch.Tensor, cameras: list[Camera], masks: list[torch.Tensor],
                  tolerance: int) -> torch.Tensor:
    """``[N]`` bool: the centre projects, in some view, into the image but farther than ``tolerance`` pixels
    from that view's mask: a view says it is not the object (outside the masks' visual hull)."""
    points = means.detach().cpu().double().numpy()
    inside, seen = mask_votes(points, cameras, masks, tolerance)
    return torch.from_numpy(inside < seen).to(means.device)


def carving_mask(mask: np.ndarray, projected: np.ndarray, min_width: int) -> np.ndarray:
    """M_O^GT ∪ the parts of M_O^proj that it misses (``carve_keeps_projected``), ``[H, W]`` bool.

    Only regions of M_O^proj \\ M_O^GT at least ``min_width`` pixels wide count as missed parts (a
    morphological opening): a thinner band along the silhouette is raw O's splats blurring past the edge,
    and there the mask, drawn on the image, is right. Kept, that band trains G_O to paint the support's
    colour around the object (duck/table at 128 px, offset fraction 0.375: 362 such pixels in 42 views;
    novel-view PSNR at 600 carving steps 34.12 dB with them, 34.35 without).
    """
    extra = projected & ~mask
    if min_width > 1:
        extra = ndimage.binary_opening(extra, np.ones((min_width, min_width), bool))
    return mask | extra


def unce(alpha: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Σ_p −(1 − M(p))·log(1 − 1_O(p)) of accumulated opacity ``alpha [H, W]`` and mask ``[H, W]`` in {0, 1}."""
    return -((1 - mask) * torch.log((1 - alpha).clamp_min(1e-6))).sum()


def visibility_weights(cloud: GaussianCloud, cameras: list[Camera]) -> torch.Tensor:
    """``[N]``: per Gaussian, the most that any of ``cameras`` blends of it, Σ_p T_i(p)·α_i(p) over the view's
    pixels (its blending weights, summed).

    An image is linear in the Gaussians' colours with these weights as coefficients, so they are the gradient
    of the summed image of all-ones colours, which the rasterizer's backward already gives (no extra kernel).
    Summed over pixels rather than the largest at one pixel: taking Gaussian i out of a view changes pixel p by
    w_i(p)·(c_i − what lies behind it there), at most w_i(p) for colours in [0, 1], so a Gaussian whose sum stays
    below a threshold changes the whole view, in L1, by less than that; the one-pixel peak would let a wide faint
    Gaussian through that paints many pixels a little. Exactly 0 where the view's rasterizer skips it at every
    pixel (behind transmittance 1e-4, α below 1/255, or off-screen)."""
    n = len(cloud)
    best = torch.zeros(n, dtype=torch.float32, device=cloud.device)
    if n == 0:
        return best
    ones = torch.ones(n, 1, dtype=torch.float32, device=cloud.device, requires_grad=True)
    means, quats, scales, opacities = (t.detach() for t in (cloud.means, cloud.quats, cloud.scales, cloud.opacities))
    with torch.enable_grad():
        for cam in cameras:
            viewmat, K, width, height = camera_tensors(cam)
            image, _, _ = rasterize(means, quats, scales, opacities, ones, viewmat, K, width, height)
            (weights,) = torch.autograd.grad(image.sum(), ones)
            best = torch.maximum(best, weights[:, 0])
    return best


@dataclass
class CarveResult:
    cloud: GaussianCloud
    pruned: int
    steps: int
    final_psnr: float | None
    held_out: int = 0  # Gaussians the last visibility pass held out of the fit (carve_visibility_every)


def carve_with_unce(cloud: GaussianCloud, cameras: list[Camera], images: list[torch.Tensor], masks: list[torch.Tensor],
                    config: DecoupleConfig, iterations: int | None = None,
                    unce_weight: float | None = None) -> CarveResult:
    """Fine-tune G_O's opacity and SH on mask-cut views with UNCE (module doc); --no-unce: no UNCE, no pruning."""
    iterations = config.object_iterations if iterations is None else iterations
    w = (config.unce_weight if config.unce else 0.0) if unce_weight is None else unce_weight
    valid = [i for i, m in enumerate(masks) if bool(m.any())]
    if not valid or iterations == 0:
        return CarveResult(cloud, 0, 0, None)
    tex = TextureParams(cloud, config)
    prunable = (outside_masks(cloud.means, [cameras[i] for i in valid], [masks[i] for i in valid],
                              config.hull_tolerance_px) if config.prune_outside_masks_only else None)
    gen = torch.Generator().manual_seed(config.seed)
    pruned, last, hidden = 0, None, None
    every = config.carve_visibility_every
    with log.Bar(iterations, "object carving (UNCE)") as bar:
        for step in range(1, iterations + 1):
            prune_now = config.unce and step % config.prune_every == 0
            if every and (step - 1) % every == 0:
                tex.hold_out(None)
                weights = visibility_weights(tex.cloud(), [cameras[j] for j in valid])
                hidden = weights < config.carve_visibility_weight
                if bool(hidden.all()):  # nothing in view at all: nothing to fit, keep the step well-defined
                    hidden[:] = False
                tex.hold_out(hidden)
            i = valid[int(torch.randint(len(valid), (1,), generator=gen))]
            bg = to_device(torch.rand(3, generator=gen), images[i].device)
            m = masks[i].float()[..., None]
            target = images[i] * m + bg * (1 - m)
            c = tex.cloud()
            img, alpha, _ = render_sh(c.means, c.quats, c.scales, c.opacities, c.sh, cameras[i], background=bg)
            loss = photometric_loss(img, target, config.lambda_dssim)
            if w:
                loss = loss + w * unce(alpha[..., 0], m[..., 0])
            tex.step(loss)
            if prune_now:  # over all of G_O, the held-out Gaussians too (module doc)
                tex.hold_out(None)
                with torch.no_grad():
                    faint = torch.sigmoid(tex.params["opacity_logits"]) <= config.prune_opacity
                    if prunable is not None:
                        faint &= prunable
                        prunable = prunable[~faint]
                    pruned += tex.prune(faint)
                if hidden is not None:
                    hidden = hidden[~faint]
                    tex.hold_out(hidden)
            if step % 10 == 0 or step == iterations:
                last = psnr(img.detach().clamp(0, 1), target)
                bar.update(10 if step % 10 == 0 else step % 10, info=f"PSNR {last:.2f}  N {len(tex)}/{tex.total()}")
    held = int(hidden.sum()) if hidden is not None else 0
    tex.hold_out(None)
    return CarveResult(tex.cloud().detach(), pruned, iterations, last, held)
