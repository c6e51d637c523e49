"""Initial Gaussians for training: from points (COLMAP points3D, benchmark point cloud) or random.

Scales follow 3DGS: isotropic, the root mean square distance to the three
nearest neighbours (scipy cKDTree), so the initial splats just touch.
"""
from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

from ..cameras import Camera
from ..errors import UserError
from ..gaussians import GaussianCloud, rotmat_to_quat
from ..sh import num_coeffs, rgb_to_sh0


def knn_scales(points: np.ndarray, k: int = 3) -> np.ndarray:
    """RMS distance of each point to its ``k`` nearest neighbours ``[M]`` (floored to avoid zeros)."""
    tree = cKDTree(points)
    d, _ = tree.query(points, k=k + 1)
    rms = np.sqrt((d[:, 1:] ** 2).mean(-1))
    return np.maximum(rms, max(1e-7, 1e-3 * float(np.median(rms))))


def local_frames(points: np.ndarray, k: int = 12) -> np.ndarray:
    """Per-point rotation ``[M, 3, 3]`` whose last column is the local PCA normal of its ``k`` neighbours."""
    tree = cKDTree(points)
    _, idx = tree.query(points, k=min(k, len(points)))
    nb = points[idx] - points[idx].mean(1, keepdims=True)
    _, vecs = np.linalg.eigh(np.einsum("mki,mkj->mij", nb, nb))  # ascending eigenvalues
    frames = vecs[:, :, ::-1].copy()  # columns: largest, middle, smallest (normal)
    frames[np.linalg.det(frames) < 0, :, 0] *= -1
    return frames


def cloud_from_points(points: np.ndarray, colors: np.ndarray, sh_degree: int = 3, opacity: float = 0.1,
                      flat: bool = False) -> GaussianCloud:
    """Gaussians at ``points [M,3]`` with ``colors [M,3]`` (uint8 or [0,1] floats).

    Isotropic, as 3DGS, or with ``flat`` discs in the plane of the local PCA
    of the points (thickness 1/10 of the radius): the flattening loss of the
    planar stage then starts from surface-aligned Gaussians instead of having
    to shrink and rotate isotropic ones, which short runs cannot afford.
    """
    if len(points) < 4:
        raise UserError(f"initialisation needs at least 4 points, got {len(points)}")
    pts = torch.as_tensor(np.asarray(points, np.float32))
    rgb = torch.as_tensor(np.asarray(colors, np.float32))
    if rgb.max() > 1.0:
        rgb = rgb / 255.0
    m = len(pts)
    sh = torch.zeros((m, num_coeffs(sh_degree), 3))
    sh[:, 0] = rgb_to_sh0(rgb)
    log_s = torch.log(torch.as_tensor(knn_scales(points), dtype=torch.float32))[:, None].repeat(1, 3)
    if flat:
        quats = rotmat_to_quat(torch.from_numpy(local_frames(np.asarray(points, np.float64)))).float()
        log_s[:, 2] += float(np.log(0.1))
    else:
        quats = torch.zeros((m, 4))
        quats[:, 0] = 1
    logit = float(np.log(opacity / (1 - opacity)))
    return GaussianCloud(pts, quats, log_s, torch.full((m,), logit), sh)


def random_points_in_frusta(cameras: list[Camera], count: int, seed: int,
                            depth_range: tuple[float, float] | None = None) -> np.ndarray:
    """``count`` points uniform in the bounding box of the cameras' view frusta.

    The frustum depth defaults to [0.1, 2] × the mean distance of the camera
    centres from their common centroid, so an orbit capture gets a box around
    what the cameras look at.
    """
    rng = np.random.default_rng(seed)
    centres = np.stack([c.center for c in cameras])
    spread = float(np.linalg.norm(centres - centres.mean(0), axis=1).mean()) or 1.0
    near, far = depth_range or (0.1 * spread, 2.0 * spread)
    corners = []
    for c in cameras:
        c2w = c.camera_to_world
        for u, v in ((0, 0), (c.width, 0), (0, c.height), (c.width, c.height)):
            ray = np.array([(u - c.cx) / c.fx, (v - c.cy) / c.fy, 1.0])
            for z in (near, far):
                corners.append(c2w[:3, :3] @ (ray * z) + c2w[:3, 3])
    corners = np.stack(corners)
    lo, hi = corners.min(0), corners.max(0)
    return rng.uniform(lo, hi, size=(count, 3)).astype(np.float32)
