"""The three baselines of the decoupling benchmark (paper §5.3, "Baselines"), on the same segmented input as ours.

- :func:`~decoupled_gaussian.simulate.filling.physgaussian_object`: the raw object Gaussians plus PhysGaussian's
  internal filling (Xie et al. 2024): an opacity field on a grid over the object's box, and empty cells whose
  rays along ±x, ±y, ±z all meet the surface become particles with their nearest Gaussian's appearance. No
  surface repair.
- :func:`gic_object`: GIC's continuum (Cai et al. 2024): a coarse-to-fine filled density field of the
  object's Gaussians, one isotropic Gaussian per filled cell; surface ones take the appearance of the
  nearest Gaussians, interior ones have zero colour and (by default) zero opacity.
- :func:`vrgs_scene`: VR-GS-style scene restoration (Jiang et al. 2024), as the paper adapts it: the hole
  is filled only from 2D inpainting. New Gaussians are back-projected into the hole with a depth map
  inpainted from the hole's surroundings, then all their attributes are fitted to the inpainted views
  (the losses of our scene texture step, §4.2.4). No Poisson geometry.

The PhysGaussian filling itself lives in :mod:`decoupled_gaussian.simulate.filling` (the simulate stage's
``particle_filling`` uses it too), with the :class:`BaselineObject` contract all three object methods follow.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import time
from dataclasses import dataclass

import numpy as np
import torch
from scipy import ndimage
from scipy.spatial import cKDTree
from skimage.restoration import inpaint_biharmonic

from ..cameras import Camera
from ..configs import GeometryRates
from ..errors import UserError
from ..gaussians import GaussianCloud
from ..render.helpers import render_planar
from ..restore.config import DecoupleConfig, TextureFitConfig
from ..restore.inpaint import Inpainter, dilate_mask, make_inpainter
from ..restore.scene_texture import fine_tune_patch, inpaint_views
from ..restore.texture import TextureParams
from ..sh import num_coeffs, rgb_to_sh0
from ..simulate.filling import (
    BaselineObject,
    Grid,
    box_grid,
    check_field_settings,
    check_fill_input,
    flagged,
    no_points,
    opacity_field,
)

# --------------------------------------------------------------------------- GIC


@dataclass(frozen=True)
class GICFill:
    """GIC's coarse-to-fine density field and continuum particles (Cai et al. 2024, §3.2)."""

    coarse_resolution: int = 8
    """Cells along the longest side of the object's box at the coarsest level (coarse enough to close the
    gaps between surface Gaussians; concavities shallower than a coarse cell stay filled)."""
    levels: int = 4
    """Refinements: the finest grid has coarse_resolution·2^(levels−1) cells a side (64 by default)."""
    threshold: float = 0.5
    """Density at or above which a cell is occupied by the object's surface."""
    sigmas: float = 3.0
    """Kernels are splatted out to this many standard deviations."""
    min_scale_cells: float = 0.5
    """Each kernel is widened by this many cells of the current level (isotropically)."""
    neighbours: int = 4
    """Surface particles average the SH and opacity of this many nearest object Gaussians."""
    interior_opacity: float = 0.0
    """Opacity of the zero-colour interior particles; 0 makes them simulation-only (``BaselineObject.interior``),
    above 0 they render (grey: their SH is zero) as the white dots the paper shows for GIC."""


