"""Normals of flattened Gaussians (paper suppl. "Normals Disambiguities").

Prepare writes them into ``scene.ply`` and restore votes them again for the segmented clouds, so they live
here, below both stages.

The normal is the shortest scale axis. Its sign is ambiguous, so every
training view that sees the Gaussian votes: observed surfaces face the camera,
so the normal must make an angle above 90° with the viewing direction
(n·(k − c) < 0). The majority wins.
"""
from __future__ import annotations

import torch

from .cameras import Camera
from .gaussians import GaussianCloud


def shortest_axis(cloud: GaussianCloud) -> torch.Tensor:
    """Unit shortest-axis directions ``[N, 3]`` (sign arbitrary)."""
    idx = cloud.log_scales.argmin(dim=-1)
    rot = cloud.rotations
    return rot[torch.arange(len(cloud)), :, idx]


def voted_normals(cloud: GaussianCloud, cameras: list[Camera]) -> torch.Tensor:
    """Shortest-axis normals ``[N, 3]`` oriented by a vote over the views in which each centre is visible."""
    n = shortest_axis(cloud).detach().double()
    k = cloud.means.detach().double()
    votes = torch.zeros(len(cloud), dtype=torch.float64)
    for cam in cameras:
        inside = torch.from_numpy(cam.pixels(k.numpy())[3])
        facing = ((k - torch.from_numpy(cam.center)) * n).sum(-1) < 0
        votes += inside * torch.where(facing, 1.0, -1.0)
    sign = torch.where(votes < 0, -1.0, 1.0)
    return (n * sign[:, None]).to(cloud.means.dtype)
