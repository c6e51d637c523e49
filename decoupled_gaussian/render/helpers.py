"""Renders built on :func:`rasterize`: SH colour for a camera, and PGSR planar depth.

Both put everything they blend into one rasterizer pass as extra channels,
so a colour image, a normal map and a distance map cost one sort and one
compositing loop.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..cameras import Camera
from ..devices import to_device
from ..gaussians import quat_to_rotmat
from ..sh import degree_from_coeffs, num_coeffs
from .autograd import SHColorFunction
from .rasterize import rasterize


def camera_tensors(camera: Camera, device: torch.device | str = "cpu") -> tuple[torch.Tensor, torch.Tensor, int, int]:
    """``(viewmat [4,4], K [3,3], width, height)`` of a :class:`Camera` as float32 tensors.

    :func:`rasterize` reads the camera on the host, so the renders here keep these on the CPU and copy to the
    Gaussians' device only what they compute with there (:func:`to_device`, no synchronisation)."""
    viewmat = torch.as_tensor(camera.world_to_camera, dtype=torch.float32, device=device)
    K = torch.as_tensor(camera.K, dtype=torch.float32, device=device)
    return viewmat, K, int(camera.width), int(camera.height)


def camera_center(viewmat: torch.Tensor) -> torch.Tensor:
    """World position ``[3]`` of a world-to-camera ``viewmat [4,4]``: −Rᵀt."""
    return -viewmat[:3, :3].T @ viewmat[:3, 3]


def sh_colors(means: torch.Tensor, sh_dc: torch.Tensor, sh_rest: torch.Tensor, viewmat: torch.Tensor,
              degree: int | None = None) -> torch.Tensor:
    """Per-Gaussian RGB ``[N, 3]`` seen from this camera, as 3DGS: SH evaluated along the unit direction from
    the camera centre to each mean, + 0.5, clamped at 0; differentiable in all three tensors.

    The coefficients come as the DC ``[N, 1, 3]`` and the rest ``[N, K−1, 3]`` (a stored ``sh`` passes
    ``sh[:, :1], sh[:, 1:]``); ``degree`` may be below the stored one (3DGS grows it during training).
    Warp kernels (:class:`.autograd.SHColorFunction`); :func:`decoupled_gaussian.sh.sh_to_rgb` is their
    torch reference."""
    stored = degree_from_coeffs(1 + sh_rest.shape[1])
    count = num_coeffs(stored if degree is None else min(degree, stored)) - 1
    centre = tuple(float(v) for v in camera_center(viewmat.detach().double().cpu()))
    return SHColorFunction.apply(means.float().contiguous(), sh_dc.float(), sh_rest.float(), centre, count)


def render_sh(
    means: torch.Tensor,  # [N, 3]
    quats: torch.Tensor,  # [N, 4] wxyz
    scales: torch.Tensor,  # [N, 3] activated
    opacities: torch.Tensor,  # [N] activated
    sh: torch.Tensor,  # [N, K, 3] SH coefficients, K = (degree+1)²
    camera: Camera,
    sh_degree: int | None = None,  # active degree (≤ stored); None = all
    background: torch.Tensor | None = None,  # [3]
) -> tuple[torch.Tensor, torch.Tensor, dict]:
    """RGB image ``[H,W,3]``, alpha ``[H,W,1]`` and meta of :func:`rasterize` for ``camera``."""
    viewmat, K, width, height = camera_tensors(camera)
    colors = sh_colors(means, sh[:, :1], sh[:, 1:], viewmat, sh_degree)
    return rasterize(means, quats, scales, opacities, colors, viewmat, K, width, height, background)


