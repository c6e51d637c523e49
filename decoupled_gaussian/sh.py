"""Real spherical harmonics in the 3DGS convention, and their rotation.

Coefficients are stored as ``[N, K, 3]`` with ``K = (degree + 1) ** 2``; index 0
is the DC term, then degree 1 (3 terms), degree 2 (5), degree 3 (7), in the
basis order and sign convention of the original 3DGS code, so our PLYs and
colours match every 3DGS viewer.

Rotation (paper suppl. A) needs, per degree l, the (2l+1)x(2l+1) matrix that
maps coefficients of f to coefficients of f∘R⁻¹. The paper builds it from Euler
angles with Wigner-D; we build the same matrix exactly by sampling: degree-l
SH span a rotation-invariant space, so evaluating the basis at 2l+1+ fixed
directions e_i and at Rᵀe_i and solving the (well-conditioned, precomputed)
linear system gives the matrix with no Euler-angle singularities, batched over
one rotation per Gaussian (needed by the simulator, where every particle has
its own rotation).
"""
from __future__ import annotations

import math

import torch

C0 = 0.28209479177387814
C1 = 0.4886025119029199
C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
C3 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)

MAX_DEGREE = 3


def num_coeffs(degree: int) -> int:
    """Number of SH coefficients per colour channel for ``degree``."""
    return (degree + 1) ** 2


def degree_from_coeffs(k: int) -> int:
    """Inverse of :func:`num_coeffs`; raises for a count that is not a square ≤ 16."""
    d = int(round(math.sqrt(k))) - 1
    if d < 0 or d > MAX_DEGREE or num_coeffs(d) != k:
        raise ValueError(f"{k} SH coefficients per channel is not (d+1)^2 for a degree d in 0..3")
    return d


def sh_basis(dirs: torch.Tensor, degree: int) -> torch.Tensor:
    """Real SH basis values ``[..., K]`` at unit directions ``dirs [..., 3]``."""
    x, y, z = dirs[..., 0], dirs[..., 1], dirs[..., 2]
    out = [torch.full_like(x, C0)]
    if degree >= 1:
        out += [-C1 * y, C1 * z, -C1 * x]
    if degree >= 2:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        out += [
            C2[0] * xy,
            C2[1] * yz,
            C2[2] * (2.0 * zz - xx - yy),
            C2[3] * xz,
            C2[4] * (xx - yy),
        ]
    if degree >= 3:
        out += [
            C3[0] * y * (3.0 * xx - yy),
            C3[1] * xy * z,
            C3[2] * y * (4.0 * zz - xx - yy),
            C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy),
            C3[4] * x * (4.0 * zz - xx - yy),
            C3[5] * z * (xx - yy),
            C3[6] * x * (xx - 3.0 * yy),
        ]
    return torch.stack(out, dim=-1)


def eval_sh(sh: torch.Tensor, dirs: torch.Tensor, degree: int | None = None) -> torch.Tensor:
    """Evaluate SH colour ``[N, 3]`` for coefficients ``sh [N, K, 3]`` at unit ``dirs [N, 3]``.

    Returns the raw SH sum; 3DGS adds 0.5 and clamps at 0 to get RGB
    (see :func:`sh_to_rgb`). ``degree`` may be lower than the stored one
    (3DGS grows the active degree during training).
    """
    stored = degree_from_coeffs(sh.shape[-2])
    degree = stored if degree is None else min(degree, stored)
    basis = sh_basis(dirs, degree)  # [N, K']
    return torch.einsum("nk,nkc->nc", basis, sh[:, : num_coeffs(degree)])


def sh_to_rgb(sh: torch.Tensor, dirs: torch.Tensor, degree: int | None = None) -> torch.Tensor:
    """RGB as the 3DGS rasterizer computes it: ``max(eval_sh + 0.5, 0)``."""
    return torch.clamp_min(eval_sh(sh, dirs, degree) + 0.5, 0.0)


def rgb_to_sh0(rgb: torch.Tensor) -> torch.Tensor:
    """DC coefficient that renders as ``rgb`` (inverse of the DC part of :func:`sh_to_rgb`)."""
    return (rgb - 0.5) / C0


def sh0_to_rgb(sh0: torch.Tensor) -> torch.Tensor:
    """The view-independent colour a DC coefficient renders as, before clamping (inverse of :func:`rgb_to_sh0`)."""
    return sh0 * C0 + 0.5


def _fibonacci_directions(n: int) -> torch.Tensor:
    """``n`` well-spread unit directions (float64), fixed so the solve is reproducible."""
    i = torch.arange(n, dtype=torch.float64) + 0.5
    z = 1.0 - 2.0 * i / n
    r = torch.sqrt(1.0 - z * z)
    phi = math.pi * (3.0 - math.sqrt(5.0)) * i
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], dim=-1)


_SAMPLES = _fibonacci_directions(32)


def sh_rotation_matrices(rot: torch.Tensor, degree: int) -> list[torch.Tensor]:
    """Per-degree rotation matrices ``D^l [B, 2l+1, 2l+1]`` for rotations ``rot [B, 3, 3]``.

    ``D^l`` maps the degree-l coefficients ``c`` of f to those of g(d) = f(Rᵀd),
    so ``eval(D c, R d) == eval(c, d)``. Computed in float64.
    """
    rot = rot.to(torch.float64)
    e = _SAMPLES.to(rot.device)  # [S, 3]
    basis_e = sh_basis(e, degree)  # [S, K]
    rotated = torch.einsum("bji,sj->bsi", rot, e)  # Rᵀ e_i, [B, S, 3]
    basis_r = sh_basis(rotated, degree)  # [B, S, K]
    mats = []
    for band in range(1, degree + 1):
        sl = slice(band * band, (band + 1) * (band + 1))
        pinv = torch.linalg.pinv(basis_e[:, sl])  # [2l+1, S]
        mats.append(torch.einsum("ks,bsm->bkm", pinv, basis_r[:, :, sl]))
    return mats


def rotate_sh(sh: torch.Tensor, rot: torch.Tensor, chunk: int = 65_536) -> torch.Tensor:
    """Rotate coefficients ``sh [N, K, 3]`` by ``rot`` ([3,3] shared or [N,3,3] per Gaussian).

    The DC term is rotation invariant; degrees 1..3 are mixed within each degree. Gaussians whose
    higher-degree coefficients are all zero (an object's dense interior, most of its Gaussians) are
    unchanged by any rotation and skipped; the rest go in chunks of ``chunk``, since the per-Gaussian
    solve holds ~10 KB of float64 each.
    """
    degree = degree_from_coeffs(sh.shape[-2])
    out = sh.clone()
    if degree == 0:
        return out
    batched = rot.dim() == 3
    todo = torch.nonzero(sh[:, 1:].flatten(1).abs().amax(1) > 0).flatten()
    shared = None if batched else sh_rotation_matrices(rot[None], degree)
    for start in range(0, len(todo), chunk):
        idx = todo[start : start + chunk]
        mats = sh_rotation_matrices(rot[idx], degree) if batched else shared
        for band, d in enumerate(mats, start=1):
            block = sh[idx, band * band : (band + 1) * (band + 1)].to(torch.float64)
            rotated = torch.einsum("nkm,nmc->nkc", d, block) if batched else torch.einsum("km,nmc->nkc", d[0], block)
            out[idx, band * band : (band + 1) * (band + 1)] = rotated.to(sh.dtype)
    return out
