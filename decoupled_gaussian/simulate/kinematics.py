"""Gaussian kinematics: how the rendered Gaussians follow the simulated particles (PhysGaussian §4, paper §4.3).

The centre moves with its particle, the covariance deforms as Σ_t = F Σ₀ Fᵀ,
and view-dependent SH are rotated by the rotation R of F's polar
decomposition F = R S, through the Wigner-D rotation of ``decoupled_gaussian.sh``.
"""

from __future__ import annotations

import torch

from decoupled_gaussian.gaussians import GaussianCloud, rotmat_to_quat
from decoupled_gaussian.sh import rotate_sh


def polar_rotation(F: torch.Tensor) -> torch.Tensor:  # [N, 3, 3] -> [N, 3, 3]
    """R = U Vᵀ from the SVD, with the sign fixed so det R = +1."""
    U, _, Vh = torch.linalg.svd(F.to(torch.float64))
    d = torch.det(U @ Vh)
    U = U.clone()
    U[:, :, 2] *= d[:, None]
    return (U @ Vh).to(F.dtype)


def deform_gaussians(x: torch.Tensor, F: torch.Tensor, cov0: torch.Tensor, sh0: torch.Tensor,
                     rotations: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(means [N,3], covariances [N,3,3], sh [N,K,3]) of the Gaussians at one frame.

    x: [N, 3] particle positions, F: [N, 3, 3], cov0: [N, 3, 3] initial covariances,
    sh0: [N, K, 3] initial SH. `rotations` may pass R when the caller already has it.
    """
    R = polar_rotation(F) if rotations is None else rotations
    cov = F @ cov0 @ F.transpose(1, 2)
    return x, cov, rotate_sh(sh0, R)


def covariance_to_quat_scale(cov: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:  # [N,3,3] -> [N,4], [N,3]
    """Quaternions (wxyz) and log-scales with R diag(s²) Rᵀ = Σ, so a deformed Gaussian can be stored as 3DGS."""
    evals, evecs = torch.linalg.eigh(cov.to(torch.float64))
    evecs = evecs * torch.sign(torch.det(evecs))[:, None, None]  # proper rotation
    log_scales = 0.5 * torch.log(evals.clamp_min(1e-30))
    return rotmat_to_quat(evecs).to(cov.dtype), log_scales.to(cov.dtype)


def deformed_cloud(cloud0: GaussianCloud, x: torch.Tensor, F: torch.Tensor) -> GaussianCloud:
    """The first len(cloud0) particles' Gaussians at one frame (all in simulation space).

    cloud0: the Gaussians at rest; x [N, 3] and F [N, 3, 3] their particles' state in input order.
    """
    means, cov, sh = deform_gaussians(x, F, cloud0.covariances, cloud0.sh)
    quats, log_scales = covariance_to_quat_scale(cov)
    extras = {k: v.clone() for k, v in cloud0.extras.items()}
    return GaussianCloud(means.clone(), quats, log_scales, cloud0.opacity_logits.clone(), sh, extras)
