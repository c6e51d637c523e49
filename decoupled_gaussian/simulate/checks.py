"""Checks before and during a simulation, so a bad set-up fails with a readable message.

The peers' explicit solver diverges silently when Δt is too large, particles
leave the grid, and the process dies with CUDA error 700 or a segmentation
fault. We refuse such set-ups before the first substep and stop at the first
substep that goes wrong, naming the quantity.
"""

from __future__ import annotations

import math

import torch

from decoupled_gaussian.errors import UserError
from decoupled_gaussian.simulate.materials import Material

CFL_SAFETY = 0.8
"""Fraction of the elastic wave bound Δx·sqrt(ρ/(λ+2μ)) that Δt may use.

Measured with our solver (stiff jelly, quadratic B-splines): runs stay stable
up to 1.0× the bound, grow unstable at 1.1× and blow up within a few substeps
at 1.3×, so 0.8 leaves room for the stiffening of compressed material.
"""


class SimulationError(UserError):
    """The run became unstable; the message names the substep and the quantity."""


def check_finite(name: str, t: torch.Tensor) -> None:
    bad = ~torch.isfinite(t)
    if bad.any():
        idx = int(bad.reshape(t.shape[0], -1).any(dim=1).nonzero()[0, 0])
        raise UserError(f"{name}: non-finite value at particle {idx}")


def check_inside_grid(x: torch.Tensor, n_grid: int, dx: float, padding: int) -> None:
    """Every particle must sit `padding` cells inside the grid (its B-spline stencil must stay in range)."""
    lo, hi = padding * dx, (n_grid - padding) * dx
    out = ((x < lo) | (x > hi)).any(dim=1)
    if out.any():
        i = int(out.nonzero()[0, 0])
        p = ", ".join(f"{c:.4g}" for c in x[i].tolist())
        raise UserError(
            f"particle {i} at ({p}) is outside the grid margin [{lo:.4g}, {hi:.4g}] "
            f"({int(out.sum())} particles in all); enlarge sim_area / grid_lim or move the object"
        )


def stable_dt(material: Material, dx: float, safety: float = CFL_SAFETY) -> float:
    """Largest Δt the elastic CFL bound allows: safety · Δx · sqrt(ρ / (λ + 2μ))."""
    return safety * dx * math.sqrt(material.density / material.max_wave_modulus())


def check_time_step(dt: float, materials: list[Material], dx: float, v: torch.Tensor,
                    safety: float = CFL_SAFETY) -> None:
    """Elastic (wave speed) and advective (|v|·Δt ≤ Δx) bounds; the message gives the largest stable Δt."""
    if not (dt > 0 and math.isfinite(dt)):
        raise UserError(f"substep_dt = {dt!r} must be > 0")
    for i, m in enumerate(materials):
        limit = stable_dt(m, dx, safety)
        if dt > limit:
            raise UserError(
                f"substep_dt = {dt:.3g} exceeds the elastic CFL bound of material {i} "
                f"(E = {max(m.E, m.melting.E_end if m.melting else 0):.3g}, nu = {m.nu}, "
                f"density = {m.density:.3g}, dx = {dx:.4g}): "
                f"the largest stable substep_dt is {limit:.3g} "
                f"(= {safety} * dx * sqrt(density / (lambda + 2 mu)); lower substep_dt or E, or use a coarser grid)"
            )
    vmax = float(v.norm(dim=1).max()) if v.numel() else 0.0
    if vmax * dt > dx:
        raise UserError(
            f"substep_dt = {dt:.3g} violates the advective bound: max |v| = {vmax:.3g} moves "
            f"{vmax * dt / dx:.2f} cells per substep; the largest stable substep_dt is {dx / vmax:.3g}"
        )
