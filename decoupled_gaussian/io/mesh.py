"""Triangle meshes as PLY files: the benchmark's ground-truth geometry and restore's Poisson meshes.

One writer for every mesh output, so each opens the same way in Open3D, MeshLab or Blender.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from plyfile import PlyData, PlyElement

from .atomic import atomic_write


def write_mesh_ply(path: Path, vertices: np.ndarray, faces: np.ndarray, vertex_type: str = "f4") -> None:
    """A triangle mesh PLY (binary), written atomically.

    ``vertex_type`` is the numpy type the coordinates are stored as: ``"f4"`` for geometry built in float32,
    ``"f8"`` for meshes computed in double precision (Poisson), which keep every digit.
    """
    v = np.empty(len(vertices), dtype=[("x", vertex_type), ("y", vertex_type), ("z", vertex_type)])
    v["x"], v["y"], v["z"] = np.asarray(vertices, vertex_type).T
    fc = np.empty(len(faces), dtype=[("vertex_indices", "i4", (3,))])
    fc["vertex_indices"] = faces
    with atomic_write(path) as f:
        PlyData([PlyElement.describe(v, "vertex"), PlyElement.describe(fc, "face")]).write(f)
