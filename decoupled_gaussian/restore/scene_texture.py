"""Scene texture (paper §4.2.4): the patch Gaussians learn the inpainted views inside the dilated masks.

The patch G_S starts with the SH of the nearest raw scene Gaussian, and
opaque (``DecoupleConfig.patch_opacity``; the paper starts opacity from the
nearest Gaussian too and fine-tunes it). Every training view is inpainted inside M_O^GT dilated by 21×21;
then only the patch's SH (and, without a fixed opacity, its opacity) are fine-tuned, with raw S rendered
alongside and fixed, against those images inside the dilated masks (outside
them the render is replaced by the target, so those pixels carry no loss).
The restored scene is raw S plus the patch.

On a support plane the inpainting is seeded from the support alone. A real
capture's object hides most of its small support (the bonsai's stand fills its
table top), so the dilated mask's border runs over the wall, the floor and the
bike behind, and Telea carried their colours onto the table: the patch learnt
pink, blue and black facets. With the footprint known, each view's pixels whose
restored surface is the support around the object are the only known ones,
and only the pixels inside the dilated mask where that surface shows carry loss.
A known pixel must show the support in the photo too: click masks miss parts of
the object (the bonsai's stand beside its mask), and those would seed the fill
with the object's colours.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from .. import log
from ..cameras import Camera
from ..gaussians import GaussianCloud
from ..render.helpers import render_sh
from ..render.losses import photometric_loss
from .config import DecoupleConfig
from .inpaint import Inpainter, dilate_mask
from .texture import TextureParams


def texture_from_nearest(patch: GaussianCloud, scene: GaussianCloud, opacity: float | None = None) -> GaussianCloud:
    """The patch with the SH of each Gaussian's nearest raw scene Gaussian (degrees padded), and its opacity
    unless ``opacity`` is given."""
    _, j = cKDTree(scene.means.detach().cpu().numpy()).query(patch.means.detach().cpu().numpy())
    j = torch.as_tensor(j)
    k = patch.sh.shape[1]
    sh = torch.zeros_like(patch.sh)
    src = scene.sh.detach()[j]
    sh[:, : min(k, src.shape[1])] = src[:, :k]
    logits = scene.opacity_logits.detach()[j].clone() if opacity is None else \
        torch.full_like(patch.opacity_logits, math.log(opacity / (1 - opacity)))
    return GaussianCloud(patch.means, patch.quats, patch.log_scales, logits, sh, dict(patch.extras))


def texture_from_average(patch: GaussianCloud, source: GaussianCloud, opacity: float | None = None) -> GaussianCloud:
    """The patch in one colour, the per-channel median of ``source``'s base colours (bands above 0 zero), and
    ``opacity`` or the median of the source's. For a patch over a support's footprint, from the visible ring
    around it: the nearest ring Gaussian of a patterned support (the bonsai's knit, per-channel std 0.16 around
    a mean of 0.2) is light or dark at random, and interior points took their colours out in radial streaks."""
    sh = torch.zeros_like(patch.sh)
    sh[:, 0] = source.sh.detach()[:, 0].median(dim=0).values.to(sh)
    level = float(source.opacities.detach().median()) if opacity is None else opacity
    logits = torch.full_like(patch.opacity_logits, math.log(level / (1 - level)))
    return GaussianCloud(patch.means, patch.quats, patch.log_scales, logits, sh, dict(patch.extras))


@dataclass
class InpaintedViews:
    images: list[torch.Tensor]  # [H, W, 3] inpainted targets
    masks: list[torch.Tensor]  # [H, W] bool, dilated M_O^GT


@dataclass
class SupportPixels:
    """Per view ``[H, W]`` bool, from :func:`.footprint.support_pixels`: where the restored scene's surface is
    the support around the object (``restored``), and where the photo's own surface is (``photographed``, the
    object included: its base and the stand's sides standing on the plane are not support)."""

    restored: list[np.ndarray]
    photographed: list[np.ndarray]


def inpaint_views(images: list[torch.Tensor], object_masks: list[np.ndarray], inpainter: Inpainter,
                  dilation: int, support: SupportPixels | None = None) -> InpaintedViews:
    """Each view with M_O^GT dilated by ``dilation`` inpainted; the loss masks are the dilated masks.

    With ``support``, the inpainter knows only the pixels outside the dilated mask that show the support in the
    photo and in the restored scene, and the loss masks are the dilated masks' restored support pixels; a view
    with no known support pixel gets an empty loss mask."""
    out_img, out_mask = [], []
    for i, (img, m) in enumerate(log.track(list(zip(images, object_masks)), f"inpainting ({inpainter.name})")):
        d = dilate_mask(m, dilation) if m.any() else np.zeros_like(m, bool)
        unknown, loss = d, d
        if support is not None and d.any():
            known = support.restored[i] & support.photographed[i] & ~d
            loss = d & support.restored[i] if known.any() else np.zeros_like(d)
            unknown = ~known
        filled = inpainter.inpaint(img.numpy(), unknown) if loss.any() else img.numpy()
        out_img.append(torch.from_numpy(np.ascontiguousarray(filled, np.float32)))
        out_mask.append(torch.from_numpy(loss))
    return InpaintedViews(out_img, out_mask)


def fine_tune_patch(patch: GaussianCloud, fixed: GaussianCloud | None, cameras: list[Camera], views: InpaintedViews,
                    config: DecoupleConfig, iterations: int | None = None,
                    background: torch.Tensor | None = None, description: str = "scene texture",
                    make_params=TextureParams) -> GaussianCloud:
    """Opacity and SH of ``patch`` fitted to the inpainted views inside the dilated masks, ``fixed`` rendered too.

    With ``fixed=None`` and the raw scene as ``patch`` this is the inpainting-only
    baseline (no patch geometry) that the benchmark compares against. ``make_params(patch, config)`` builds
    the trainable parameters; the VR-GS baseline passes one that trains the geometry too.
    """
    iterations = config.scene_iterations if iterations is None else iterations
    valid = [i for i, m in enumerate(views.masks) if bool(m.any())]
    if not valid or iterations == 0:
        return patch
    bg = torch.zeros(3, device=patch.device) if background is None else background.to(patch.device)
    tex = make_params(patch, config)
    gen = torch.Generator().manual_seed(config.seed + 1)
    with log.Bar(iterations, description) as bar:
        for step in range(1, iterations + 1):
            i = valid[int(torch.randint(len(valid), (1,), generator=gen))]
            c = tex.cloud()
            if fixed is not None:
                c = GaussianCloud.concat([fixed.without_extras(), c.without_extras()])
            img, _, _ = render_sh(c.means, c.quats, c.scales, c.opacities, c.sh, cameras[i], background=bg)
            m = views.masks[i].float()[..., None]
            target = views.images[i]
            loss = photometric_loss(img * m + target * (1 - m), target, config.lambda_dssim)
            tex.step(loss)
            if step % 10 == 0 or step == iterations:
                bar.update(10 if step % 10 == 0 else step % 10, info=f"loss {float(loss.detach()):.4f}")
    return tex.cloud().detach()

