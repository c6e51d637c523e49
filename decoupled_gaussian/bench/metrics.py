"""The decoupling benchmark's metrics (paper §5.3, Table 3), one implementation each.

Images are ``[H, W, 3]`` float tensors in [0, 1]. Geometry is NumPy float64 in
world units. Masked PSNR pools the squared error of all masked pixels of all
views into one MSE (a view with a small hole does not weigh as much as one with
a big hole); masked SSIM is the mean of the SSIM map over the masked pixels.
"""
from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import torch
from scipy.spatial import cKDTree

from ..gaussians import GaussianCloud
from ..render.helpers import render_sh
from ..render.losses import ssim_map
from .fid import fid


def render_rgb(cloud: GaussianCloud, cam, background: torch.Tensor | None = None) -> torch.Tensor:
    """The colour render ``[H, W, 3]`` of a cloud, clamped to [0, 1], without gradients."""
    with torch.no_grad():
        return render_sh(cloud.means, cloud.quats, cloud.scales, cloud.opacities, cloud.sh, cam,
                         background=background)[0].clamp(0, 1)


def psnr_from_mse(mse: float) -> float:
    return float(-10 * math.log10(max(mse, 1e-12)))


def pooled_psnr(renders, truths, regions=None) -> float:
    """PSNR of one MSE over the (masked) pixels of all views; ``regions`` are ``[H, W]`` bool or None."""
    se, n = 0.0, 0
    for i, (r, t) in enumerate(zip(renders, truths)):
        err = (r - t) ** 2
        if regions is not None:
            err = err[regions[i]]
        se, n = se + float(err.sum()), n + err.numel()
    return psnr_from_mse(se / max(n, 1))


def masked_ssim(renders, truths, regions=None) -> float:
    """Mean SSIM over the (masked) pixels of all views."""
    total, n = 0.0, 0
    for i, (r, t) in enumerate(zip(renders, truths)):
        s = ssim_map(r, t).mean(-1)
        if regions is not None:
            s = s[regions[i]]
        total, n = total + float(s.sum()), n + s.numel()
    return float(np.clip(total / max(n, 1), 0.0, 1.0)) if n else float("nan")


def _lpips_input(x: torch.Tensor) -> torch.Tensor:
    """``[H, W, 3]`` in [0, 1] -> ``[1, 3, H, W]`` in [-1, 1], as LPIPS takes images."""
    return x.permute(2, 0, 1)[None] * 2 - 1


def truth_outside(renders, truths, regions=None) -> list[torch.Tensor]:
    """The renders with the pixels outside ``regions`` replaced by the truth's, so that a network metric
    without a mask of its own (LPIPS, FID) sees only the masked pixels differ."""
    if regions is None:
        return list(renders)
    out = []
    for r, t, region in zip(renders, truths, regions, strict=True):
        m = region[..., None].to(r)
        out.append(r * m + t * (1 - m))
    return out


def mean_lpips(net, renders, truths, regions=None) -> float:
    """Mean LPIPS of each render against its truth, over the masked pixels (:func:`truth_outside`)."""
    vals = []
    for r, t in zip(truth_outside(renders, truths, regions), truths):
        with torch.no_grad():
            vals.append(float(net(_lpips_input(r), _lpips_input(t)).mean()))
    return float(np.mean(vals))


def masked_fid(net, renders, truths, regions=None) -> float | None:
    """FID of the renders against their truths, over the masked pixels (:func:`truth_outside`)."""
    return fid(net, truth_outside(renders, truths, regions), truths)


def masked_psnr(cloud: GaussianCloud, cams, truths, regions, background: torch.Tensor | None = None) -> float:
    """PSNR of a cloud's renders (over ``background``) over the union of the masked pixels of all views."""
    keep = [i for i, m in enumerate(regions) if m.any()]
    return pooled_psnr([render_rgb(cloud, cams[i], background) for i in keep], [truths[i] for i in keep],
                       [regions[i] for i in keep])


def sample_mesh(path: Path, count: int):
    """The mesh and ``count`` points sampled uniformly on it (fixed seed)."""
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(str(path))
    o3d.utility.random.seed(0)
    return mesh, np.asarray(mesh.sample_points_uniformly(count).points)


def support_under(path: Path, lo: np.ndarray, hi: np.ndarray, n: int = 200) -> np.ndarray:
    """Where vertical rays (−z) over the box's footprint [lo, hi] first hit the mesh: ``[M, 3]``."""
    import open3d as o3d

    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(o3d.io.read_triangle_mesh(str(path))))
    x, y = np.meshgrid(np.linspace(lo[0], hi[0], n), np.linspace(lo[1], hi[1], n))
    rays = np.c_[x.ravel(), y.ravel(), np.full(x.size, hi[2] + 0.1), np.zeros((x.size, 2)), -np.ones(x.size)]
    t = rc.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
    ok = np.isfinite(t)
    return rays[ok, :3] + t[ok, None] * rays[ok, 3:]


def chamfer(a: np.ndarray, b: np.ndarray) -> dict:
    """Mean nearest-neighbour distances a→b, b→a and their average (the symmetric Chamfer distance)."""
    da, _ = cKDTree(b).query(a)
    db, _ = cKDTree(a).query(b)
    return {"a_to_b": float(da.mean()), "b_to_a": float(db.mean()), "mean": float((da.mean() + db.mean()) / 2)}


