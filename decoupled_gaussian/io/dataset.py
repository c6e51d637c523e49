"""Datasets: posed images (+ optional masks and an initial point cloud), one typed value.

Our own folder format, written by the benchmark scenes and later stages::

    dataset.json   {"format": "decoupled-gaussian-dataset", "version": 1,
                    "cameras": [{"name", "image", "mask" | null, "width", "height",
                                 "K": 3x3, "world_to_camera": 4x4 (OpenCV axes)}, ...],
                    "points": "points3d.ply" | null, "meta": {...}}
    images/...     paths in "image"/"mask" are relative to the folder
    points3d.ply   optional x y z red green blue point cloud for initialisation

:func:`decoupled_gaussian.io.load.load_dataset` reads this format, COLMAP models
and transforms.json, so every stage takes any of the three.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..cameras import Camera
from ..errors import UserError
from .atomic import write_json
from .ply import read_points_ply, write_points_ply

FORMAT_NAME = "decoupled-gaussian-dataset"
DATASET_FILE = "dataset.json"


@dataclass
class Dataset:
    """Cameras with their image/mask paths, and optional initial points (world frame)."""

    root: Path
    cameras: list[Camera]
    points: np.ndarray | None = None  # [M, 3] float
    point_colors: np.ndarray | None = None  # [M, 3] uint8
    meta: dict = field(default_factory=dict)

    @property
    def has_masks(self) -> bool:
        return bool(self.cameras) and all(c.mask_path is not None for c in self.cameras)


def check_images_found(source: Path, cameras: list[Camera], missing: list[str], skip_missing: bool) -> None:
    """Fail listing the missing image files (unless ``skip_missing``), or when no camera is left."""
    if missing and not skip_missing:
        shown = ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
        raise UserError(f"{source}: {len(missing)} image file(s) missing: {shown} (use --skip-missing to drop those views)")
    if not cameras:
        raise UserError(f"{source}: no view has an image file")


def write_dataset(root: str | Path, cameras: list[Camera], points: np.ndarray | None = None,
                  point_colors: np.ndarray | None = None, meta: dict | None = None) -> Path:
    """Write ``dataset.json`` (and ``points3d.ply``) for cameras whose files lie under ``root``."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    points_name = None
    if points is not None:
        points_name = "points3d.ply"
        write_points_ply(root / points_name, points, point_colors)
    write_json(
        root / DATASET_FILE,
        {
            "format": FORMAT_NAME,
            "version": 1,
            "cameras": [c.to_json(root) for c in cameras],
            "points": points_name,
            "meta": meta or {},
        },
    )
    return root / DATASET_FILE


def _require(entry: dict, key: str, where: str):
    if key not in entry:
        raise UserError(f"{where}: missing field '{key}'")
    return entry[key]


def read_own_dataset(root: Path, downscale: int = 1) -> Dataset:
    """Read our ``dataset.json`` folder. ``downscale`` scales intrinsics (images are resized on load)."""
    path = root / DATASET_FILE
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise UserError(f"{path}: invalid JSON ({e.msg} at line {e.lineno})") from None
    if data.get("format") != FORMAT_NAME:
        raise UserError(f"{path}: field 'format' must be '{FORMAT_NAME}'")
    cams = []
    for i, c in enumerate(_require(data, "cameras", str(path))):
        where = f"{path}: cameras[{i}]"
        try:
            k = np.asarray(_require(c, "K", where), dtype=np.float64).reshape(3, 3)
            w2c = np.asarray(_require(c, "world_to_camera", where), dtype=np.float64).reshape(4, 4)
        except ValueError:
            raise UserError(f"{where}: 'K' must be 3x3 and 'world_to_camera' 4x4") from None
        if not np.isfinite(w2c).all() or not np.isfinite(k).all():
            raise UserError(f"{where}: non-finite values in 'K' or 'world_to_camera'")
        image = c.get("image")
        mask = c.get("mask")
        cam = Camera(
            name=str(c.get("name", f"{i:04d}")),
            fx=k[0, 0], fy=k[1, 1], cx=k[0, 2], cy=k[1, 2],
            width=int(_require(c, "width", where)), height=int(_require(c, "height", where)),
            world_to_camera=w2c,
            image_path=(root / image) if image else None,
            mask_path=(root / mask) if mask else None,
            distortion=tuple(c["distortion"]) if c.get("distortion") else None,
        )
        cams.append(cam.scaled(1.0 / downscale) if downscale != 1 else cam)
    if not cams:
        raise UserError(f"{path}: no cameras")
    pts = cols = None
    if data.get("points"):
        pts, cols = read_points_ply(root / data["points"])
    return Dataset(root, cams, pts, cols, data.get("meta", {}))
