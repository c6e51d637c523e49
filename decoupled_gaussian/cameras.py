"""Pinhole cameras in one convention: world-to-camera 4x4, OpenCV axes.

OpenCV axes are x right, y down, z forward. Loaders of other conventions
(OpenGL camera-to-world in transforms.json) convert on the way in, so nothing
downstream ever has to ask which convention a camera uses.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .errors import UserError

# Flips y and z: OpenGL camera axes (y up, looking down -z) <-> OpenCV (y down, +z).
OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass
class Camera:
    """One posed view. Intrinsics are in pixels of ``width`` x ``height`` images."""

    name: str
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    world_to_camera: np.ndarray  # [4, 4] float64, OpenCV axes
    image_path: Path | None = None
    mask_path: Path | None = None
    distortion: tuple[float, ...] | None = None  # OpenCV (k1, k2, p1, p2[, k3]); None when undistorted

    def __post_init__(self) -> None:
        self.world_to_camera = np.asarray(self.world_to_camera, dtype=np.float64).reshape(4, 4)
        if self.distortion is not None and not any(self.distortion):
            self.distortion = None

    @property
    def K(self) -> np.ndarray:
        """Intrinsic matrix ``[3, 3]``."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def camera_to_world(self) -> np.ndarray:
        return np.linalg.inv(self.world_to_camera)

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates ``[3]``."""
        r, t = self.world_to_camera[:3, :3], self.world_to_camera[:3, 3]
        return -r.T @ t

    @property
    def forward(self) -> np.ndarray:
        """Optical axis (+z of the camera) in world coordinates ``[3]``."""
        return self.world_to_camera[2, :3].copy()

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates ``[M, 2]`` and camera depth ``[M]`` of world ``points [M, 3]``.

        Pixel centres are at integer + 0.5 (gsplat's convention): the 2D point is
        (fx·x/z + cx, fy·y/z + cy).
        """
        p = points @ self.world_to_camera[:3, :3].T + self.world_to_camera[:3, 3]
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack([self.fx * p[:, 0] / z + self.cx, self.fy * p[:, 1] / z + self.cy], axis=-1)
        return uv, z

    def pixels(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(column, row, depth, inside)`` of world ``points [M, 3]``: the integer pixel each projects into,
        its camera depth and whether it lies in front of the camera and inside the image (column and row
        are clipped into the image, so ``image[row, col]`` is safe to read for every point)."""
        uv, z = self.project(points)
        with np.errstate(invalid="ignore"):
            col, row = np.floor(uv[:, 0]), np.floor(uv[:, 1])
            inside = (z > 0) & (col >= 0) & (row >= 0) & (col < self.width) & (row < self.height)
        col = np.clip(np.nan_to_num(col), 0, self.width - 1).astype(int)
        row = np.clip(np.nan_to_num(row), 0, self.height - 1).astype(int)
        return col, row, z, inside

    def backproject(self, u: np.ndarray, v: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """World points ``[..., 3]`` at camera depth ``depth`` through the centres of pixels (column ``u``,
        row ``v``), any matching shapes: the inverse of :meth:`project`."""
        rays = np.stack([(u + 0.5 - self.cx) / self.fx, (v + 0.5 - self.cy) / self.fy, np.ones(np.shape(depth))], -1)
        r, t = self.world_to_camera[:3, :3], self.world_to_camera[:3, 3]
        return (rays * np.asarray(depth)[..., None] - t) @ r

    def scaled(self, factor: float) -> "Camera":
        """The same camera for images resized by ``factor`` (0.25 for a 4x downscale)."""
        return replace(
            self,
            fx=self.fx * factor,
            fy=self.fy * factor,
            cx=self.cx * factor,
            cy=self.cy * factor,
            width=int(round(self.width * factor)),
            height=int(round(self.height * factor)),
        )

    def to_json(self, root: Path | None = None) -> dict:
        """A JSON-ready dict; paths are written relative to ``root`` when given."""

        def rel(p: Path | None) -> str | None:
            if p is None:
                return None
            p = Path(p)
            if root is not None:
                try:
                    return p.resolve().relative_to(Path(root).resolve()).as_posix()
                except ValueError:
                    pass
            return str(p)

        out = {
            "name": self.name,
            "image": rel(self.image_path),
            "mask": rel(self.mask_path),
            "width": int(self.width),
            "height": int(self.height),
            "K": self.K.tolist(),
            "world_to_camera": self.world_to_camera.tolist(),
        }
        if self.distortion is not None:
            out["distortion"] = list(self.distortion)
        return out


ROTATION_TOLERANCE = 1e-3
"""How far ``RᵀR`` of a pose's rotation may stray from the identity: poses written with six or more
digits (nerfstudio, instant-ngp, COLMAP) are within 1e-5 of it, while a scaled or sheared matrix is far
outside, and every camera's centre and axes are read assuming ``R⁻¹ = Rᵀ``."""


def rigid_pose_problem(pose: np.ndarray) -> str | None:
    """What keeps a 4x4 pose (world-to-camera or camera-to-world) from being a rigid motion, or ``None``.

    Every loader calls this before it inverts a pose: a scaled, sheared, mirrored or singular matrix would
    otherwise become a camera whose centre and viewing direction disagree with its projection.
    """
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4):
        return f"must be 4x4, got shape {list(pose.shape)}"
    if not np.isfinite(pose).all():
        return "has NaN or infinite values"
    if not np.allclose(pose[3], [0.0, 0.0, 0.0, 1.0], rtol=0.0, atol=1e-9):
        return f"last row is {pose[3].tolist()}, not [0, 0, 0, 1]"
    rotation = pose[:3, :3]
    det = float(np.linalg.det(rotation))
    if abs(det) < 1e-9:
        return f"singular (its rotation block's determinant is {det:.3g})"
    error = float(np.abs(rotation.T @ rotation - np.eye(3)).max())
    if error > ROTATION_TOLERANCE:
        return (f"rotation block is not orthonormal (RᵀR differs from the identity by {error:.3g}; "
                f"poses must be rigid, without scale or shear)")
    if det < 0:
        return "rotation block is a reflection (determinant -1), not a rotation"
    return None


