"""The scene patch M_S as flattened Gaussians (suppl. "Mesh2Gaussians"); its remeshing is :mod:`.remesh`.

For a triangle v1 v2 v3 with centroid k = (v1 + v2 + v3)/3:
r1 = (v2 − k) × (v3 − k) normalised (the face normal), r2 = (v2 − k)/|v2 − k|,
r3 = v3 − k with its r1 and r2 components removed, normalised (one Gram–Schmidt
step), R = [r1 r2 r3]; scales s1 = ε along r1, s2 = |v2 − k|, s3 = |r3ᵀ(v3 − k)|.
Where R is a reflection (det −1) r3 is negated before it becomes a quaternion:
the Gaussian is symmetric about each axis, so its covariance is unchanged.
"""
from __future__ import annotations

import numpy as np
import torch

from ..errors import UserError
from ..gaussians import GaussianCloud, rotmat_to_quat
from ..sh import num_coeffs


def triangle_frames(vertices: np.ndarray, faces: np.ndarray,
                    eps: float = 1e-8) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centres ``[F, 3]``, rotations ``[F, 3, 3]`` (columns r1 r2 r3, proper) and scales ``[F, 3]``."""
    v = np.asarray(vertices, np.float64)[np.asarray(faces, np.int64)]  # [F, 3, 3]
    k = v.mean(1)
    a, b = v[:, 1] - k, v[:, 2] - k
    cross = np.cross(a, b)
    r1 = cross / np.linalg.norm(cross, axis=1, keepdims=True)
    s2 = np.linalg.norm(a, axis=1)
    r2 = a / s2[:, None]
    r3 = b - (b * r1).sum(1, keepdims=True) * r1 - (b * r2).sum(1, keepdims=True) * r2
    r3 /= np.linalg.norm(r3, axis=1, keepdims=True)
    s3 = np.abs((r3 * b).sum(1))
    rot = np.stack([r1, r2, r3], -1)
    rot[np.linalg.det(rot) < 0, :, 2] *= -1
    scales = np.stack([np.full(len(k), eps), s2, s3], -1)
    return k, rot, scales


def drop_degenerate(vertices: np.ndarray, faces: np.ndarray, rel: float = 1e-6) -> np.ndarray:
    """Faces whose area is not negligible (the formulas divide by it)."""
    v = np.asarray(vertices, np.float64)[faces]
    area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    return faces[area > rel * max(float(np.median(area)), 1e-30)]


def mesh_to_gaussians(vertices: np.ndarray, faces: np.ndarray, eps: float = 1e-8, sh_degree: int = 3) -> GaussianCloud:
    """One flattened Gaussian per triangle; opacity and colour are placeholders set later (§4.2.4)."""
    faces = drop_degenerate(vertices, np.asarray(faces, np.int64))
    if len(faces) == 0:
        raise UserError("the scene patch mesh has no triangles")
    k, rot, scales = triangle_frames(vertices, faces, eps)
    n = len(k)

    def f32(a):
        return torch.as_tensor(np.asarray(a), dtype=torch.float32)

    return GaussianCloud(f32(k), rotmat_to_quat(torch.as_tensor(rot)).float(), f32(np.log(scales)),
                         torch.zeros(n), torch.zeros(n, num_coeffs(sh_degree), 3),
                         {"normals": f32(rot[:, :, 0])})


def crop_faces(vertices: np.ndarray, faces: np.ndarray, lo: np.ndarray,
               hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The faces whose centroid lies in box [lo, hi], with their vertices re-indexed."""
    c = np.asarray(vertices)[faces].mean(1)
    return select_faces(vertices, faces, ((c >= lo) & (c <= hi)).all(1))


def select_faces(vertices: np.ndarray, faces: np.ndarray, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The faces where ``keep`` [F] is true, with only their vertices, re-indexed."""
    used, inverse = np.unique(faces[keep], return_inverse=True)
    return np.asarray(vertices)[used], inverse.reshape(-1, 3)
