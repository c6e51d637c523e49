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
from dataclasses import dataclass, field, replace
from functools import partial
from typing import TYPE_CHECKING

import numpy as np
import torch

from .. import log
from ..cameras import Camera
from ..errors import UserError
from ..gaussians import GaussianCloud
from ..normals import voted_normals
from ..timing import StepTimer
from .config import DecoupleConfig
from .footprint import Footprint, object_footprint, support_pixels
from .inpaint import Inpainter, make_inpainter
from .mesh2gaussians import crop_faces, mesh_to_gaussians, select_faces
from .object import CarveResult, carve_with_unce, carving_mask, isometric_gaussians, mask_votes
from .poisson import (
    ConflictReport,
    Grid,
    drop_small_components,
    indicator_field,
    interior_points,
    logistic_width,
    map_field,
    marching_cubes,
    poisson_mesh,
    resolve_conflicts,
    sample_field,
)
from .proxy import (
    LayoutView,
    ProxyPoints,
    centre_points,
    object_box,
    offset_points,
    proxy_points,
    render_layout,
    silhouette_offset,
    tsdf_voxel,
)
from .remesh import isotropic_remesh
from .scene_texture import (
    InpaintedViews,
    SupportPixels,
    fine_tune_patch,
    inpaint_views,
    texture_from_average,
    texture_from_nearest,
)
from .texture import TextureParams

if TYPE_CHECKING:
    import open3d as o3d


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
    return voted_normals(scene, cameras)


def _in_box(points: np.ndarray, lo: np.ndarray, hi: np.ndarray, scale: float) -> np.ndarray:
    c, half = (lo + hi) / 2, scale * float((hi - lo).max()) / 2
    return (np.abs(points - c) <= half).all(1)


def scene_patch(x_s: np.ndarray, grid: Grid, lo: np.ndarray, hi: np.ndarray, config: DecoupleConfig,
                footprint: Footprint | None = None):
    """M_S: marching cubes of X_S, isotropic remeshing, cropped by box [lo, hi] scaled by ``patch_crop_scale``,
    and, on a support plane, to the faces over the object's ``footprint``.

    The remeshing runs on the cut with a margin of half the box again, not on the
    whole grid's surface, which gives the same faces inside the box for less work.
    """
    verts, faces = marching_cubes(x_s, grid)
    c, half = (lo + hi) / 2, (hi - lo) / 2 * config.patch_crop_scale
    verts, faces = crop_faces(verts, faces, c - 1.5 * half - grid.cell, c + 1.5 * half + grid.cell)
    if len(faces) == 0:
        raise UserError("the scene surface does not pass under the object; nothing to patch")
    verts, faces = isotropic_remesh(verts, faces, config.remesh_edge_cells * grid.cell, config.remesh_iterations)
    verts, faces = crop_faces(verts, faces, c - half, c + half)
    if footprint is not None:  # flat on the plane: Poisson sags where it closes a wide hole (bonsai: by its band)
        verts, faces = select_faces(verts, faces, footprint.covers(verts[faces].mean(1)))
        if len(faces) == 0:
            raise UserError("the scene surface does not pass through the object's footprint on its support plane")
        verts = footprint.onto_plane(verts)
    return verts, faces


@dataclass
class FittedProxy:
    """P_O, and how far the silhouette fit moved it along its normals (none without the fit)."""

    points: ProxyPoints
    offset: float = 0.0
    offset_ious: dict[float, float] | None = None  # silhouette IoU of every offset searched


@dataclass
class PoissonField:
    """A screened Poisson surface W and its indicator X on a canonical grid."""

    mesh: o3d.geometry.TriangleMesh
    grid: Grid
    values: np.ndarray  # X [size]*3, > 0.5 inside


@dataclass
class SceneSelection:
    """Which raw scene Gaussians feed W_S, and which are object leftovers that the restored scene drops."""

    inputs: np.ndarray  # [N] bool
    leftovers: np.ndarray  # [N] bool


@dataclass
class JointFields:
    """X_S and X_O^S on the scene grid after the conflict resolution (the scene wins)."""

    scene: np.ndarray
    object_in_scene: np.ndarray
    conflicts: ConflictReport | None  # None when the joint resolution is off


@dataclass
class Patch:
    """M_S, the surface under the object, and its flattened Gaussians G_S."""

    vertices: np.ndarray  # [V, 3]
    faces: np.ndarray  # [F, 3]
    gaussians: GaussianCloud


