"""A tiny object-on-a-plane scene with ground-truth labels, for the segment tests.

A green sphere of flat surface Gaussians rests on the checker plane of
:mod:`tests.synthetic`. Images and label masks are rendered by our rasterizer
from the ground-truth Gaussians, and the "prepared" workspace holds those
same Gaussians, so every Gaussian's true label is known exactly.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from decoupled_gaussian.gaussians import GaussianCloud, rotmat_to_quat
from decoupled_gaussian.io.dataset import write_dataset
from decoupled_gaussian.io.ply import write_ply
from decoupled_gaussian.render.helpers import camera_tensors
from decoupled_gaussian.render.rasterize import rasterize
from decoupled_gaussian.sh import rgb_to_sh0
from decoupled_gaussian.workspace import Workspace
from synthetic import checker_plane_gaussians, ring_cameras

SPHERE_CENTRE = np.array([0.1, -0.1, 0.22])
SPHERE_RADIUS = 0.22
SPHERE_RGB = (0.2, 0.85, 0.3)


def sphere_gaussians(n: int = 500, centre=SPHERE_CENTRE, radius: float = SPHERE_RADIUS):
    """Flat Gaussians on a Fibonacci sphere, shortest axis along the outward normal (means, quats, scales)."""
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = math.pi * (1 + 5 ** 0.5) * i
    normal = np.c_[np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)]
    helper = np.where(np.abs(normal[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    t1 = np.cross(normal, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(normal, t1)
    rot = torch.tensor(np.stack([t1, t2, normal], axis=-1), dtype=torch.float32)  # columns: axes
    step = math.sqrt(4 * math.pi * radius ** 2 / n)
    scales = np.tile([0.7 * step, 0.7 * step, 1e-3], (n, 1))
    return (torch.tensor(centre + radius * normal, dtype=torch.float32), rotmat_to_quat(rot),
            torch.tensor(scales, dtype=torch.float32))


@dataclass
class ObjectScene:
    workspace: Path
    dataset: Path
    cloud: GaussianCloud
    labels: torch.Tensor  # [N] 1 = object, 0 = plane
    cameras: list


def object_scene(root: Path, n_views: int = 8, res: int = 64, sphere_points: int = 500) -> ObjectScene:
    """Write a dataset (images, 0/1 label masks) and a prepared workspace of the sphere-on-plane scene."""
    root = Path(root)
    pm, pq, ps, po, prgb = checker_plane_gaussians(cells=40)
    sm, sq, ss = sphere_gaussians(sphere_points)
    n_obj = len(sm)
    means = torch.cat([pm, sm])
    quats = torch.cat([pq, sq])
    scales = torch.cat([ps, ss])
    opac = torch.cat([po, torch.full((n_obj,), 0.95)])
    rgb = torch.cat([prgb, torch.tensor([SPHERE_RGB]).expand(n_obj, 3)])
    labels = torch.cat([torch.zeros(len(pm)), torch.ones(n_obj)])
    cams = ring_cameras(n_views, res, radius=2.0, height=1.4, fov_deg=50.0)
    data = root / "data"
    for sub in ("images", "masks"):
        (data / sub).mkdir(parents=True, exist_ok=True)
    for cam in cams:
        viewmat, K, w, h = camera_tensors(cam)
        with torch.no_grad():
            out, _, _ = rasterize(means, quats, scales, opac, torch.cat([rgb, labels[:, None]], 1), viewmat, K, w, h)
        cam.image_path = data / "images" / f"{cam.name}.png"
        cam.mask_path = data / "masks" / f"{cam.name}.png"
        img = (out[..., :3].clamp(0, 1).numpy() * 255).round().astype(np.uint8)
        cv2.imwrite(str(cam.image_path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(cam.mask_path), (out[..., 3].numpy() >= 0.5).astype(np.uint8))
    write_dataset(data, cams, meta={"scene": "green sphere on a checker plane"})
    cloud = GaussianCloud(means, quats, torch.log(scales), torch.logit(opac), rgb_to_sh0(rgb)[:, None, :])
    ws = Workspace(root / "ws")
    ws.write_dataset_info(data, 1, 1.0)
    write_ply(ws.prepare.scene_ply, cloud)
    return ObjectScene(ws.root, data, cloud, labels, cams)


def click_on_object(cam, centre=SPHERE_CENTRE) -> tuple[float, float]:
    """The pixel of the sphere's centre in ``cam`` (always inside the sphere's silhouette)."""
    uv, _ = cam.project(np.asarray(centre, dtype=np.float64)[None])
    return float(uv[0, 0]), float(uv[0, 1])
