"""instant-ngp / nerfstudio ``transforms.json`` datasets.

Poses are OpenGL camera-to-world (x right, y up, looking down -z); we convert
to OpenCV world-to-camera. Intrinsics are shared at the top level and may be
overridden per frame; ``camera_angle_x`` stands in for a missing focal length.
A downscale factor N reads ``images_N/`` (as nerfstudio does) and divides the
intrinsics by N.
"""
from __future__ import annotations

import math
import os
from pathlib import Path

from ..cameras import camera_from_opengl_c2w, rigid_pose_problem
from ..errors import UserError
from .dataset import Dataset, check_images_found, fit_cameras_to_images, image_side
from .images import IMAGE_SUFFIXES
from .ply import read_points_ply
from .validate import json_list, json_object, matrix, number, optional_string, read_json, string

_DISTORTION_KEYS = ("k1", "k2", "p1", "p2", "k3")
_SUPPORTED_MODELS = {None, "OPENCV", "PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"}


def _image_path(root: Path, file_path: str, downscale: int) -> Path:
    """Resolve a frame's image, switching ``images/`` to ``images_N/`` for downscale N."""
    p = (root / file_path).resolve() if not Path(file_path).is_absolute() else Path(file_path)
    if downscale > 1:
        p = p.parent.with_name(f"{p.parent.name}_{downscale}") / p.name
    if not p.suffix and not os.path.exists(p):
        for ext in IMAGE_SUFFIXES:
            if os.path.exists(p.with_suffix(ext)):
                return p.with_suffix(ext)
    return p


class _Fields:
    """A frame's fields, falling back to the document's top level (shared intrinsics), each named for errors
    where it was found: ``transforms.json: frames[3].fl_x`` or ``transforms.json: fl_x``."""

    def __init__(self, frame: dict, shared: dict, frame_where: str, path: Path):
        self.frame, self.shared, self.frame_where, self.path = frame, shared, frame_where, path

    def where(self, key: str) -> str:
        return f"{self.frame_where}.{key}" if self.frame.get(key) is not None else f"{self.path}: {key}"

    def get(self, key: str):
        """The value, or ``None`` where neither the frame nor the top level sets it (JSON null included)."""
        value = self.frame.get(key)
        return self.shared.get(key) if value is None else value

    def number(self, key: str, default=None, **checks):
        value = self.get(key)
        return default if value is None else number(self.where(key), value, **checks)

    def focal(self, key: str, angle_key: str, side: int) -> float | None:
        """``key`` (pixels), else derived from the field of view ``angle_key`` (radians, in (0, π))."""
        focal = self.number(key, positive=True)
        if focal is None and self.get(angle_key) is not None:
            angle = self.number(angle_key, positive=True)
            if not angle < math.pi:
                raise UserError(f"{self.where(angle_key)} = {angle} must be below pi (a field of view in radians)")
            focal = 0.5 * side / math.tan(0.5 * angle)
        return focal


def _intrinsics(fields: _Fields) -> dict:
    """fx fy cx cy w h and distortion, validated, from a frame and the shared block."""
    for key in ("w", "h"):
        if fields.get(key) is None:
            raise UserError(f"{fields.frame_where}: missing field '{key}' (image size)")
    w, h = image_side(fields.where("w"), fields.get("w")), image_side(fields.where("h"), fields.get("h"))
    fx = fields.focal("fl_x", "camera_angle_x", w)
    if fx is None:
        raise UserError(f"{fields.frame_where}: missing field 'fl_x' (and no 'camera_angle_x' to derive it)")
    # camera_angle_y sets fy only where the focal length itself came from an angle (instant-ngp's rule).
    fy = fields.number("fl_y", positive=True)
    if fy is None:
        fy = fields.focal("fl_y", "camera_angle_y", h) if fields.get("fl_x") is None else None
    model = fields.get("camera_model")
    if model not in _SUPPORTED_MODELS:
        raise UserError(f"{fields.where('camera_model')}: camera_model {model!r} is not supported "
                        f"(pinhole/OpenCV only)")
    dist = tuple(fields.number(k, default=0.0) for k in _DISTORTION_KEYS)
    return {
        "fx": fx, "fy": fx if fy is None else fy,
        "cx": fields.number("cx", default=w / 2), "cy": fields.number("cy", default=h / 2),
        "width": w, "height": h,
        "distortion": dist if any(dist) else None,
    }


def read_transforms(path: str | Path, downscale: int = 1, skip_missing: bool = False) -> Dataset:
    """Load a ``transforms.json`` dataset; missing images are an error unless ``skip_missing``.

    The document is validated field by field before anything is computed from it: each bad value is a
    :class:`UserError` naming the file and the field (``transforms.json: frames[3].transform_matrix: ...``).
    """
    path = Path(path)
    data = json_object(str(path), read_json(path))
    if data.get("frames") is None:
        raise UserError(f"{path}: field 'frames' is missing or empty")
    frames = json_list(f"{path}: frames", data["frames"], nonempty=True)
    root = path.parent
    cams, missing = [], []
    for i, fr in enumerate(frames):
        where = f"{path}: frames[{i}]"
        json_object(where, fr)
        if "file_path" not in fr or "transform_matrix" not in fr:
            raise UserError(f"{where}: needs 'file_path' and 'transform_matrix'")
        file_path = string(f"{where}.file_path", fr["file_path"])
        c2w = matrix(f"{where}.transform_matrix", fr["transform_matrix"], 4, 4)
        problem = rigid_pose_problem(c2w)
        if problem:
            raise UserError(f"{where}.transform_matrix: {problem}")
        intr = _intrinsics(_Fields(fr, data, where, path))
        mask_path = optional_string(f"{where}.mask_path", fr.get("mask_path"))
        image = _image_path(root, file_path, downscale)
        if not os.path.isfile(image):
            missing.append(str(image))
            continue
        mask = _image_path(root, mask_path, downscale) if mask_path else None
        dist = intr.pop("distortion")
        cam = camera_from_opengl_c2w(Path(file_path).stem, c2w, image_path=image, mask_path=mask, **intr)
        cam.distortion = dist
        cams.append(cam.scaled(1.0 / downscale) if downscale > 1 else cam)
    check_images_found(path, cams, missing, skip_missing)
    cams = fit_cameras_to_images(path, cams)
    pts = cols = None
    ply = optional_string(f"{path}: ply_file_path", data.get("ply_file_path"))
    if ply and os.path.isfile(root / ply):
        pts, cols = read_points_ply(root / ply)
    return Dataset(root, cams, pts, cols, {"source": "transforms.json", "skipped": missing, "downscale": downscale})
