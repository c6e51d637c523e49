"""Tiny analytic scenes for stage tests: a checker-textured plane z = 0 under a ring of cameras.

Images are rendered with our rasterizer from flat ground-truth Gaussians, so
the geometric truth is analytic (the plane) and independent of what a stage
learns; the initial points are noisy samples of the plane.
"""
from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import torch

from decoupled_gaussian.cameras import Camera, look_at
from decoupled_gaussian.io.dataset import write_dataset
from decoupled_gaussian.render.helpers import camera_tensors
from decoupled_gaussian.render.rasterize import rasterize


def _f32(a) -> torch.Tensor:
    return torch.tensor(a, dtype=torch.float32)


def ring_cameras(n: int, res: int, radius: float = 2.2, height: float = 1.6, fov_deg: float = 55.0) -> list[Camera]:
    f = 0.5 * res / math.tan(math.radians(fov_deg) / 2)
    return [Camera(f"{i:03d}", f, f, res / 2, res / 2, res, res,
                   look_at([radius * math.cos(a), radius * math.sin(a), height], [0, 0, 0], [0, 0, 1]))
            for i, a in enumerate(np.linspace(0, 2 * math.pi, n, endpoint=False))]


def checker_plane_gaussians(cells: int = 48, half: float = 1.0):
    """Flat Gaussians tiling [-half, half]² at z = 0 with a 6x6 two-colour checker (means, quats, scales, opac, rgb)."""
    u = (np.arange(cells) + 0.5) / cells * 2 * half - half
    x, y = np.meshgrid(u, u)
    means = np.c_[x.ravel(), y.ravel(), np.zeros(x.size)]
    checker = ((np.floor((x.ravel() + half) * 3 / half) + np.floor((y.ravel() + half) * 3 / half)) % 2)[:, None]
    rgb = checker * np.array([0.9, 0.6, 0.2]) + (1 - checker) * np.array([0.1, 0.3, 0.8])
    step = 2 * half / cells
    scales = np.tile([step * 0.8, step * 0.8, 1e-4], (len(means), 1))
    quats = np.tile([1.0, 0, 0, 0], (len(means), 1))
    return _f32(means), _f32(quats), _f32(scales), torch.full((len(means),), 0.95), _f32(rgb)


def plane_dataset(root: Path, n_views: int = 12, res: int = 48, init_points: int = 1500, noise: float = 0.05,
                  seed: int = 0) -> Path:
    root = Path(root)
    (root / "images").mkdir(parents=True, exist_ok=True)
    cams = ring_cameras(n_views, res)
    gt = checker_plane_gaussians()
    for cam in cams:
        viewmat, K, w, h = camera_tensors(cam)
        with torch.no_grad():
            img, _, _ = rasterize(*gt, viewmat, K, w, h)
        path = root / "images" / f"{cam.name}.png"
        rgb8 = (img.clamp(0, 1).numpy() * 255).round().astype(np.uint8)
        cv2.imwrite(str(path), cv2.cvtColor(rgb8, cv2.COLOR_RGB2BGR))
        cam.image_path = path
    rng = np.random.default_rng(seed)
    pts = np.c_[rng.uniform(-1, 1, (init_points, 2)), rng.normal(0, noise, init_points)]
    write_dataset(root, cams, pts, np.full((init_points, 3), 128, np.uint8), meta={"scene": "checker plane z=0"})
    return root


def plane_depth(cam: Camera) -> np.ndarray:
    """Analytic camera-z depth ``[H, W]`` of the plane z = 0 (inf where the ray misses [-0.9, 0.9]²)."""
    v, u = np.mgrid[0 : cam.height, 0 : cam.width]
    rays_cam = np.stack([(u + 0.5 - cam.cx) / cam.fx, (v + 0.5 - cam.cy) / cam.fy, np.ones_like(u, float)], -1)
    r = cam.world_to_camera[:3, :3]
    rays = rays_cam @ r  # camera -> world directions (rows times R = Rᵀ·ray)
    c = cam.center
    t = -c[2] / rays[..., 2]  # along rays with camera-z = 1 per unit t, so t is the depth
    hit = c + t[..., None] * rays
    ok = (t > 0) & (np.abs(hit[..., 0]) < 0.9) & (np.abs(hit[..., 1]) < 0.9)
    return np.where(ok, t, np.inf)


def wave_colors(means: np.ndarray, seed: int = 0, frequency: float = 12.0) -> np.ndarray:
    """Colours ``[N, 3]`` from smooth random waves over space: blobs at several scales, so that SIFT finds
    features that survive a change of view and a splat model has detail to learn."""
    rng = np.random.default_rng(seed)
    freqs = rng.normal(0, frequency, (3, 24, 3))
    phases = rng.uniform(0, 2 * np.pi, (3, 24))
    return 0.5 + 0.5 * np.tanh(np.stack([np.sin(means @ freqs[c].T + phases[c]).sum(1) / 3 for c in range(3)], 1))


def box_faces(centre, half, spacing: float, open_faces: tuple = ()) -> np.ndarray:
    """Points ``[M, 3]`` on a grid of ``spacing`` over the faces of an axis-aligned box (``open_faces``: e.g.
    ``("-z",)`` leaves the bottom out)."""
    centre, half = np.asarray(centre, float), np.asarray(half, float) * np.ones(3)
    faces = []
    for axis in range(3):
        others = [i for i in range(3) if i != axis]
        a, b = (np.arange(-half[i], half[i] + 1e-9, spacing) for i in others)
        grid = np.stack(np.meshgrid(a, b), -1).reshape(-1, 2)
        for sign, name in ((-1, f"-{'xyz'[axis]}"), (1, f"+{'xyz'[axis]}")):
            if name in open_faces:
                continue
            p = np.zeros((len(grid), 3))
            p[:, axis] = sign * half[axis]
            p[:, others] = grid
            faces.append(p + centre)
    return np.concatenate(faces)


def splats(means: np.ndarray, scale: float, seed: int = 0):
    """Opaque isotropic splats at ``means`` with wave colours, as rasterize() takes them."""
    n = len(means)
    return (_f32(means), _f32(np.tile([1.0, 0, 0, 0], (n, 1))), _f32(np.full((n, 3), scale)), torch.full((n,), 0.95),
            _f32(wave_colors(means, seed)))


def render_photos(folder: Path, cameras: list[Camera], scene, background=(0.5, 0.5, 0.5)) -> None:
    """Render ``scene`` (rasterize()'s first five arguments) into PNGs named after the cameras."""
    folder.mkdir(parents=True, exist_ok=True)
    for cam in cameras:
        viewmat, K, w, h = camera_tensors(cam)
        with torch.no_grad():
            img, _, _ = rasterize(*scene, viewmat, K, w, h, background=torch.tensor(background, dtype=torch.float32))
        rgb = (img.clamp(0, 1).numpy() * 255).round().astype(np.uint8)
        cv2.imwrite(str(folder / f"{cam.name}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        cam.image_path = folder / f"{cam.name}.png"
