"""Proxy points P_O by TSDF fusion of unbiased depth (paper §4.2.2).

Gaussian centres sit off the surface they render (α-blending), so the object
surface is taken from what the views see: the whole layout O ∪ S is rendered
(RGB and the PGSR unbiased depth D of eq. 2) in every training view, the depth
is kept only inside the projected object mask M_O^proj, and Open3D's TSDF
fusion over a cube around the object's box integrates it. The fused points
near the mask's border belong to the scene (boundary smearing); each point
inherits the label of its nearest raw Gaussian and only those nearest to an
object Gaussian stay.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from .. import log
from ..cameras import Camera
from ..errors import UserError
from ..gaussians import GaussianCloud
from ..render.helpers import camera_tensors, render_planar, sh_colors
from ..render.rasterize import rasterize
from ..sh import sh0_to_rgb
from .config import DecoupleConfig


@dataclass
class ProxyPoints:
    points: np.ndarray  # [M, 3]
    normals: np.ndarray  # [M, 3] outward (TSDF gradient)
    colors: np.ndarray  # [M, 3] in [0, 1]
    fused: int  # points out of the TSDF before the label filter


@dataclass
class LayoutView:
    """One training view of the whole layout: colour, unbiased depth, projected object mask."""

    rgb: np.ndarray  # [H, W, 3] float32 in [0, 1]
    depth: np.ndarray  # [H, W] float32 camera z, 0 where undefined
    object_mask: np.ndarray  # [H, W] bool, M_O^proj


@torch.no_grad()
def render_layout(obj: GaussianCloud, scene: GaussianCloud, cam: Camera, threshold: float,
                  depth: str = "unbiased") -> LayoutView:
    """RGB and depth of O ∪ S (``depth``: 'unbiased' D of eq. 2 or 'median', see
    :class:`DecoupleConfig`), and M_O^proj (the other Gaussians at zero opacity) for one view."""
    both = GaussianCloud.concat([obj.without_extras(), scene.without_extras()])
    viewmat, K, w, h = camera_tensors(cam)  # on the host, where the rasterizer reads the camera
    out = render_planar(both.means, both.quats, both.scales, both.opacities,
                        sh_colors(both.means, both.sh[:, :1], both.sh[:, 1:], viewmat), cam)
    _, alpha, _ = rasterize(obj.means, obj.quats, obj.scales, obj.opacities,
                            torch.ones(len(obj), 1, device=obj.device), viewmat, K, w, h)
    d = out.median_depth if depth == "median" else out.depth
    return LayoutView(out.image.clamp(0, 1).cpu().numpy(), d[..., 0].cpu().numpy(),
                      alpha[..., 0].cpu().numpy() > threshold)



def object_box(obj: GaussianCloud, quantile: float = 0.005) -> tuple[np.ndarray, np.ndarray]:
    """The object's box from its centres' 0.5 and 99.5 percentiles (a few strays do not inflate it)."""
    p = obj.means.detach().cpu().numpy().astype(np.float64)
    return np.quantile(p, quantile, axis=0), np.quantile(p, 1 - quantile, axis=0)


def tsdf_voxel(lo: np.ndarray, hi: np.ndarray, config: DecoupleConfig) -> float:
    """Voxel length of the TSDF cube around box [lo, hi]."""
    return float((hi - lo).max()) * (1 + 2 * config.tsdf_box_pad) / config.tsdf_resolution


def fuse_tsdf(views: list[LayoutView], cameras: list[Camera], lo: np.ndarray, hi: np.ndarray,
              config: DecoupleConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points, normals and colours of Open3D's uniform TSDF over the cube around box [lo, hi]."""
    import open3d as o3d

    voxel = tsdf_voxel(lo, hi, config)
    side = voxel * config.tsdf_resolution
    origin = (lo + hi) / 2 - side / 2
    volume = o3d.pipelines.integration.UniformTSDFVolume(
        length=side, resolution=config.tsdf_resolution, sdf_trunc=config.tsdf_trunc_voxels * voxel,
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8, origin=origin.reshape(3, 1))
    fused = 0
    for view, cam in log.track(list(zip(views, cameras)), "TSDF fusion"):
        depth = np.where(view.object_mask, view.depth, 0.0).astype(np.float32)
        if not (depth > 0).any():
            continue
        fused += 1
        color = o3d.geometry.Image(np.ascontiguousarray((view.rgb * 255).round().astype(np.uint8)))
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            color, o3d.geometry.Image(depth), depth_scale=1.0, depth_trunc=1e9, convert_rgb_to_intensity=False)
        # Open3D puts pixel (u, v) at u, v; ours are at u + 0.5, v + 0.5
        intr = o3d.camera.PinholeCameraIntrinsic(cam.width, cam.height, cam.fx, cam.fy, cam.cx - 0.5, cam.cy - 0.5)
        volume.integrate(rgbd, intr, np.asarray(cam.world_to_camera, np.float64))
    pcd = volume.extract_point_cloud()
    if fused == 0:
        raise UserError("TSDF fusion: the projected object masks hold no rendered depth in any view")
    if len(pcd.points) == 0:
        raise UserError(f"TSDF fusion of the object's depth in {fused} views found no surface at tsdf_resolution "
                        f"{config.tsdf_resolution} (voxel {voxel:.3g}); try a finer --tsdf-resolution")
    return np.asarray(pcd.points), np.asarray(pcd.normals), np.asarray(pcd.colors)