def object_chamfer(centres: np.ndarray, mesh, samples: np.ndarray, height: float) -> dict:
    """Centres against a GT mesh; ``*_solid`` counts a centre inside the mesh as distance 0 (filling is not an
    error)."""
    import open3d as o3d

    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    q = o3d.core.Tensor(centres.astype(np.float32))
    d_surface = rc.compute_distance(q).numpy()
    inside = rc.compute_occupancy(q, nsamples=3).numpy() > 0.5
    back, _ = cKDTree(centres).query(samples)
    c = {"centres_to_surface": float(d_surface.mean()),
         "centres_to_solid": float(np.where(inside, 0, d_surface).mean()),
         "surface_to_centres": float(back.mean())}
    c["chamfer_surface"] = (c["centres_to_surface"] + c["surface_to_centres"]) / 2 / height
    c["chamfer_solid"] = (c["centres_to_solid"] + c["surface_to_centres"]) / 2 / height
    return c


def gt_object_gaussians(means: np.ndarray, mesh_path: Path, height: float, fraction: float = 0.02) -> np.ndarray:
    """``[N]`` bool: centre inside the GT mesh or within ``fraction`` × height of its surface."""
    import open3d as o3d

    mesh = o3d.t.io.read_triangle_mesh(str(mesh_path))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    sd = scene.compute_signed_distance(o3d.core.Tensor(means.astype(np.float32))).numpy()
    return sd <= fraction * height


def kabsch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The rotation ``R [3, 3]`` that best maps centred points ``a`` onto centred ``b`` (least squares)."""
    a, b = a - a.mean(0), b - b.mean(0)
    u, _, vt = np.linalg.svd(a.T @ b)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    return vt.T @ np.diag([1.0, 1.0, d]) @ u.T


def rotation_angle_deg(R: np.ndarray) -> float:
    """The angle of a rotation matrix, in [0, 180] degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def rest_pose_error(start: np.ndarray, end: np.ndarray, gt_start: np.ndarray,
                    gt_end: np.ndarray) -> tuple[float, float]:
    """(centroid distance, rotation angle in degrees) between a drop's final pose and the GT drop's.

    Each drop's rotation is the Kabsch fit of its own points from the first to
    the last frame; the error is the angle of R R_gtᵀ.
    """
    pos = float(np.linalg.norm(end.mean(0) - gt_end.mean(0)))
    R, R_gt = kabsch(start, end), kabsch(gt_start, gt_end)
    return pos, rotation_angle_deg(R @ R_gt.T)


def dis_flow(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Dense optical flow ``[H, W, 2]`` from RGB uint8 image a to b (OpenCV DIS, medium preset)."""
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    g = [cv2.cvtColor(np.ascontiguousarray(x), cv2.COLOR_RGB2GRAY) for x in (a, b)]
    return dis.calc(g[0], g[1], None)


def flow_epe(frames: list[np.ndarray], gt_frames: list[np.ndarray]) -> float:
    """Mean endpoint error (pixels) of the flow between consecutive frames against the GT sequence's flow."""
    errs = [np.linalg.norm(dis_flow(frames[i], frames[i + 1]) - dis_flow(gt_frames[i], gt_frames[i + 1]),
                           axis=-1).mean()
            for i in range(len(frames) - 1)]
    return float(np.mean(errs)) if errs else 0.0


def flow_image(flow: np.ndarray, scale: float) -> torch.Tensor:
    """A flow ``[H, W, 2]`` as a colour image ``[H, W, 3]`` in [0, 1]: hue the direction, value the length
    over ``scale`` (clipped at 1), full saturation; Motion-FID is FID on these (paper §5.3)."""
    length, angle = cv2.cartToPolar(flow[..., 0].astype(np.float32), flow[..., 1].astype(np.float32))
    hsv = np.stack([angle * (180 / np.pi), np.ones_like(length), np.clip(length / scale, 0, 1)], -1)
    return torch.from_numpy(cv2.cvtColor(hsv.astype(np.float32), cv2.COLOR_HSV2RGB))


def motion_fid(net, videos: np.ndarray, gt_videos: np.ndarray) -> float | None:
    """FID of the colourised flows between consecutive frames of each view's video ``[V, T, H, W, 3]``
    (uint8) against the GT videos' (paper §5.3; it colourises RAFT's flow, ours is DIS, as for the EPE).
    All are coloured on one scale, the GT's longest flow vector (at least 1 px), so a motion too fast or
    too slow shows as too bright or too dark."""
    def flows(video):
        return [dis_flow(video[i], video[i + 1]) for i in range(len(video) - 1)]

    ours, truth = [f for v in videos for f in flows(v)], [f for v in gt_videos for f in flows(v)]
    scale = max([1.0] + [float(np.linalg.norm(f, axis=-1).max()) for f in truth])
    return fid(net, [flow_image(f, scale) for f in ours], [flow_image(f, scale) for f in truth])


def to_uint8(img: torch.Tensor) -> np.ndarray:
    return (img.clamp(0, 1).cpu().numpy() * 255).round().astype(np.uint8)