def camera_from_opengl_c2w(name: str, c2w: np.ndarray, fx: float, fy: float, cx: float, cy: float,
                           width: int, height: int, **paths) -> Camera:
    """A :class:`Camera` from an OpenGL-axes camera-to-world matrix (instant-ngp, nerfstudio, Blender)."""
    c2w_cv = np.asarray(c2w, dtype=np.float64) @ OPENGL_TO_OPENCV
    return Camera(name, fx, fy, cx, cy, width, height, np.linalg.inv(c2w_cv), **paths)


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """World-to-camera ``[4, 4]`` (OpenCV axes) of a camera at ``eye`` looking at ``target``."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: the up vector is parallel to the viewing direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    w2c = np.eye(4)
    w2c[:3, :3] = np.stack([x, y, z])
    w2c[:3, 3] = -w2c[:3, :3] @ eye
    return w2c


def perpendicular(v: np.ndarray) -> np.ndarray:
    """Some direction perpendicular to ``v`` (not normalised): an 'up' for :func:`look_at` when looking along ``v``.

    ``v`` is crossed with the world x axis, or with y when it lies near x (the cross product would vanish).
    """
    return np.cross(v, [1.0, 0, 0]) if abs(v[0]) < 0.9 else np.cross(v, [0, 1.0, 0])


def closest_point_to_axes(cameras: list[Camera]) -> np.ndarray:
    """The least-squares point nearest to every camera's optical axis ``[3]``.

    Where a capture orbits one object this is that object; the foundation
    tests use it to verify that a loader got the axis convention right.
    """
    a = np.zeros((3, 3))
    b = np.zeros(3)
    for cam in cameras:
        d = cam.forward / np.linalg.norm(cam.forward)
        p = np.eye(3) - np.outer(d, d)
        a += p
        b += p @ cam.center
    return np.linalg.solve(a, b)


def split_views(cameras: list[Camera], test_every: int) -> tuple[list[int], list[int]]:
    """(train indices, held-out indices): every ``test_every``-th view is held out."""
    if len(cameras) < 2 or test_every <= 0:
        return list(range(len(cameras))), []
    test = [i for i in range(len(cameras)) if i % test_every == 0]
    return [i for i in range(len(cameras)) if i % test_every != 0], test


def scene_extent(cameras: list[Camera]) -> float:
    """3DGS's 'cameras extent': 1.1 × the largest distance of a camera centre from their mean."""
    centres = np.stack([c.center for c in cameras])
    radius = float(np.linalg.norm(centres - centres.mean(0), axis=1).max())
    return 1.1 * (radius if radius > 0 else 1.0)


def scaled_cameras(cameras: list[Camera], scale: float) -> list[Camera]:
    """The cameras at ``scale`` of their resolution (the prepare stage's --resolution-scale)."""
    if not 0 < scale <= 1:
        raise UserError(f"--resolution-scale must be in (0, 1], got {scale}")
    return [c.scaled(scale) if scale != 1 else c for c in cameras]


def camera_up(cameras: list[Camera], agreement: float = 0.7) -> np.ndarray | None:
    """World up as the photographer held the camera: the mean of the views' up axes (−y in OpenCV), or
    ``None`` when they disagree (its length under ``agreement``, e.g. portrait and landscape mixed).

    Around an orbit the views' downward pitch cancels out; in a forward-facing capture it tilts the estimate
    by the common pitch, which the callers' angular tolerance absorbs."""
    ups = np.stack([-c.world_to_camera[1, :3] for c in cameras])
    mean = ups.mean(0)
    length = float(np.linalg.norm(mean))
    return mean / length if length >= agreement else None
