"""``dgs sfm``: poses recovered from rendered photos match the cameras that rendered them."""
import math
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch

from decoupled_gaussian.cameras import Camera, look_at
from decoupled_gaussian.errors import UserError
from decoupled_gaussian.io.dataset import load_dataset
from decoupled_gaussian.prepare.sfm import SfmConfig, run_sfm
from decoupled_gaussian.render.helpers import camera_tensors
from decoupled_gaussian.render.rasterize import rasterize


def textured_scene(seed: int = 0):
    """Splats on a floor and on a box standing on it, coloured by smooth random waves (blobs at several scales
    for SIFT; per-splat noise would not survive a change of view), with the box for parallax."""
    rng = np.random.default_rng(seed)
    u = np.linspace(-1, 1, 70)
    floor = np.stack(np.meshgrid(u, u), -1).reshape(-1, 2)
    floor = np.c_[floor, np.zeros(len(floor))]
    faces = []
    v = np.linspace(-0.3, 0.3, 24)
    a, b = (g.ravel() for g in np.meshgrid(v, v))
    for axis in range(3):
        for side in (-0.3, 0.3):
            p = np.zeros((a.size, 3))
            p[:, axis] = side
            p[:, [i for i in range(3) if i != axis]] = np.c_[a, b]
            faces.append(p + [0, 0, 0.3])
    means = np.concatenate([floor, *faces])
    n = len(means)
    t = lambda x: torch.tensor(x, dtype=torch.float32)  # noqa: E731
    quats = t(np.tile([1.0, 0, 0, 0], (n, 1)))
    freqs = rng.normal(0, 12, (3, 24, 3))
    phases = rng.uniform(0, 2 * np.pi, (3, 24))
    colors = 0.5 + 0.5 * np.tanh(np.stack([np.sin(means @ freqs[c].T + phases[c]).sum(1) / 3 for c in range(3)], 1))
    return t(means), quats, t(np.full((n, 3), 0.016)), torch.full((n,), 0.95), t(colors)


def ring(n: int, w: int = 320, h: int = 240) -> list[Camera]:
    f = 1.1 * w  # near COLMAP's prior of 1.2 × width, as a photo without EXIF data gets
    return [Camera(f"{i:03d}", f, f, w / 2, h / 2, w, h,
                   look_at([3.0 * math.cos(a), 3.0 * math.sin(a), 1.8], [0, 0, 0.2], [0, 0, 1]))
            for i, a in enumerate(np.linspace(0, 2 * math.pi, n, endpoint=False))]


def write_photos(folder, cameras):
    folder.mkdir(parents=True)
    scene = textured_scene()
    for cam in cameras:
        viewmat, K, w, h = camera_tensors(cam)
        with torch.no_grad():
            img, _, _ = rasterize(*scene, viewmat, K, w, h, background=torch.tensor([0.5, 0.5, 0.5]))
        rgb = (img.clamp(0, 1).numpy() * 255).round().astype(np.uint8)
        cv2.imwrite(str(folder / f"{cam.name}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def aligned_centre_error(truth: np.ndarray, found: np.ndarray) -> float:
    """Largest distance between true centres and found ones after the best similarity transform (Umeyama)."""
    mt, mf = truth.mean(0), found.mean(0)
    a, b = truth - mt, found - mf
    u, s, vt = np.linalg.svd(a.T @ b)
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    r = u @ d @ vt
    scale = (s * np.diag(d)).sum() / (b ** 2).sum()
    return float(np.linalg.norm(a - scale * b @ r.T, axis=1).max())


def test_sfm_recovers_the_rendering_cameras(tmp_path):
    cams = ring(20)
    write_photos(tmp_path / "capture" / "images", cams)
    summary = run_sfm(tmp_path / "capture", tmp_path / "posed", SfmConfig(max_features=2048, camera_model="SIMPLE_PINHOLE"))
    assert summary["registered"] == 20
    ds = load_dataset(tmp_path / "posed")
    found = {c.name: c.center for c in ds.cameras}
    names = [c.name for c in cams]
    error = aligned_centre_error(np.stack([c.center for c in cams]), np.stack([found[n] for n in names]))
    assert error < 0.02 * 3.0  # within 2 % of the ring's radius
    assert ds.cameras[0].fx == pytest.approx(cams[0].fx, rel=0.02)
    assert not (tmp_path / "posed.partial").exists()


def test_sfm_refuses_bad_sources_and_an_existing_output(tmp_path):
    (tmp_path / "two").mkdir()
    for i in range(2):
        cv2.imwrite(str(tmp_path / "two" / f"{i}.png"), np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(UserError, match="at least 3 photos, found 2"):
        run_sfm(tmp_path / "two", tmp_path / "out")
    with pytest.raises(UserError, match="already exists"):
        run_sfm(tmp_path / "two", tmp_path / "two")
    r = subprocess.run([sys.executable, "-m", "decoupled_gaussian.cli", "sfm", str(tmp_path / "missing"), str(tmp_path / "o")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "not a folder of photos" in r.stderr and "Traceback" not in r.stderr
