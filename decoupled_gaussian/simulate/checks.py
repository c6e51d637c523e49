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
from decoupled_gaussian.runtime import available_memory
from decoupled_gaussian.simulate.materials import Material

CFL_SAFETY = 0.8
"""Fraction of the elastic wave bound Δx·sqrt(ρ/(λ+2μ)) that Δt may use.

Measured with our solver (stiff jelly, quadratic B-splines): runs stay stable
up to 1.0× the bound, grow unstable at 1.1× and blow up within a few substeps
at 1.3×, so 0.8 leaves room for the stiffening of compressed material.
"""


MAX_SUBSTEPS = 10**7
"""The most substeps a run may ask for: 70x the 5e4-1.5e5 of the peers' configs (125-150 frames of 400-1000
substeps), hours of compute even on a toy grid (docs/decisions.md, "How long and how large a simulation may
be"). A frame_num of 1e12 or a substep_dt of 1e-300 would otherwise loop for ever without a word."""

MAX_FRAMES = 10**5
"""The most frames a run may render: an hour of video at 25 fps is 9e4 frames, each one a render and an MP4 frame."""

GRID_NODE_BYTES = 16 + 12
"""Per grid node: the momentum and mass (vec4) and the velocity (vec3) grids, float32."""
SCENE_NODE_BYTES = 1
"""Per grid node with a scene: its Dirichlet mask (uint8)."""
PARTICLE_BYTES = 4 * (3 + 1 + 1 + 1 + 3 + 9 + 9 + 9 + 4 + 1 + 1 + 1 + 1) + 8
"""Per particle: x, vol, material, object, v, F, C, tau, q, plastic, damage, mass, hold time (4 bytes a number),
and its slot in the input order (int64)."""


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


def check_padding(padding: int, n_grid: int, where: str = "bounding_box") -> None:
    """The walls ``padding`` cells in from each side must leave the object room: the derived simulation area keeps
    one more cell clear of each wall and needs two cells of its own, so padding <= n_grid / 2 - 2."""
    most = n_grid // 2 - 2
    if padding > most:
        raise UserError(f"{where}.padding = {padding} cells leaves no room between the walls of the "
                        f"n_grid = {n_grid} grid: it must be at most {most} cells (n_grid / 2 - 2)")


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


def check_run_length(frame_num: int, frame_dt: float, dt: float, where: str = "config") -> None:
    """Refuse a run of more than MAX_FRAMES frames or MAX_SUBSTEPS substeps, naming the count it asked for."""
    per_frame = frame_dt / dt
    total = frame_num * per_frame
    if total > MAX_SUBSTEPS:
        raise UserError(f"{where}: frame_num = {frame_num} frames of {per_frame:.3g} substeps (frame_dt = {frame_dt:g} "
                        f"/ substep_dt = {dt:g}) make {total:.3g} substeps, more than the {MAX_SUBSTEPS:.0e} one run "
                        "may take; lower frame_num or frame_dt, or raise substep_dt")
    if frame_num > MAX_FRAMES:
        raise UserError(f"{where}.frame_num = {frame_num} frames: more than the {MAX_FRAMES:.0e} frames one run may "
                        "render; lower frame_num")


def simulation_bytes(n_grid: int, n_particles: int, scene: bool, grid_parts: int = 1) -> int:
    """The bytes a solver allocates: its grids (and their block flags) and its particle state; ``grid_parts``: its
    P2G accumulators, each beyond the first another momentum grid (``MPMSolver.p2g_parts``)."""
    blocks = -(-n_grid // 4)
    return n_grid**3 * _node_bytes(scene, grid_parts) + 4 * blocks**3 + PARTICLE_BYTES * n_particles


def _node_bytes(scene: bool, grid_parts: int) -> int:
    return GRID_NODE_BYTES + (SCENE_NODE_BYTES if scene else 0) + 16 * (grid_parts - 1)


def _size(n: float) -> str:
    for unit, scale in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6)):
        if n >= scale:
            return f"{n / scale:.3g} {unit}"
    return f"{n / 1e3:.3g} kB"


def check_memory(n_grid: int, n_particles: int, scene: bool, device: str, grid_parts: int = 1) -> None:
    """Refuse a grid and particle count whose buffers need more memory than ``device`` has free, before any of it
    is allocated (n_grid 10000 would ask for terabytes)."""
    need = simulation_bytes(n_grid, n_particles, scene, grid_parts)
    free, where = available_memory(device)
    if need > free:
        raise UserError(f"n_grid = {n_grid} with {n_particles} particles needs about {_size(need)} "
                        f"({n_grid}^3 nodes x {_node_bytes(scene, grid_parts)} bytes + "
                        f"{PARTICLE_BYTES} bytes a particle), more than the {_size(free)} free ({where}); "
                        "lower n_grid")
