"""COLMAP sparse models (binary or text) through pycolmap, with points3D for initialisation."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..cameras import Camera
from ..errors import UserError
from .dataset import Dataset, check_images_found

# COLMAP camera models we can represent: (fx, fy, cx, cy, k1, k2, p1, p2) from params.
_MODELS = {
    "SIMPLE_PINHOLE": lambda p: (p[0], p[0], p[1], p[2], 0, 0, 0, 0),
    "PINHOLE": lambda p: (p[0], p[1], p[2], p[3], 0, 0, 0, 0),
    "SIMPLE_RADIAL": lambda p: (p[0], p[0], p[1], p[2], p[3], 0, 0, 0),
    "RADIAL": lambda p: (p[0], p[0], p[1], p[2], p[3], p[4], 0, 0),
    "OPENCV": lambda p: tuple(p[:8]),
}


def find_colmap_model(root: Path) -> Path | None:
    """The folder holding cameras/images/points3D (.bin or .txt) under ``root``, if any."""
    for cand in (root / "sparse" / "0", root / "sparse", root):
        if (cand / "cameras.bin").exists() or (cand / "cameras.txt").exists():
            return cand
    return None


def read_colmap(root: Path, model: Path, downscale: int = 1, skip_missing: bool = False) -> Dataset:
    """Load a COLMAP model; images come from ``root/images`` (``images_N`` when downscaled)."""
    import pycolmap

    try:
        rec = pycolmap.Reconstruction(str(model))
    except Exception as e:  # pycolmap raises RuntimeError/ValueError on malformed models
        raise UserError(f"{model}: not a readable COLMAP model ({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
    image_dir = root / ("images" if downscale == 1 else f"images_{downscale}")
    cams, missing = [], []
    for image_id in sorted(rec.images):
        im = rec.images[image_id]
        if not im.has_pose:
            continue
        cam = rec.cameras[im.camera_id]
        model_name = cam.model.name if hasattr(cam.model, "name") else str(cam.model)
        if model_name not in _MODELS:
            raise UserError(f"{model}: camera {im.camera_id} uses model {model_name}; supported: {', '.join(_MODELS)}")
        fx, fy, cx, cy, *dist = (float(v) for v in _MODELS[model_name](list(cam.params)))
        w2c = np.eye(4)
        w2c[:3, :] = np.asarray(im.cam_from_world().matrix())
        path = image_dir / im.name
        if not path.exists():
            missing.append(str(path))
            continue
        c = Camera(Path(im.name).stem, fx, fy, cx, cy, int(cam.width), int(cam.height), w2c,
                   image_path=path, distortion=tuple(dist))
        cams.append(c.scaled(1.0 / downscale) if downscale > 1 else c)
    check_images_found(model, cams, missing, skip_missing)
    pts = np.array([p.xyz for p in rec.points3D.values()], dtype=np.float32).reshape(-1, 3)
    cols = np.array([p.color for p in rec.points3D.values()], dtype=np.uint8).reshape(-1, 3)
    return Dataset(root, cams, pts if len(pts) else None, cols if len(pts) else None,
                   {"source": "colmap", "model": str(model), "skipped": missing, "downscale": downscale})
