"""Differentiable Gaussian rendering: the N-channel Warp rasterizer and its helpers."""
from .rasterize import rasterize

__all__ = ["rasterize"]
