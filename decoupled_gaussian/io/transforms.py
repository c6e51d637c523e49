"""instant-ngp / nerfstudio ``transforms.json`` datasets.

Poses are OpenGL camera-to-world (x right, y up, looking down -z); we convert
to OpenCV world-to-camera. Intrinsics are shared at the top level and may be
overridden per frame; ``camera_angle_x`` stands in for a missing focal length.
A downscale factor N reads ``images_N/`` (as nerfstudio does) and divides the
intrinsics by N.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..cameras import camera_from_opengl_c2w
from ..errors import UserError
from .dataset import Dataset, check_images_found
from .images import IMAGE_SUFFIXES
from .ply import read_points_ply

_DISTORTION_KEYS = ("k1", "k2", "p1", "p2", "k3")
_SUPPORTED_MODELS = {None, "OPENCV", "PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"}


def _image_path(root: Path, file_path: str, downscale: int) -> Path:
    """Resolve a frame's image, switching ``images/`` to ``images_N/`` for downscale N."""
    p = (root / file_path).resolve() if not Path(file_path).is_absolute() else Path(file_path)
    if downscale > 1:
        p = p.parent.with_name(f"{p.parent.name}_{downscale}") / p.name
    if not p.suffix and not p.exists():
        for ext in IMAGE_SUFFIXES:
            if p.with_suffix(ext).exists():
                return p.with_suffix(ext)
    return p


def _intrinsics(src: dict, shared: dict, where: str) -> dict:
    """fx fy cx cy w h and distortion from a frame, falling back to the shared block."""
    get = lambda k: src.get(k, shared.get(k))  # noqa: E731
    w, h = get("w"), get("h")
    if w is None or h is None:
        raise UserError(f"{where}: missing field 'w' or 'h' (image size)")
    fx, fy = get("fl_x"), get("fl_y")
    if fx is None:
        angle = get("camera_angle_x")
        if angle is None:
            raise UserError(f"{where}: missing field 'fl_x' (and no 'camera_angle_x' to derive it)")
        fx = 0.5 * float(w) / math.tan(0.5 * float(angle))
    if fy is None:
        angle_y = get("camera_angle_y")
        derive_y = get("fl_x") is None and angle_y is not None
        fy = 0.5 * float(h) / math.tan(0.5 * float(angle_y)) if derive_y else fx
    model = get("camera_model")
    if model not in _SUPPORTED_MODELS:
        raise UserError(f"{where}: camera_model '{model}' is not supported (pinhole/OpenCV only)")
    dist = tuple(float(get(k) or 0.0) for k in _DISTORTION_KEYS)
    return {
        "fx": float(fx), "fy": float(fy),
        "cx": float(get("cx") if get("cx") is not None else float(w) / 2),
        "cy": float(get("cy") if get("cy") is not None else float(h) / 2),
        "width": int(w), "height": int(h),
        "distortion": dist if any(dist) else None,
    }


def read_transforms(path: str | Path, downscale: int = 1, skip_missing: bool = False) -> Dataset:
    """Load a ``transforms.json`` dataset; missing images are an error unless ``skip_missing``."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise UserError(f"{path}: invalid JSON ({e.msg} at line {e.lineno})") from None
    frames = data.get("frames")
    if not frames:
        raise UserError(f"{path}: field 'frames' is missing or empty")
    root = path.parent
    cams, missing = [], []
    for i, fr in enumerate(frames):
        where = f"{path}: frames[{i}]"
        if "file_path" not in fr or "transform_matrix" not in fr:
            raise UserError(f"{where}: needs 'file_path' and 'transform_matrix'")
        try:
            c2w = np.asarray(fr["transform_matrix"], dtype=np.float64).reshape(4, 4)
        except ValueError:
            raise UserError(f"{where}: 'transform_matrix' must be 4x4") from None
        if not np.isfinite(c2w).all():
            raise UserError(f"{where}: 'transform_matrix' has non-finite values")
        intr = _intrinsics(fr, data, where)
        image = _image_path(root, fr["file_path"], downscale)
        if not image.exists():
            missing.append(str(image))
            continue
        mask = None
        if fr.get("mask_path"):
            mask = _image_path(root, fr["mask_path"], downscale)
        dist = intr.pop("distortion")
        cam = camera_from_opengl_c2w(Path(fr["file_path"]).stem, c2w, image_path=image, mask_path=mask, **intr)
        cam.distortion = dist
        cams.append(cam.scaled(1.0 / downscale) if downscale > 1 else cam)
    check_images_found(path, cams, missing, skip_missing)
    pts = cols = None
    ply = data.get("ply_file_path")
    if ply and (root / ply).exists():
        pts, cols = read_points_ply(root / ply)
    return Dataset(root, cams, pts, cols, {"source": "transforms.json", "skipped": missing, "downscale": downscale})