@dataclass
class CarvingMasks:
    """The masks UNCE carves with: M_O^GT, widened by M_O^proj when ``carve_keeps_projected``."""

    masks: list[np.ndarray]  # [H, W] bool per view
    width: int | None  # the band of M_O^proj kept, in pixels (None: M_O^GT alone)
    pixels_added: int  # pixels the band added to M_O^GT, over all views


def _poisson_surface(points: np.ndarray, normals: np.ndarray, config: DecoupleConfig) -> o3d.geometry.TriangleMesh:
    """The screened Poisson surface of oriented points, without its small stray components."""
    return drop_small_components(poisson_mesh(points, normals, config.poisson_depth, config.poisson_threads),
                                 config.min_component_fraction)


def fit_to_silhouettes(proxy: ProxyPoints, voxel: float, cameras: list[Camera], object_masks: list[np.ndarray],
                       config: DecoupleConfig) -> tuple[ProxyPoints, float, dict]:
    """P_O moved along its normals by ``silhouette_offset_fraction`` of the offset (searched in TSDF voxels
    of length ``voxel``) at which its Poisson surface's silhouettes best match M_O^GT; with that offset and
    the silhouette IoU of every step searched."""
    mesh = _poisson_surface(proxy.points, proxy.normals, config)
    mesh.compute_vertex_normals()
    r = config.silhouette_offset_voxels
    steps = voxel * np.arange(-r, r + 1e-9, config.silhouette_offset_step)
    best, ious = silhouette_offset(np.asarray(mesh.vertices), np.asarray(mesh.vertex_normals),
                                   np.asarray(mesh.triangles), cameras, object_masks, steps)
    offset = config.silhouette_offset_fraction * best
    log.info(f"proxy points moved {offset:.4g} along their normals ({config.silhouette_offset_fraction:g} of "
             f"{best:.4g}; silhouette IoU {ious.get(0.0, float('nan')):.4f} -> {ious[best]:.4f} at {best:.4g})")
    return offset_points(proxy, offset), offset, ious


def layout_views(obj: GaussianCloud, scene: GaussianCloud, cameras: list[Camera], config: DecoupleConfig,
                 views: list[LayoutView] | None) -> list[LayoutView] | None:
    """The layout views (M_O^proj, D) the proxy points and the carving masks need: the given ones, else rendered."""
    if views is None and (config.proxy or config.carve_keeps_projected):
        views = [render_layout(obj, scene, c, config.mask_threshold, config.tsdf_depth)
                 for c in log.track(cameras, "rendering layout")]
    return views


def object_proxy(obj: GaussianCloud, scene: GaussianCloud, cameras: list[Camera], object_masks: list[np.ndarray],
                 views: list[LayoutView] | None, config: DecoupleConfig) -> FittedProxy:
    """(1) P_O (§4.2.2): fused from the layout views' depths and fitted to the silhouettes, or (without
    ``proxy``) the object's Gaussian centres with their voted normals."""
    if not config.proxy:
        return FittedProxy(centre_points(obj, gaussian_normals(obj, cameras)))
    proxy = proxy_points(obj, scene, cameras, config, views)
    if config.silhouette_offset and any(np.asarray(m).any() for m in object_masks):
        return FittedProxy(*fit_to_silhouettes(proxy, tsdf_voxel(*object_box(obj), config), cameras, object_masks,
                                               config))
    return FittedProxy(proxy)


def object_field(proxy: ProxyPoints, config: DecoupleConfig) -> PoissonField:
    """(2) W_O and X_O in the object's own canonical grid (§4.2.1 (1))."""
    mesh = _poisson_surface(proxy.points, proxy.normals, config)
    grid = Grid.around(proxy.points.min(0), proxy.points.max(0), 2 ** config.poisson_depth,
                       1 + 2 * config.object_grid_pad)
    return PoissonField(mesh, grid, indicator_field(mesh, grid, config.band_cells, config.band_high))