def plane_normals_distances(
    means: torch.Tensor, quats: torch.Tensor, scales: torch.Tensor, viewmat: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """PGSR per-Gaussian plane (paper §4.1.1): camera-frame normal ``[N,3]`` along the
    shortest axis, flipped to face the camera, and distance ``[N]`` d = |nᵀ(k − c)|."""
    rot = to_device(viewmat[:3, :3].to(means.dtype), means.device)
    axes = quat_to_rotmat(quats)  # [N, 3, 3], columns are the Gaussian's axes
    shortest = scales.detach().argmin(dim=-1)
    normal = axes.gather(2, shortest[:, None, None].expand(-1, 3, 1))[..., 0] @ rot.T
    centre = means @ rot.T + to_device(viewmat[:3, 3].to(means.dtype), means.device)  # k − c in camera frame
    dot = (normal * centre).sum(-1)
    facing = torch.where(dot > 0, -torch.ones_like(dot), torch.ones_like(dot))
    return normal * facing[:, None], dot.abs()


@dataclass
class PlanarRender:
    """One PGSR pass: colours plus the maps of paper eq. 2 (all ``[H, W, ·]``)."""

    image: torch.Tensor  # [H, W, C]
    alpha: torch.Tensor  # [H, W, 1]
    normal: torch.Tensor  # [H, W, 3] blended camera-frame normal n(p) (not renormalised)
    distance: torch.Tensor  # [H, W, 1] blended plane distance d(p)
    depth: torch.Tensor  # [H, W, 1] unbiased depth D(p) (camera z); 0 where no plane faces the pixel
    median_depth: torch.Tensor  # [H, W, 1] the median Gaussian's own ray–plane depth; 0 where T stays ≥ 0.5
    meta: dict


def render_planar(
    means: torch.Tensor,  # [N, 3]
    quats: torch.Tensor,  # [N, 4] wxyz
    scales: torch.Tensor,  # [N, 3] activated
    opacities: torch.Tensor,  # [N] activated
    colors: torch.Tensor,  # [N, C]
    camera: Camera,
    background: torch.Tensor | None = None,  # [C]
) -> PlanarRender:
    """Colours, normal and distance maps in one pass, and the unbiased depth (paper eq. 2).

    With normals facing the camera, a point X on the local plane satisfies
    nᵀX = −d, so along the pixel ray X = D·K⁻¹p̃ the depth is D = d / (−nᵀK⁻¹p̃):
    the paper's formula with the sign of its outward-facing normal made explicit.
    Blending n and d with the same weights leaves the ratio unbiased by alpha.

    ``median_depth`` is the same formula on the plane of the median Gaussian alone
    (the one that takes transmittance below 0.5, as 2DGS/RaDe-GS's median depth):
    blended n and d mix the first surface with what lies behind it wherever that
    surface is semi-transparent, which pulls D behind the surface; the median
    Gaussian is on the first surface that is half opaque.
    """
    viewmat, K, width, height = camera_tensors(camera)
    normal, dist = plane_normals_distances(means, quats, scales, viewmat)
    nc = colors.shape[1]
    stacked = torch.cat([colors, normal, dist[:, None]], dim=1)
    bg = None
    if background is not None:
        bg = torch.cat([background.to(stacked), torch.zeros(4, dtype=stacked.dtype, device=stacked.device)])
    out, alpha, meta = rasterize(means, quats, scales, opacities, stacked, viewmat, K, width, height, bg)
    n_map, d_map = out[..., nc : nc + 3], out[..., nc + 3 :]
    v, u = torch.meshgrid(torch.arange(height, device=means.device), torch.arange(width, device=means.device),
                          indexing="ij")
    pix = torch.stack([u + 0.5, v + 0.5, torch.ones_like(u, dtype=torch.float32)], -1).float()  # p̃ at pixel centres
    rays = pix @ to_device(torch.linalg.inv(K).T, means.device)  # K⁻¹p̃, z = 1
    depth = _ray_plane_depth(n_map, d_map, rays)
    ids = meta["median_ids"].long()
    hit = (ids >= 0)[..., None]
    g = ids.clamp_min(0)
    median = torch.where(hit, _ray_plane_depth(normal[g], dist[g][..., None], rays), torch.zeros_like(depth))
    return PlanarRender(out[..., :nc], alpha, n_map, d_map, depth, median, meta)


def _ray_plane_depth(normal: torch.Tensor, dist: torch.Tensor, rays: torch.Tensor) -> torch.Tensor:
    """D = d / (−nᵀK⁻¹p̃) for ``normal [H,W,3]``, ``dist [H,W,1]``, ``rays [H,W,3]``; 0 where no plane faces the ray."""
    denom = -(normal * rays).sum(-1, keepdim=True)
    ok = denom > 1e-6
    return torch.where(ok, dist / torch.where(ok, denom, torch.ones_like(denom)), torch.zeros_like(denom))