def filled_field(obj: GaussianCloud, config: GICFill) -> tuple[torch.Tensor, Grid]:
    """Occupancy ``[X, Y, Z]`` bool of the object's solid on the finest grid, and that grid.

    Coarsest level: the occupied cells with the cavities they enclose filled (a coarse grid closes the
    gaps between sparse surface Gaussians). Each finer level keeps the upsampled solid away from its
    boundary, and within one coarse cell of that boundary decides again from its own finer occupancy:
    a cell there is solid when it is occupied or enclosed by occupied and solid cells.
    """
    if config.levels < 1:
        raise UserError(f"GIC fill: levels must be at least 1, got {config.levels}")
    check_field_settings("GIC fill", config.threshold, config.sigmas)
    grid = box_grid(obj.means.detach(), config.coarse_resolution, pad_cells=2)

    def occupied(g: Grid) -> np.ndarray:
        return (opacity_field(obj, g, config.sigmas, config.min_scale_cells) >= config.threshold).cpu().numpy()

    solid = ndimage.binary_fill_holes(occupied(grid))
    for _ in range(config.levels - 1):
        grid = grid.refined()
        prior = solid.repeat(2, 0).repeat(2, 1).repeat(2, 2)
        band = ndimage.binary_dilation(prior, iterations=2) & ~ndimage.binary_erosion(prior, iterations=2)
        fine = occupied(grid)
        solid = ndimage.binary_fill_holes((prior & ~band) | (band & fine)) & (prior | band)
    return torch.from_numpy(solid).to(obj.device), grid


def gic_object(obj: GaussianCloud, config: GICFill = GICFill()) -> BaselineObject:
    """Isotropic Gaussians (scale = cell/2) at the cells of GIC's filled field.

    Surface cells (a face-neighbour outside the solid) take the mean SH and opacity of the nearest
    object Gaussians; the others are interior particles with zero SH and ``interior_opacity``.
    The object's own Gaussians are not kept: GIC renders its continuum.
    """
    check_fill_input(obj, "GIC fill")
    if not 0 <= config.interior_opacity < 1 or config.neighbours < 1:
        raise UserError(f"GIC fill: need 0 <= interior_opacity < 1 and neighbours >= 1, got "
                        f"{config.interior_opacity} and {config.neighbours}")
    t0 = time.perf_counter()
    solid, grid = filled_field(obj, config)
    solid_np = solid.cpu().numpy()
    surface_np = solid_np & ~ndimage.binary_erosion(solid_np, border_value=0)
    surface, interior = (grid.centres(torch.nonzero(torch.from_numpy(m).to(obj.device))) for m in
                         (surface_np, solid_np & ~surface_np))
    k = min(config.neighbours, len(obj))
    _, j = cKDTree(obj.means.detach().cpu().numpy()).query(surface.cpu().numpy(), k=k)
    j = torch.as_tensor(j.reshape(len(surface), k), device=obj.device).long()
    src = obj.detach()
    opacity = src.opacities[j].mean(1).clamp(1e-4, 1 - 1e-4)
    surf = _isotropic(surface, grid.cell / 2, torch.logit(opacity), src.sh[j].mean(1))
    if config.interior_opacity > 0 and len(interior):
        logit = math.log(config.interior_opacity / (1 - config.interior_opacity))
        inner = _isotropic(interior, grid.cell / 2, torch.full((len(interior),), logit, device=obj.device),
                           torch.zeros(len(interior), src.sh.shape[1], 3, device=obj.device))
        cloud = GaussianCloud.concat([flagged(surf, 0.0), flagged(inner, 1.0)])
        interior = no_points(obj.device)
    else:
        cloud = flagged(surf, 0.0)
    return BaselineObject(cloud, interior, time.perf_counter() - t0)


def _isotropic(points: torch.Tensor, scale: float, opacity_logits: torch.Tensor, sh: torch.Tensor) -> GaussianCloud:
    n = len(points)
    quats = torch.zeros(n, 4, device=points.device)
    quats[:, 0] = 1
    return GaussianCloud(points.float(), quats, torch.full((n, 3), math.log(scale), device=points.device),
                         opacity_logits.float(), sh.float())


# --------------------------------------------------------------------------- VR-GS