def select_scene_inputs(scene: GaussianCloud, box: tuple[np.ndarray, np.ndarray], w_o: PoissonField,
                        cameras: list[Camera], object_masks: list[np.ndarray],
                        config: DecoupleConfig) -> SceneSelection:
    """The visible scene Gaussians around the object that W_S is built from. X_O, built first, tells apart
    the scene Gaussians deep inside the object (segmentation leftovers of it), which are left out.

    A leftover must also lie inside the masks' visual hull (``leftover_hull_fraction`` of the views it projects
    into): where the object's points are open or strayed (a head on a wall, pieces of a picture frame), its
    Poisson surface closes over scene the views show beside the object, and X_O alone took 18.7k of the fox's
    wall Gaussians (``docs/decisions.md``, "Bonsai's and the fox's segment and decouple on real captures")."""
    s_pts = scene.means.cpu().numpy().astype(np.float64)
    leftovers = np.zeros(len(s_pts), bool)
    if config.drop_scene_leftovers:
        near = 1.0 / (1.0 + math.exp(config.leftover_cells / logistic_width(config.band_cells, config.band_high)))
        leftovers = sample_field(w_o.values, w_o.grid, s_pts, outside=0.0) > near  # X_O at leftover_cells outside
        views = [i for i, m in enumerate(object_masks) if np.asarray(m).any()]
        inside, seen = mask_votes(s_pts[leftovers], [cameras[i] for i in views], [object_masks[i] for i in views],
                                  config.leftover_tolerance_px)
        leftovers[leftovers] = inside >= config.leftover_hull_fraction * seen  # no view: X_O's verdict stands
    selected = (_in_box(s_pts, *box, config.scene_input_scale)
                & (scene.opacities.cpu().numpy() >= config.min_scene_opacity) & ~leftovers)
    if selected.sum() < 10:
        raise UserError("fewer than 10 visible scene Gaussians around the object: nothing to rebuild the scene from")
    return SceneSelection(selected, leftovers)


def scene_field(scene: GaussianCloud, cameras: list[Camera], selection: SceneSelection,
                grid: Grid, config: DecoupleConfig, footprint: Footprint | None = None) -> PoissonField:
    """(2) W_S and X_S in the scene's canonical ``grid`` (around the object's box, §4.2.1 (1)); with the object's
    ``footprint`` on its support plane, oriented points on the plane there join the inputs (see footprint.py)."""
    s_pts = scene.means.cpu().numpy().astype(np.float64)[selection.inputs]
    s_nrm = gaussian_normals(scene, cameras).cpu().numpy()[selection.inputs]
    if footprint is not None:
        f_pts, f_nrm = footprint.points()
        s_pts, s_nrm = np.concatenate([s_pts, f_pts]), np.concatenate([s_nrm, f_nrm])
    mesh = _poisson_surface(s_pts, s_nrm, config)
    return PoissonField(mesh, grid, indicator_field(mesh, grid, config.band_cells, config.band_high))


def joint_fields(w_s: PoissonField, w_o: PoissonField, config: DecoupleConfig) -> JointFields:
    """(2') X_O mapped onto the scene grid as X_O^S, and their conflicts resolved, the scene winning
    (§4.2.1 (2), suppl. steps 1–5)."""
    x_os = map_field(w_o.values, w_o.grid, w_s.grid)
    if not config.joint:
        return JointFields(w_s.values, x_os, None)
    return JointFields(*resolve_conflicts(w_s.values, x_os, config.curvature_tau, config.conflict_iterations,
                                          (config.band_low, config.band_high), config.carved_value))


def dense_interior(fields: JointFields, grid: Grid, config: DecoupleConfig) -> np.ndarray:
    """(3) The dense interior points of X_O^S (none without ``dense``)."""
    return interior_points(fields.object_in_scene, grid) if config.dense else np.zeros((0, 3), np.float32)


def hidden_under_object(scene: GaussianCloud, footprint: Footprint | None) -> np.ndarray:
    """``[N]`` bool: the scene Gaussians over the object's footprint on its support (:meth:`Footprint.covers`),
    which the restored scene drops for the patch. They lay hidden under the object, unseen and untrained (the
    bonsai's: 351 dark cloth Gaussians under the stand); kept, they rendered in among the patch and darkened it
    in blotches. All False without a footprint."""
    if footprint is None:
        return np.zeros(len(scene), bool)
    return footprint.covers(scene.means.detach().cpu().numpy())


def patch_under_object(fields: JointFields, grid: Grid, object_points: np.ndarray, kept_scene: GaussianCloud,
                       config: DecoupleConfig, footprint: Footprint | None = None) -> Patch:
    """(4) M_S under the object's points, as flattened Gaussians coloured from the nearest kept scene Gaussians,
    on a support plane in the average colour of its visible ring around the footprint (:meth:`Footprint.ring`,
    :func:`texture_from_average`).

    The patch learns from the scene that will be kept: leftovers of the object would colour it (the demo's
    table showed a yellow duck print) and, rendered in front of it while fine-tuning, hide it from the loss.
    Under a wide object the nearest kept Gaussians lie in the table, below the hidden top (bonsai: pale).
    """
    ring = None
    if footprint is not None:  # the box must reach down to the plane, which the object may not touch
        object_points = np.concatenate([object_points, footprint.points()[0]])
        ring = footprint.ring(kept_scene.means.cpu().numpy(), config.support_reach)
    vertices, faces = scene_patch(fields.scene, grid, object_points.min(0), object_points.max(0), config, footprint)
    gaussians = mesh_to_gaussians(vertices, faces, config.flat_scale, config.sh_degree)
    if ring is not None and ring.sum() >= RING_MIN_GAUSSIANS:
        return Patch(vertices, faces, texture_from_average(gaussians, kept_scene.subset(torch.from_numpy(ring)),
                                                           config.patch_opacity))
    return Patch(vertices, faces, texture_from_nearest(gaussians, kept_scene, config.patch_opacity))


