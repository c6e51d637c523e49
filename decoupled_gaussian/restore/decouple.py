"""Object–scene restoration as one library function on typed values (paper §4.2).

``decouple(obj, scene, cameras, images, object_masks, config)`` runs, in order:
proxy points P_O (§4.2.2), the joint Poisson fields W_S, W_O and their conflict
resolution (§4.2.1, suppl.), the dense interior P_O, the scene patch M_S as
flattened Gaussians (suppl. Mesh2Gaussians), G_O carved by UNCE (§4.2.3), and
the patch texture from inpainted views (§4.2.4). The workspace wrapper is
:mod:`.stage`.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from .. import log
from ..cameras import Camera
from ..errors import UserError
from ..gaussians import GaussianCloud
from .config import DecoupleConfig
from .inpaint import Inpainter, make_inpainter
from .mesh2gaussians import crop_faces, isotropic_remesh, mesh_to_gaussians
from .object import carve_with_unce, carving_mask, isometric_gaussians
from .poisson import (ConflictReport, Grid, drop_small_components, indicator_field, interior_points, logistic_width,
                      map_field, marching_cubes, poisson_mesh, resolve_conflicts, sample_field)
from .proxy import (LayoutView, ProxyPoints, centre_points, object_box, offset_points, proxy_points, render_layout,
                    silhouette_offset, tsdf_voxel)
from .scene_texture import InpaintedViews, fine_tune_patch, inpaint_views, texture_from_nearest


@dataclass
class Meshes:
    """Intermediate surfaces for inspection, as (vertices [V, 3], faces [F, 3]) in world coordinates."""

    scene_poisson: tuple[np.ndarray, np.ndarray]
    object_poisson: tuple[np.ndarray, np.ndarray]
    patch: tuple[np.ndarray, np.ndarray]


@dataclass
class DecoupleResult:
    object: GaussianCloud  # G_O after carving; extras['interior'] marks the dense interior
    interior: np.ndarray  # [M, 3] dense interior points that survived carving (for simulation)
    patch: GaussianCloud  # G_S: flattened patch Gaussians, textured
    scene: GaussianCloud  # raw S + patch
    proxy: ProxyPoints
    meshes: Meshes
    scene_grid: Grid
    object_grid: Grid
    conflicts: ConflictReport | None
    fields: dict[str, np.ndarray]  # 'scene' X_S and 'object_in_scene' X_O^S on scene_grid, after resolution
    timings: dict = field(default_factory=dict)
    metrics: dict = field(default_factory=dict)


def gaussian_normals(scene: GaussianCloud, cameras: list[Camera]) -> torch.Tensor:
    """View-voted normals of flattened Gaussians (suppl. "Normals Disambiguities"), from the PLY when present."""
    if "normals" in scene.extras:
        return scene.extras["normals"]
    from ..prepare.normals import voted_normals

    return voted_normals(scene, cameras)


def _in_box(points: np.ndarray, lo: np.ndarray, hi: np.ndarray, scale: float) -> np.ndarray:
    c, half = (lo + hi) / 2, scale * float((hi - lo).max()) / 2
    return (np.abs(points - c) <= half).all(1)


def scene_patch(x_s: np.ndarray, grid: Grid, lo: np.ndarray, hi: np.ndarray, config: DecoupleConfig):
    """M_S: marching cubes of X_S, isotropic remeshing, cropped by box [lo, hi] scaled by ``patch_crop_scale``.

    The remeshing runs on the cut with a margin of half the box again, not on the
    whole grid's surface, which gives the same faces inside the box for less work.
    """
    verts, faces = marching_cubes(x_s, grid)
    c, half = (lo + hi) / 2, (hi - lo) / 2 * config.patch_crop_scale
    verts, faces = crop_faces(verts, faces, c - 1.5 * half - grid.cell, c + 1.5 * half + grid.cell)
    if len(faces) == 0:
        raise UserError("the scene surface does not pass under the object; nothing to patch")
    verts, faces = isotropic_remesh(verts, faces, config.remesh_edge_cells * grid.cell, config.remesh_iterations)
    return crop_faces(verts, faces, c - half, c + half)


def fit_to_silhouettes(proxy: ProxyPoints, voxel: float, cameras: list[Camera], object_masks: list[np.ndarray],
                       config: DecoupleConfig) -> tuple[ProxyPoints, float, dict]:
    """P_O moved along its normals by ``silhouette_offset_fraction`` of the offset (searched in TSDF voxels
    of length ``voxel``) at which its Poisson surface's silhouettes best match M_O^GT; with that offset and
    the silhouette IoU of every step searched."""
    mesh = drop_small_components(poisson_mesh(proxy.points, proxy.normals, config.poisson_depth,
                                              config.poisson_threads), config.min_component_fraction)
    mesh.compute_vertex_normals()
    r = config.silhouette_offset_voxels
    steps = voxel * np.arange(-r, r + 1e-9, config.silhouette_offset_step)
    best, ious = silhouette_offset(np.asarray(mesh.vertices), np.asarray(mesh.vertex_normals),
                                   np.asarray(mesh.triangles), cameras, object_masks, steps)
    offset = config.silhouette_offset_fraction * best
    log.info(f"proxy points moved {offset:.4g} along their normals ({config.silhouette_offset_fraction:g} of "
             f"{best:.4g}; silhouette IoU {ious.get(0.0, float('nan')):.4f} -> {ious[best]:.4f} at {best:.4g})")
    return offset_points(proxy, offset), offset, ious


def decouple(obj: GaussianCloud, scene: GaussianCloud, cameras: list[Camera], images: list[torch.Tensor],
             object_masks: list[np.ndarray], config: DecoupleConfig, views: list[LayoutView] | None = None,
             inpainter: Inpainter | None = None, background: torch.Tensor | None = None,
             masks_estimated: bool = False) -> DecoupleResult:
    """Restore a closed, filled object and a hole-free scene from the segmented O and S (paper §4.2).

    ``cameras``/``images`` are the training views, ``object_masks`` M_O^GT per view
    (``[H, W]`` bool), ``views`` optional pre-rendered layout views (M_O^proj, D), ``background``
    the colour the scene was trained over (black if None), behind the scene texture's renders,
    ``masks_estimated`` whether the masks are our click-GrabCut estimate (see ``projected_min_width_px``).
    """
    config.validate()
    if not (len(cameras) == len(images) == len(object_masks)):
        raise UserError("decouple: cameras, images and object masks must have one entry per view")
    torch.manual_seed(config.seed)
    device = obj.device  # the geometry runs on the CPU (Open3D, SciPy); the fine-tuning where the clouds are
    obj, scene = obj.detach().to("cpu"), scene.detach().to("cpu")
    images_d = [im.to(device) for im in images]
    timings: dict[str, float] = {}
    t0 = time.time()

    def lap(name: str) -> None:
        nonlocal t0
        timings[f"{name}_s"] = time.time() - t0
        t0 = time.time()

    # (1) proxy points P_O (§4.2.2)
    if views is None and (config.proxy or config.carve_keeps_projected):
        views = [render_layout(obj, scene, c, config.mask_threshold, config.tsdf_depth)
                 for c in log.track(cameras, "rendering layout")]
    offset, offset_ious = 0.0, None
    if config.proxy:
        proxy = proxy_points(obj, scene, cameras, config, views)
        if config.silhouette_offset and any(np.asarray(m).any() for m in object_masks):
            proxy, offset, offset_ious = fit_to_silhouettes(proxy, tsdf_voxel(*object_box(obj), config), cameras,
                                                            object_masks, config)
    else:
        proxy = centre_points(obj, gaussian_normals(obj, cameras))
    lap("proxy")

    # (2) Poisson fields in their own canonical grids (§4.2.1 (1)); the object's first, so that scene
    # Gaussians deep inside it (segmentation leftovers of the object) can be told apart
    n = 2 ** config.poisson_depth
    lo, hi = object_box(obj)
    mesh_o = drop_small_components(poisson_mesh(proxy.points, proxy.normals, config.poisson_depth,
                                                config.poisson_threads), config.min_component_fraction)
    grid_o = Grid.around(proxy.points.min(0), proxy.points.max(0), n, 1 + 2 * config.object_grid_pad)
    x_o = indicator_field(mesh_o, grid_o, config.band_cells, config.band_high)
    lap("poisson_object")
    s_pts = scene.means.cpu().numpy().astype(np.float64)
    leftovers = np.zeros(len(s_pts), bool)
    if config.drop_scene_leftovers:
        near = 1.0 / (1.0 + math.exp(config.leftover_cells / logistic_width(config.band_cells, config.band_high)))
        leftovers = sample_field(x_o, grid_o, s_pts, outside=0.0) > near  # X_O at leftover_cells outside
    s_sel = (_in_box(s_pts, lo, hi, config.scene_input_scale) & (scene.opacities.cpu().numpy() >= config.min_scene_opacity)
             & ~leftovers)
    if s_sel.sum() < 10:
        raise UserError("fewer than 10 visible scene Gaussians around the object: nothing to rebuild the scene from")
    log.info(f"Poisson: scene from {int(s_sel.sum())} Gaussians, object from {len(proxy.points)} points")
    s_nrm = gaussian_normals(scene, cameras).cpu().numpy()[s_sel]
    mesh_s = drop_small_components(poisson_mesh(s_pts[s_sel], s_nrm, config.poisson_depth, config.poisson_threads),
                                   config.min_component_fraction)
    grid_s = Grid.around(lo, hi, n, config.scene_grid_scale)
    x_s = indicator_field(mesh_s, grid_s, config.band_cells, config.band_high)
    lap("poisson_scene")

    # (2') X_O → X_O^S and conflicts, the scene wins (§4.2.1 (2), suppl. steps 1–5)
    x_os = map_field(x_o, grid_o, grid_s)
    conflicts = None
    if config.joint:
        x_s, x_os, conflicts = resolve_conflicts(x_s, x_os, config.curvature_tau, config.conflict_iterations,
                                                 (config.band_low, config.band_high), config.carved_value)
    lap("conflicts")

    # (3) dense interior points, (4) scene patch and its flattened Gaussians
    dense = interior_points(x_os, grid_s) if config.dense else np.zeros((0, 3), np.float32)
    both = np.concatenate([proxy.points, dense]) if len(dense) else proxy.points
    pv, pf = scene_patch(x_s, grid_s, both.min(0), both.max(0), config)
    # the patch learns from the scene that will be kept: leftovers of the object would colour it (the demo's
    # table showed a yellow duck print) and, rendered in front of it while fine-tuning, hide it from the loss
    kept_scene = scene.subset(torch.from_numpy(~leftovers))
    patch = texture_from_nearest(mesh_to_gaussians(pv, pf, config.flat_scale, config.sh_degree), kept_scene)
    lap("patch")

    # (5) object Gaussians carved by UNCE (§4.2.3)
    g_o = isometric_gaussians(proxy.points, proxy.colors, dense, grid_s.cell, config)
    carve_masks = [np.asarray(m, bool) for m in object_masks]
    width = config.carving_mask_width(masks_estimated) if config.carve_keeps_projected else None
    if width is not None:  # a view with no M_O^GT stays skipped
        carve_masks = [carving_mask(m, v.object_mask, width) if m.any() else m for m, v in zip(carve_masks, views)]
    added = sum(int(c.sum() - np.asarray(m, bool).sum()) for c, m in zip(carve_masks, object_masks))
    masks_t = [torch.from_numpy(m).to(device) for m in carve_masks]
    carved = carve_with_unce(g_o.to(device), cameras, images_d, masks_t, config)
    lap("object_carving")

    # (6) scene texture from inpainted views (§4.2.4)
    inpainter = inpainter or make_inpainter(config.inpainter, config.lama_checkpoint, config.inpaint_radius)
    targets = inpaint_views([im.cpu() for im in images], [np.asarray(m, bool) for m in object_masks], inpainter,
                            config.inpaint_dilation)
    lap("inpainting")
    targets = InpaintedViews([t.to(device) for t in targets.images], [m.to(device) for m in targets.masks])
    patch = fine_tune_patch(patch.to(device), kept_scene.to(device), cameras, targets, config, background=background)
    lap("scene_texture")

    restored = GaussianCloud.concat([kept_scene.to(device).without_extras(), patch.without_extras()])
    interior = carved.cloud.means[carved.cloud.extras["interior"] > 0.5].cpu().numpy()
    meshes = Meshes((np.asarray(mesh_s.vertices), np.asarray(mesh_s.triangles)),
                    (np.asarray(mesh_o.vertices), np.asarray(mesh_o.triangles)), (pv, pf))
    metrics = {
        "proxy_points": len(proxy.points), "proxy_fused_points": proxy.fused, "proxy_offset": offset,
        "proxy_offset_silhouette_iou": [[d, iou] for d, iou in offset_ious.items()] if offset_ious else None,
        "scene_poisson_inputs": int(s_sel.sum()), "scene_leftovers_dropped": int(leftovers.sum()),
        "dense_points": len(dense),
        "object_gaussians_initial": len(g_o), "object_gaussians": len(carved.cloud), "pruned": carved.pruned,
        "interior_points_kept": len(interior), "patch_gaussians": len(patch), "patch_faces": len(pf),
        "scene_gaussians": len(restored), "grid_cell_scene": grid_s.cell, "grid_cell_object": grid_o.cell,
        "isometric_scale": float(carved.cloud.scales[0, 0]) if len(carved.cloud) else None,
        "carving_final_psnr": carved.final_psnr, "carving_mask_width_px": width, "carving_pixels_added": added,
        "conflicts": conflicts.to_json() if conflicts else None,
    }
    return DecoupleResult(carved.cloud, interior, patch, restored, proxy, meshes, grid_s, grid_o, conflicts,
                          {"scene": x_s, "object_in_scene": x_os}, timings, metrics)