def keep_object_points(points: np.ndarray, obj: GaussianCloud, scene: GaussianCloud, max_distance: float) -> np.ndarray:
    """``[M]`` bool: the point's nearest raw Gaussian (of O ∪ S) is an object Gaussian, within ``max_distance``.

    The distance bound is our post-processing (the paper defers to PGSR's): a
    silhouette pixel whose depth blends the object's rim with the background
    fuses into a floating point beside the object, nearer to it than to the scene.
    """
    o = obj.means.detach().cpu().numpy()
    s = scene.means.detach().cpu().numpy()
    d, j = cKDTree(np.concatenate([o, s])).query(points)
    return (j < len(o)) & (d <= max_distance)


def proxy_points(obj: GaussianCloud, scene: GaussianCloud, cameras: list[Camera], config: DecoupleConfig,
                 views: list[LayoutView] | None = None) -> ProxyPoints:
    """P_O (§4.2.2): TSDF fusion of D ∘ M_O^proj, then the nearest-Gaussian label filter."""
    if views is None:
        views = [render_layout(obj, scene, c, config.mask_threshold, config.tsdf_depth)
                 for c in log.track(cameras, "rendering layout")]
    lo, hi = object_box(obj)
    pts, nrm, col = fuse_tsdf(views, cameras, lo, hi, config)
    voxel = tsdf_voxel(lo, hi, config)
    keep = keep_object_points(pts, obj, scene, config.proxy_max_voxels * voxel)
    if keep.sum() < 10:
        raise UserError(f"only {int(keep.sum())} fused points lie nearest to object Gaussians; the segmentation "
                        "or the projected masks look wrong")
    return ProxyPoints(pts[keep].astype(np.float32), nrm[keep].astype(np.float32), col[keep].astype(np.float32),
                       len(pts))


def _mask_rays(cam: Camera, mask: np.ndarray, pad: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """World rays ``[R, 6]`` (origin, direction with camera z = 1) through the pixel centres of the mask's
    bounding box padded by ``pad`` of its size, and the mask there ``[R]``."""
    v, u = np.nonzero(mask)
    h, w = mask.shape
    mu, mv = int(pad * (u.max() - u.min())) + 2, int(pad * (v.max() - v.min())) + 2
    u0, u1, v0, v1 = max(u.min() - mu, 0), min(u.max() + mu + 1, w), max(v.min() - mv, 0), min(v.max() + mv + 1, h)
    vv, uu = np.mgrid[v0:v1, u0:u1]
    pix = np.stack([uu + 0.5, vv + 0.5, np.ones_like(uu)], -1).reshape(-1, 3).astype(np.float64)
    E = np.asarray(cam.world_to_camera, np.float64)
    dirs = pix @ np.linalg.inv(np.asarray(cam.K, np.float64)).T @ E[:3, :3]  # Rᵀ K⁻¹ p̃, as row vectors
    origin = np.broadcast_to(-E[:3, :3].T @ E[:3, 3], dirs.shape)
    return np.concatenate([origin, dirs], 1).astype(np.float32), mask[v0:v1, u0:u1].reshape(-1)


def silhouette_offset(vertices: np.ndarray, normals: np.ndarray, triangles: np.ndarray, cameras: list[Camera],
                      masks: list[np.ndarray], steps: np.ndarray) -> tuple[float, dict]:
    """The offset δ along the outward vertex normals (one of ``steps``) whose mesh silhouettes best match
    the object masks M_O^GT (IoU pooled over the views with a mask), and the IoU of each step.

    Why: Gaussian centres, and so the planes of PGSR's depth, sit inside the surface by about a splat's
    radius where the capture is coarse, while the splats' extent keeps the silhouettes right (duck/table at
    128 px: depth 5.4 mm too far on the duck, the fused surface 3.7 mm inside it; 1 px ≈ 4.6 mm there).
    The masks are the independent evidence of where the surface ends, so the fused surface moves to them.
    """
    import open3d as o3d

    rays, inside = zip(*[_mask_rays(c, np.asarray(m, bool)) for c, m in zip(cameras, masks) if np.asarray(m).any()])
    rays, inside = o3d.core.Tensor(np.concatenate(rays)), np.concatenate(inside)
    faces = o3d.core.Tensor(np.asarray(triangles, np.uint32))
    ious = {}
    for delta in steps:
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor((vertices + delta * normals).astype(np.float32)), faces)
        hit = np.isfinite(scene.cast_rays(rays)["t_hit"].numpy())
        ious[float(delta)] = float((hit & inside).sum() / max(int((hit | inside).sum()), 1))
    return max(ious, key=ious.get), ious


def offset_points(proxy: ProxyPoints, delta: float) -> ProxyPoints:
    """P_O moved by ``delta`` along its outward normals."""
    return ProxyPoints((proxy.points + delta * proxy.normals).astype(np.float32), proxy.normals, proxy.colors,
                       proxy.fused)


def centre_points(obj: GaussianCloud, normals: torch.Tensor) -> ProxyPoints:
    """The --no-proxy ablation: object Gaussian centres, their voted normals and DC colours."""
    rgb = sh0_to_rgb(obj.sh[:, 0].detach()).clamp(0, 1).cpu().numpy()
    p = obj.means.detach().cpu().numpy()
    return ProxyPoints(p.astype(np.float32), normals.detach().cpu().numpy().astype(np.float32),
                       rgb.astype(np.float32), len(p))