RING_MIN_GAUSSIANS = 10
"""Fewer visible support Gaussians around the footprint than this: the patch takes its colours from the whole kept
scene, as without a plane."""


def carving_masks(object_masks: list[np.ndarray], views: list[LayoutView] | None, masks_estimated: bool,
                  config: DecoupleConfig) -> CarvingMasks:
    """(5) The masks UNCE carves G_O with (§4.2.3); a view without M_O^GT stays skipped."""
    masks = [np.asarray(m, bool) for m in object_masks]
    width = config.carving_mask_width(masks_estimated) if config.carve_keeps_projected else None
    if width is not None:
        masks = [carving_mask(m, v.object_mask, width) if m.any() else m for m, v in zip(masks, views)]
    added = sum(int(c.sum() - np.asarray(m, bool).sum()) for c, m in zip(masks, object_masks))
    return CarvingMasks(masks, width, added)


def inpainted_views(images: list[torch.Tensor], object_masks: list[np.ndarray], inpainter: Inpainter | None,
                    config: DecoupleConfig, support: SupportPixels | None = None) -> InpaintedViews:
    """(6) The training views with the object inpainted away: the targets of the scene texture (§4.2.4),
    seeded from the ``support`` pixels when the object stands on a plane (see scene_texture.py)."""
    inpainter = inpainter or make_inpainter(config.inpainter, config.lama_checkpoint, config.inpaint_radius)
    return inpaint_views([im.cpu() for im in images], [np.asarray(m, bool) for m in object_masks], inpainter,
                         config.inpaint_dilation, support)


def textured_patch(patch: GaussianCloud, kept_scene: GaussianCloud, cameras: list[Camera], targets: InpaintedViews,
                   config: DecoupleConfig, device: torch.device, background: torch.Tensor | None) -> GaussianCloud:
    """(6) The patch Gaussians fine-tuned, in front of the kept scene, to the inpainted views (§4.2.4)."""
    targets = InpaintedViews([t.to(device) for t in targets.images], [m.to(device) for m in targets.masks])
    params = partial(TextureParams, train_opacity=config.patch_opacity is None)
    return fine_tune_patch(patch.to(device), kept_scene.to(device), cameras, targets, config, background=background,
                           make_params=params)


