"""``dgs sfm``: poses recovered from rendered photos match the cameras that rendered them."""
import math
import subprocess
import sys

import cv2
import numpy as np
import pytest

from decoupled_gaussian.cameras import Camera, look_at
from decoupled_gaussian.errors import UserError
from decoupled_gaussian.io.load import load_dataset
from decoupled_gaussian.prepare.sfm import SfmConfig, run_sfm
from synthetic import box_faces, render_photos, splats


def textured_scene():
    """A wave-coloured floor and a box standing on it (parallax), as splats."""
    u = np.linspace(-1, 1, 70)
    floor = np.stack(np.meshgrid(u, u), -1).reshape(-1, 2)
    floor = np.c_[floor, np.zeros(len(floor))]
    return splats(np.concatenate([floor, box_faces([0, 0, 0.3], 0.3, 0.6 / 23)]), 0.016)


def ring(n: int, w: int = 320, h: int = 240) -> list[Camera]:
    f = 1.1 * w  # near COLMAP's prior of 1.2 × width, as a photo without EXIF data gets
    return [Camera(f"{i:03d}", f, f, w / 2, h / 2, w, h,
                   look_at([3.0 * math.cos(a), 3.0 * math.sin(a), 1.8], [0, 0, 0.2], [0, 0, 1]))
            for i, a in enumerate(np.linspace(0, 2 * math.pi, n, endpoint=False))]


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
    render_photos(tmp_path / "capture" / "images", cams, textured_scene())
    summary = run_sfm(tmp_path / "capture", tmp_path / "posed",
                      SfmConfig(max_features=2048, camera_model="SIMPLE_PINHOLE"))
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
    r = subprocess.run([sys.executable, "-m", "decoupled_gaussian.cli", "sfm", str(tmp_path / "missing"),
                        str(tmp_path / "o")], capture_output=True, text=True)
    assert r.returncode == 2 and "not a folder of photos" in r.stderr and "Traceback" not in r.stderr