@dataclass(frozen=True)
class VRGSConfig(TextureFitConfig, GeometryRates):
    """VR-GS-style scene restoration from inpainted views only (the paper's adaptation of Jiang et al. 2024).

    The inpainter, losses, opacity and SH learning rates and SH degree are our decouple stage's
    (:class:`TextureFitConfig`); the new Gaussians also move, at 3DGS's rates (:class:`GeometryRates`, the
    centres' rate times the longest side of the object's box); the rest is VR-GS's own."""

    iterations: int = 1000
    """Optimisation steps of the new Gaussians (one inpainted view each), as ours' scene_iterations."""
    init_opacity: float = 0.5
    """Opacity of the new Gaussians at initialisation."""
    spacing: float = 1.0
    """New Gaussians are one per cube of this many times the median size of the scene Gaussians near the hole."""
    box_pad: float = 0.25
    """New Gaussians are kept inside the object's box enlarged by this fraction of its longest side."""
    see_through: bool = False
    """Also count masked pixels where the scene shows something farther than the inpainted depth as hole (the
    floor seen through a hole in a table). Off by default: the background behind an object is farther too,
    and those pixels would start Gaussians floating in the object's place."""
    depth_tolerance: float = 0.05
    """Relative depth margin of ``see_through`` and of ``carve``."""
    carve: bool = True
    """Drop new points that another view would show outside its dilated object mask, where its image shows
    the scene as it is (visibility in the masks; no 3D surface prior)."""
    alpha_threshold: float = 0.5
    """Rendered scene alpha below which a pixel shows nothing."""
    background: tuple[float, float, float] | None = None
    """Colour behind all Gaussians in the fitting renders; None: black. ``dgs bench run`` passes the
    workspace's training background, as our scene texture step uses."""

    def validate(self) -> None:
        if self.iterations < 0 or self.inpaint_dilation < 1 or self.sh_degree not in (0, 1, 2, 3):
            raise UserError("VR-GS config: need iterations >= 0, inpaint_dilation >= 1 and sh_degree in 0..3, got "
                            f"{self.iterations}, {self.inpaint_dilation} and {self.sh_degree}")
        if not 0 < self.init_opacity < 1 or not self.spacing > 0 or self.box_pad < 0:
            raise UserError("VR-GS config: need 0 < init_opacity < 1, spacing > 0 and box_pad >= 0, got "
                            f"{self.init_opacity}, {self.spacing} and {self.box_pad}")


class AllAttributes(TextureParams):
    """:class:`TextureParams` with the geometry (means, rotations, log-scales) trainable too (VR-GS optimises all)."""

    def __init__(self, cloud: GaussianCloud, config: DecoupleConfig, lrs: dict[str, float]):
        super().__init__(cloud, config)
        for name, lr in lrs.items():
            p = torch.nn.Parameter(self.geometry.pop(name).clone())
            self.params[name] = p
            self.optimizer.add_param_group({"params": [p], "lr": lr, "name": name})

    def cloud(self) -> GaussianCloud:
        p = self.params
        return GaussianCloud(p["means"], p["quats"], p["log_scales"], p["opacity_logits"],
                             torch.cat([p["sh_dc"], p["sh_rest"]], 1), dict(self.extras))


def scene_depth(scene: GaussianCloud, camera: Camera, config: VRGSConfig) -> np.ndarray:
    """The scene's unbiased depth ``[H, W]`` (eq. 2) for ``camera``; 0 where it shows nothing."""
    with torch.no_grad():
        out = render_planar(scene.means, scene.quats, scene.scales, scene.opacities,
                            torch.ones(len(scene), 1, device=scene.device), camera)
    depth = out.depth[..., 0].cpu().numpy().astype(np.float64)
    return np.where(out.alpha[..., 0].cpu().numpy() >= config.alpha_threshold, depth, 0.0)


