"""A tiny analytic decoupling scene: a ball of flat Gaussians resting on a plane of flat Gaussians.

The ground truth is analytic: the ball |x − (0, 0, R)| = R and the plane z = 0.
The segmented scene S is the plane with the hole the ball's foot leaves (no
view sees under the ball); the object O is the ball's visible upper surface
(its bottom cap is missing, as a capture leaves it). Images of the whole
layout, of the plane alone (scene truth), and object masks are rendered by our
rasterizer at 48 px from a ring of cameras.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from decoupled_gaussian.cameras import Camera, look_at
from decoupled_gaussian.gaussians import GaussianCloud, rotmat_to_quat
from decoupled_gaussian.render.helpers import camera_tensors
from decoupled_gaussian.render.rasterize import rasterize
from decoupled_gaussian.sh import rgb_to_sh0, sh0_to_rgb

RADIUS = 0.3
HOLE = 0.25  # radius of the unobserved disc under the ball


@dataclass
class BallOnPlane:
    obj: GaussianCloud
    scene: GaussianCloud  # with the hole
    full_scene: GaussianCloud  # the plane without the hole (truth)
    cameras: list[Camera]
    images: list[torch.Tensor]  # [H, W, 3] the layout
    scene_images: list[torch.Tensor]  # the plane alone, no hole
    masks: list[np.ndarray]  # [H, W] bool, the ball's visible pixels (M_O^GT)


def ring(n: int, res: int, radius: float = 1.1, height: float = 1.0, fov_deg: float = 55.0) -> list[Camera]:
    f = 0.5 * res / math.tan(math.radians(fov_deg) / 2)
    return [Camera(f"{i:03d}", f, f, res / 2, res / 2, res, res,
                   look_at([radius * math.cos(a), radius * math.sin(a), height], [0, 0, RADIUS * 0.8], [0, 0, 1]))
            for i, a in enumerate(np.linspace(0, 2 * math.pi, n, endpoint=False))]


def _frames(normals: np.ndarray) -> np.ndarray:
    """Rotations whose first column is ``normals`` (the flat axis)."""
    helper = np.where(np.abs(normals[:, 2:3]) < 0.9, [[0, 0, 1.0]], [[1.0, 0, 0]])
    t1 = np.cross(normals, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(normals, t1)
    return np.stack([normals, t1, t2], -1)


def flat_cloud(points: np.ndarray, normals: np.ndarray, rgb: np.ndarray, size: float,
               opacity: float = 0.95) -> GaussianCloud:
    n = len(points)

    def f32(a):
        return torch.as_tensor(np.asarray(a), dtype=torch.float32)

    sh = torch.zeros(n, 1, 3)
    sh[:, 0] = rgb_to_sh0(f32(rgb))
    log_s = f32(np.log(np.tile([1e-3 * size, size, size], (n, 1))))
    logit = math.log(opacity / (1 - opacity))
    return GaussianCloud(f32(points), rotmat_to_quat(torch.as_tensor(_frames(normals))).float(), log_s,
                         torch.full((n,), logit), sh, {"normals": f32(normals)})


def plane(cells: int = 40, half: float = 1.0, hole: float = 0.0) -> GaussianCloud:
    u = (np.arange(cells) + 0.5) / cells * 2 * half - half
    x, y = np.meshgrid(u, u)
    p = np.c_[x.ravel(), y.ravel(), np.zeros(x.size)]
    p = p[np.hypot(p[:, 0], p[:, 1]) >= hole]
    checker = ((np.floor((p[:, 0] + half) * 4) + np.floor((p[:, 1] + half) * 4)) % 2)[:, None]
    rgb = checker * np.array([0.85, 0.75, 0.55]) + (1 - checker) * np.array([0.35, 0.45, 0.6])
    return flat_cloud(p, np.tile([0, 0, 1.0], (len(p), 1)), rgb, 0.8 * 2 * half / cells)


def ball(n: int = 1600, cap_z: float = 0.06) -> GaussianCloud:
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = math.pi * (1 + 5**0.5) * i
    d = np.c_[np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)]
    p = d * RADIUS + [0, 0, RADIUS]
    keep = p[:, 2] > cap_z
    rgb = 0.5 + 0.4 * np.c_[np.sign(d[:, 0]), -np.sign(d[:, 0]), 0 * d[:, 0]]
    return flat_cloud(p[keep], d[keep], rgb[keep], 0.9 * RADIUS * math.sqrt(4 * math.pi / n))


def _render(c: GaussianCloud, cam: Camera, colors: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    viewmat, K, w, h = camera_tensors(cam)
    with torch.no_grad():
        img, alpha, _ = rasterize(c.means, c.quats, c.scales, c.opacities, colors, viewmat, K, w, h)
    return img, alpha


def ball_on_plane(views: int = 10, res: int = 48) -> BallOnPlane:
    obj, scene, full = ball(), plane(hole=HOLE), plane()
    cams = ring(views, res)
    layout = GaussianCloud.concat([obj, scene])
    label = torch.cat([torch.ones(len(obj), 1), torch.zeros(len(scene), 1)])
    images, scene_images, masks = [], [], []

    def rgb(c):
        return sh0_to_rgb(c.sh[:, 0]).clamp(0, 1)

    for cam in cams:
        images.append(_render(layout, cam, rgb(layout))[0].clamp(0, 1))
        scene_images.append(_render(full, cam, rgb(full))[0].clamp(0, 1))
        masks.append(_render(layout, cam, label)[0][..., 0].numpy() >= 0.5)
    return BallOnPlane(obj, scene, full, cams, images, scene_images, masks)


def write_workspace(root: Path, s: BallOnPlane, support: bool = True) -> Path:
    """A workspace as prepare + segment leave it: dataset, workspace.json, segment/{object,scene}.ply, masks/, and
    (``support``) the support plane z = 0 in support.json."""
    import cv2

    from decoupled_gaussian.io.dataset import write_dataset
    from decoupled_gaussian.io.masks import write_masks
    from decoupled_gaussian.io.ply import write_ply
    from decoupled_gaussian.segment.stage import projected_mask
    from decoupled_gaussian.workspace import Workspace

    root = Path(root)
    data = root / "data"
    (data / "images").mkdir(parents=True, exist_ok=True)
    (data / "masks").mkdir(exist_ok=True)
    for cam, img, m in zip(s.cameras, s.images, s.masks):
        cam.image_path = data / "images" / f"{cam.name}.png"
        cv2.imwrite(str(cam.image_path), cv2.cvtColor((img.numpy() * 255).round().astype(np.uint8), cv2.COLOR_RGB2BGR))
        cam.mask_path = data / "masks" / f"{cam.name}.png"
        cv2.imwrite(str(cam.mask_path), m.astype(np.uint8) * 2)  # label 2: the object is not always label 1
    write_dataset(data, s.cameras, meta={"scene": "ball on plane"})
    ws_root = root / "ws"
    ws = Workspace(ws_root)
    ws.write_dataset_info(data, 1, 1.0)
    write_ply(ws.segment.object_ply, s.obj)
    write_ply(ws.segment.scene_ply, s.scene)
    write_masks(ws.segment.masks, s.cameras, [projected_mask(s.obj, c, 0.5) for c in s.cameras])
    if support:
        ws.segment.support_json.write_text(json.dumps({"plane": {"normal": [0, 0, 1], "offset": 0},
                                                       "gravity": [0, 0, -1], "gravity_source": "plane"}))
    return ws_root
