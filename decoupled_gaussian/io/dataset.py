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

import os
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from .. import log
from ..cameras import Camera, rigid_pose_problem
from ..errors import UserError
from .atomic import write_json
from .images import same_aspect, within_a_pixel
from .ply import read_points_ply, write_points_ply
from .validate import json_list, json_object, matrix, number, optional_string, read_json, string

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
        raise UserError(f"{source}: {len(missing)} image file(s) missing: {shown} "
                        f"(use --skip-missing to drop those views)")
    if not cameras:
        raise UserError(f"{source}: no view has an image file")


MAX_IMAGE_SIDE = 65535
"""The largest image side a dataset may declare (JPEG's own limit): a larger one is a typo, not a photo."""


def image_side(where: str, value) -> int:
    """A declared image width or height: a positive integer up to :data:`MAX_IMAGE_SIDE`."""
    side = number(where, value, positive=True, integer=True)
    if side > MAX_IMAGE_SIDE:
        raise UserError(f"{where} = {side} exceeds {MAX_IMAGE_SIDE} pixels")
    return side


_EXIF_ORIENTATION = 0x0112
_EXIF_TRANSPOSED = (5, 6, 7, 8)
"""EXIF orientations that turn the stored image by 90°: OpenCV's colour loader applies them, so they swap
the size our images have once loaded."""


def _loaded_size(path: Path, oriented: bool) -> tuple[int, int]:
    """(width, height) of an image file as :mod:`~decoupled_gaussian.io.images` will load it.

    Read from the file's header, without decoding the pixels, so that a dataset's every view is checked when
    it is opened. ``oriented``: the colour loader's EXIF rotation applies (masks are read unrotated).
    """
    try:
        with Image.open(path) as im:
            width, height = im.size
            if oriented and im.getexif().get(_EXIF_ORIENTATION, 1) in _EXIF_TRANSPOSED:
                width, height = height, width
        return width, height
    except Exception:  # a format Pillow does not know, or a damaged header: OpenCV decodes it or says so
        img = cv2.imread(str(path), cv2.IMREAD_COLOR if oriented else cv2.IMREAD_UNCHANGED)
        if img is None:
            raise UserError(f"{path}: not a readable image") from None
        return img.shape[1], img.shape[0]


def fit_cameras_to_images(source: Path, cameras: list[Camera]) -> list[Camera]:
    """The cameras, each checked against the size of its image and mask files.

    Loading resizes an image to its camera's size, so a declared size that is wrong would distort every
    view without a word. A size within a pixel of the declared one (the rounding of a downscale) is left to
    that resize. An image that is the declared size scaled by one factor (the same aspect ratio) keeps its
    pixels: the camera's intrinsics are scaled to it, with a warning. Any other size is refused, naming the
    file; so is a mask of another aspect ratio than its image. Views without an image file are left as
    they are (the readers report missing files).
    """
    fitted, rescaled = [], Counter()
    for cam in cameras:
        declared = (cam.width, cam.height)
        if cam.image_path is not None and os.path.isfile(cam.image_path):
            size = _loaded_size(cam.image_path, oriented=True)
            if not within_a_pixel(size, declared):
                if not same_aspect(size, declared):
                    raise UserError(f"{source}: {cam.image_path} is {size[0]}x{size[1]} but its camera declares "
                                    f"{declared[0]}x{declared[1]}, another aspect ratio: correct the declared size "
                                    f"or the image")
                sx, sy = size[0] / cam.width, size[1] / cam.height
                cam = replace(cam, fx=cam.fx * sx, cx=cam.cx * sx, fy=cam.fy * sy, cy=cam.cy * sy,
                              width=size[0], height=size[1])
                rescaled[(declared, size)] += 1
        if cam.mask_path is not None and os.path.isfile(cam.mask_path):
            size = _loaded_size(cam.mask_path, oriented=False)
            if not within_a_pixel(size, (cam.width, cam.height)) and not same_aspect(size, (cam.width, cam.height)):
                raise UserError(f"{source}: mask {cam.mask_path} is {size[0]}x{size[1]} but its view is "
                                f"{cam.width}x{cam.height}, another aspect ratio")
        fitted.append(cam)
    for ((dw, dh), (w, h)), count in rescaled.items():
        log.warn(f"{source}: {count} image(s) are {w}x{h} where {dw}x{dh} is declared (the same aspect ratio): "
                 f"their intrinsics are scaled to the images")
    return fitted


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


def _own_camera(root: Path, entry: dict, where: str, index: int) -> Camera:
    """One validated ``cameras[i]`` entry of ``dataset.json``."""
    k = matrix(f"{where}.K", _require(entry, "K", where), 3, 3)
    if not (k[0, 0] > 0 and k[1, 1] > 0):
        raise UserError(f"{where}.K: the focal lengths K[0][0] = {k[0, 0]:g} and K[1][1] = {k[1, 1]:g} "
                        f"must be > 0")
    if k[0, 1] != 0 or k[1, 0] != 0 or k[2].tolist() != [0.0, 0.0, 1.0]:
        raise UserError(f"{where}.K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (a pinhole without skew)")
    w2c = matrix(f"{where}.world_to_camera", _require(entry, "world_to_camera", where), 4, 4)
    problem = rigid_pose_problem(w2c)
    if problem:
        raise UserError(f"{where}.world_to_camera: {problem}")
    distortion = entry.get("distortion")
    if distortion is not None:
        distortion = json_list(f"{where}.distortion", distortion)
        if len(distortion) not in (4, 5):
            raise UserError(f"{where}.distortion must be [k1, k2, p1, p2] or [k1, k2, p1, p2, k3]")
        distortion = tuple(number(f"{where}.distortion[{j}]", v) for j, v in enumerate(distortion))
    image = optional_string(f"{where}.image", entry.get("image"))
    mask = optional_string(f"{where}.mask", entry.get("mask"))
    return Camera(
        name=string(f"{where}.name", entry["name"]) if "name" in entry else f"{index:04d}",
        fx=k[0, 0], fy=k[1, 1], cx=k[0, 2], cy=k[1, 2],
        width=image_side(f"{where}.width", _require(entry, "width", where)),
        height=image_side(f"{where}.height", _require(entry, "height", where)),
        world_to_camera=w2c,
        image_path=(root / image) if image else None,
        mask_path=(root / mask) if mask else None,
        distortion=distortion,
    )


def read_own_dataset(root: Path, downscale: int = 1) -> Dataset:
    """Read our ``dataset.json`` folder. ``downscale`` scales intrinsics (images are resized on load)."""
    path = root / DATASET_FILE
    data = json_object(str(path), read_json(path))
    if data.get("format") != FORMAT_NAME:
        raise UserError(f"{path}: field 'format' must be '{FORMAT_NAME}'")
    if data.get("version") != 1:
        raise UserError(f"{path}: version {data.get('version')!r} is not one this dgs reads (1)")
    entries = json_list(f"{path}: cameras", _require(data, "cameras", str(path)), nonempty=True)
    cams = [_own_camera(root, json_object(f"{path}: cameras[{i}]", c), f"{path}: cameras[{i}]", i)
            for i, c in enumerate(entries)]
    cams = [c.scaled(1.0 / downscale) if downscale != 1 else c for c in fit_cameras_to_images(path, cams)]
    pts = cols = None
    points = optional_string(f"{path}: points", data.get("points"))
    if points:
        pts, cols = read_points_ply(root / points)
    return Dataset(root, cams, pts, cols, json_object(f"{path}: meta", data.get("meta", {})))