def _hole_pixels(depth: np.ndarray, object_mask: np.ndarray, config: VRGSConfig) -> tuple[np.ndarray, np.ndarray]:
    """Object-mask pixels ``[P, 2]`` (row, col) where the scene has a hole, and their inpainted depth ``[P]``.

    The inverse of the scene's depth is inpainted over the object's pixels from their surroundings by
    biharmonic inpainting (exact for a plane, whose inverse depth is affine in the pixel coordinates;
    OpenCV's Telea mangles float images). A masked pixel is in the hole where the scene shows nothing
    there but is seen all around (an empty patch that reaches beyond the dilated mask or the image
    border is background, e.g. sky), or (``config.see_through``) where it shows something farther than
    the inpainted depth (the floor through a hole in a table). 2D only: no 3D surface prior.
    """
    seen = depth > 0
    if not seen.any():
        return np.zeros((0, 2), int), np.zeros(0)
    # every empty pixel takes its nearest seen depth, so the inpainting boundary carries depths only
    near = ndimage.distance_transform_edt(~seen, return_distances=False, return_indices=True)
    known = depth[near[0], near[1]]
    filled = 1 / np.maximum(inpaint_biharmonic(1 / known, ndimage.binary_dilation(object_mask, iterations=2)), 1e-9)
    beyond = ~ndimage.binary_dilation(object_mask, iterations=max(1, config.inpaint_dilation // 2))
    beyond[[0, -1]] = beyond[:, [0, -1]] = True
    patches, _ = ndimage.label(~seen)
    enclosed = ~seen & ~np.isin(patches, np.unique(patches[~seen & beyond]))
    farther = seen & (depth > filled * (1 + config.depth_tolerance)) if config.see_through else False
    hole = object_mask & (enclosed | farther) & (filled > 0)
    rows, cols = np.nonzero(hole)
    return np.stack([rows, cols], 1), filled[rows, cols]


def shown_outside_regions(points: np.ndarray, cameras: list[Camera], depths: list[np.ndarray],
                     regions: list[np.ndarray], tolerance: float) -> np.ndarray:
    """``[P]`` bool: the point would be seen in some view outside its (dilated) object region, in front of
    the scene there or against nothing, where that view's image shows the scene is right as it is."""
    shown = np.zeros(len(points), bool)
    for cam, depth, region in zip(cameras, depths, regions):
        c, r, z, inside = cam.pixels(points)
        d = depth[r, c]
        shown |= inside & ~region[r, c] & ((d <= 0) | (z < d * (1 - tolerance)))
    return shown


def hole_gaussians(scene: GaussianCloud, obj: GaussianCloud, cameras: list[Camera], images: list[torch.Tensor],
                   object_masks: list[np.ndarray], config: VRGSConfig) -> GaussianCloud:
    """New isotropic Gaussians in the hole: hole pixels of every view back-projected with inpainted depth,
    kept inside the object's padded box and (``config.carve``) hidden from every other view outside its
    object region, merged one per cube of the scene's Gaussian size, coloured by the (inpainted) ``images``."""
    lo, hi = obj.means.detach().min(0).values.cpu().numpy(), obj.means.detach().max(0).values.cpu().numpy()
    pad = config.box_pad * float((hi - lo).max())
    lo, hi = lo - pad, hi + pad
    depths = [scene_depth(scene, cam, config) for cam in cameras]
    points, colours = [], []
    for cam, img, m, depth in zip(cameras, images, object_masks, depths):
        if not m.any():
            continue
        pix, z = _hole_pixels(depth, np.asarray(m, bool), config)
        p = cam.backproject(pix[:, 1], pix[:, 0], z)  # pix are (row, col)
        keep = ((p >= lo) & (p <= hi)).all(1)
        points.append(p[keep])
        colours.append(img.cpu().numpy()[pix[keep, 0], pix[keep, 1]])
    if points and config.carve:
        regions = [dilate_mask(np.asarray(m, bool), config.inpaint_dilation) for m in object_masks]
        kept = [~shown_outside_regions(p, cameras, depths, regions, config.depth_tolerance) for p in points]
        points, colours = [p[k] for p, k in zip(points, kept)], [c[k] for c, k in zip(colours, kept)]
    if not points or not sum(len(p) for p in points):
        return _isotropic(torch.zeros(0, 3, device=scene.device), 1.0, torch.zeros(0, device=scene.device),
                          torch.zeros(0, num_coeffs(config.sh_degree), 3, device=scene.device))
    points, colours = np.concatenate(points), np.concatenate(colours)
    near = scene.means.detach().cpu().numpy()
    near_box = ((near >= lo) & (near <= hi)).all(1)
    sizes = scene.scales.detach().max(-1).values.cpu().numpy()
    size = float(np.median(sizes[near_box] if near_box.any() else sizes))
    cube = config.spacing * size
    _, cell_of, count = np.unique(np.floor(points / cube).astype(np.int64), axis=0, return_inverse=True,
                                  return_counts=True)
    cell_of = cell_of.reshape(-1)
    centres, rgb = (np.stack([np.bincount(cell_of, a[:, d]) for d in range(3)], 1) / count[:, None]
                    for a in (points, colours))
    n = len(centres)
    sh = torch.zeros(n, num_coeffs(config.sh_degree), 3)
    sh[:, 0] = rgb_to_sh0(torch.as_tensor(rgb, dtype=torch.float32))
    logit = math.log(config.init_opacity / (1 - config.init_opacity))
    new = _isotropic(torch.as_tensor(centres, dtype=torch.float32), cube / 2, torch.full((n,), logit), sh)
    return new.to(scene.device)


def vrgs_scene(scene: GaussianCloud, obj: GaussianCloud, cameras: list[Camera], images: list[torch.Tensor],
               object_masks: list[np.ndarray], config: VRGSConfig = VRGSConfig(), seed: int = 0,
               inpainter: Inpainter | None = None) -> tuple[GaussianCloud, float]:
    """(restored scene, seconds): the raw scene plus new hole Gaussians fitted, in every attribute, to inpainted views.

    ``images [H, W, 3]`` are the training views with the object, ``object_masks [H, W]`` its pixels
    (M_O^GT). The views are inpainted inside the dilated masks as in our §4.2.4; the new Gaussians
    start in the hole (:func:`hole_gaussians`) and are fitted with our scene texture losses, the raw
    scene rendered alongside and fixed. ``inpainter`` overrides ``config.inpainter``.
    """
    if not (len(cameras) == len(images) == len(object_masks)):
        raise UserError(f"VR-GS baseline: {len(cameras)} cameras, {len(images)} images and {len(object_masks)} "
                        "masks; give one image and one mask per camera")
    for cam, img, m in zip(cameras, images, object_masks):
        if tuple(img.shape) != (cam.height, cam.width, 3) or tuple(np.shape(m)) != (cam.height, cam.width):
            raise UserError(f"VR-GS baseline: camera {cam.name} is {cam.width}x{cam.height} but its image is "
                            f"{tuple(img.shape)} and its mask {tuple(np.shape(m))}")
    for name, cloud in (("object", obj), ("scene", scene)):
        check_fill_input(cloud, "VR-GS baseline", name)
    config.validate()
    t0 = time.perf_counter()
    inpainter = inpainter or make_inpainter(config.inpainter, config.lama_checkpoint, config.inpaint_radius)
    masks = [np.asarray(m, bool) for m in object_masks]
    views = inpaint_views([im.detach().cpu() for im in images], masks, inpainter, config.inpaint_dilation)
    scene = scene.detach()
    new = hole_gaussians(scene, obj, cameras, views.images, masks, config)
    if len(new):
        box = float((obj.means.max(0).values - obj.means.min(0).values).max())
        lrs = {"means": config.lr_means * box, "quats": config.lr_quats, "log_scales": config.lr_scales}
        shared = {f.name: getattr(config, f.name) for f in dataclasses.fields(TextureFitConfig)}
        fit = DecoupleConfig(**shared, scene_iterations=config.iterations, seed=seed)
        device = scene.device
        views.images[:] = [v.to(device) for v in views.images]
        views.masks[:] = [v.to(device) for v in views.masks]
        new = fine_tune_patch(new, scene, cameras, views, fit,
                              background=torch.tensor(config.background or (0.0, 0.0, 0.0)),
                              description="VR-GS hole", make_params=functools.partial(AllAttributes, lrs=lrs))
    scene = scene.without_extras()
    restored = GaussianCloud.concat([scene, new.without_extras()]) if len(new) else scene
    return restored, time.perf_counter() - t0