def decouple(obj: GaussianCloud, scene: GaussianCloud, cameras: list[Camera], images: list[torch.Tensor],
             object_masks: list[np.ndarray], config: DecoupleConfig, views: list[LayoutView] | None = None,
             inpainter: Inpainter | None = None, background: torch.Tensor | None = None,
             masks_estimated: bool = False, support: tuple[np.ndarray, float] | None = None) -> DecoupleResult:
    """Restore a closed, filled object and a hole-free scene from the segmented O and S (paper §4.2).

    ``cameras``/``images`` are the training views, ``object_masks`` M_O^GT per view
    (``[H, W]`` bool), ``views`` optional pre-rendered layout views (M_O^proj, D), ``background``
    the colour the scene was trained over (black if None), behind the scene texture's renders,
    ``masks_estimated`` whether the masks are our click-GrabCut estimate (see ``projected_min_width_px``),
    ``support`` the support plane (unit normal towards the object, offset) when the segment stage found one.
    """
    config.validate()
    if not (len(cameras) == len(images) == len(object_masks)):
        raise UserError("decouple: cameras, images and object masks must have one entry per view")
    torch.manual_seed(config.seed)
    device = obj.device  # the geometry runs on the CPU (Open3D, SciPy); the fine-tuning where the clouds are
    obj, scene = obj.detach().to("cpu"), scene.detach().to("cpu")
    box = object_box(obj)
    clock = StepTimer()

    views = layout_views(obj, scene, cameras, config, views)
    proxy = object_proxy(obj, scene, cameras, object_masks, views, config)
    clock.lap("proxy")
    w_o = object_field(proxy.points, config)
    clock.lap("poisson_object")
    selection = select_scene_inputs(scene, box, w_o, cameras, object_masks, config)
    log.info(f"Poisson: scene from {int(selection.inputs.sum())} Gaussians, "
             f"object from {len(proxy.points.points)} points")
    scene_grid = Grid.around(*box, 2 ** config.poisson_depth, config.scene_grid_scale)
    footprint = None if support is None else object_footprint(proxy.points.points, *support, scene_grid.cell)
    w_s = scene_field(scene, cameras, selection, scene_grid, config, footprint)
    clock.lap("poisson_scene")
    fields = joint_fields(w_s, w_o, config)
    clock.lap("conflicts")
    dense = dense_interior(fields, w_s.grid, config)
    hidden = hidden_under_object(scene, footprint)
    kept_scene = scene.subset(torch.from_numpy(~(selection.leftovers | hidden)))
    object_points = np.concatenate([proxy.points.points, dense]) if len(dense) else proxy.points.points
    patch = patch_under_object(fields, w_s.grid, object_points, kept_scene, config, footprint)
    clock.lap("patch")
    g_o = isometric_gaussians(proxy.points.points, proxy.points.colors, dense, w_s.grid.cell, config)
    masks = carving_masks(object_masks, views, masks_estimated, config)
    carved = carve_with_unce(g_o.to(device), cameras, [im.to(device) for im in images],
                             [torch.from_numpy(m).to(device) for m in masks.masks], config)
    clock.lap("object_carving")
    support_masks = None
    if footprint is not None and config.inpaint_from_support:
        untextured = GaussianCloud.concat([kept_scene.without_extras(), patch.gaussians.without_extras()])
        photographed = GaussianCloud.concat([obj.without_extras(), scene.without_extras()])
        support_masks = support_pixels(untextured, photographed, cameras, footprint, config.support_reach)
    targets = inpainted_views(images, object_masks, inpainter, config, support_masks)
    clock.lap("inpainting")
    patch = replace(patch, gaussians=textured_patch(patch.gaussians, kept_scene, cameras, targets, config, device,
                                                    background))
    clock.lap("scene_texture")

    restored = GaussianCloud.concat([kept_scene.to(device).without_extras(), patch.gaussians.without_extras()])
    interior = carved.cloud.means[carved.cloud.extras["interior"] > 0.5].cpu().numpy()
    meshes = Meshes(_mesh_arrays(w_s.mesh), _mesh_arrays(w_o.mesh), (patch.vertices, patch.faces))
    metrics = _metrics(proxy, selection, len(dense), len(g_o), carved, masks, interior, patch, restored, w_s, w_o,
                       fields.conflicts)
    metrics["support_footprint_points"] = 0 if footprint is None else int(footprint.mask.sum())
    metrics["scene_hidden_dropped"] = int(hidden.sum())
    return DecoupleResult(carved.cloud, interior, patch.gaussians, restored, proxy.points, meshes, w_s.grid, w_o.grid,
                          fields.conflicts, {"scene": fields.scene, "object_in_scene": fields.object_in_scene},
                          clock.timings, metrics)


def _mesh_arrays(mesh: o3d.geometry.TriangleMesh) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles)


def _metrics(proxy: FittedProxy, selection: SceneSelection, dense_points: int, initial_gaussians: int,
             carved: CarveResult, masks: CarvingMasks, interior: np.ndarray, patch: Patch, restored: GaussianCloud,
             w_s: PoissonField, w_o: PoissonField, conflicts: ConflictReport | None) -> dict:
    """The counts of every step, for the stage's report."""
    return {
        "proxy_points": len(proxy.points.points), "proxy_fused_points": proxy.points.fused,
        "proxy_offset": proxy.offset,
        "proxy_offset_silhouette_iou": [[d, iou] for d, iou in proxy.offset_ious.items()] if proxy.offset_ious
        else None,
        "scene_poisson_inputs": int(selection.inputs.sum()), "scene_leftovers_dropped": int(selection.leftovers.sum()),
        "dense_points": dense_points,
        "object_gaussians_initial": initial_gaussians, "object_gaussians": len(carved.cloud), "pruned": carved.pruned,
        "interior_points_kept": len(interior), "patch_gaussians": len(patch.gaussians), "patch_faces": len(patch.faces),
        "scene_gaussians": len(restored), "grid_cell_scene": w_s.grid.cell, "grid_cell_object": w_o.grid.cell,
        "isometric_scale": float(carved.cloud.scales[0, 0]) if len(carved.cloud) else None,
        "carving_final_psnr": carved.final_psnr, "carving_held_out": carved.held_out,
        "carving_mask_width_px": masks.width,
        "carving_pixels_added": masks.pixels_added,
        "conflicts": conflicts.to_json() if conflicts else None,
    }
