"""Differentiable Gaussian rendering: the N-channel Warp rasterizer and its helpers.

``rasterize`` blends any per-Gaussian channels (paper eq. 1); ``render_sh`` renders
3DGS view-dependent colour for a camera; ``render_planar`` adds PGSR normal,
distance and unbiased-depth maps (paper eq. 2) in the same pass.
"""
from .helpers import (
    PlanarRender,
    camera_center,
    camera_tensors,
    plane_normals_distances,
    render_planar,
    render_sh,
    sh_colors,
)
from .rasterize import rasterize

__all__ = [
    "PlanarRender",
    "camera_center",
    "camera_tensors",
    "plane_normals_distances",
    "rasterize",
    "render_planar",
    "render_sh",
    "sh_colors",
]
