"""The simulate stage: MLS-MPM in Warp on the restored object's Gaussians (paper §3.2, §4.3)."""

from decoupled_gaussian.simulate.config import SimConfig, load_config, parse_config, simulate_config
from decoupled_gaussian.simulate.materials import Material, Melting
from decoupled_gaussian.simulate.setup import SimSpace, derive_sim_space
from decoupled_gaussian.simulate.solver import (
    FrameState,
    MPMSolver,
    Particles,
    SolverOptions,
    estimate_particle_volumes,
    simulate,
)

__all__ = [
    "FrameState", "MPMSolver", "Material", "Melting", "Particles", "SimConfig", "SimSpace", "SolverOptions",
    "derive_sim_space", "estimate_particle_volumes", "load_config", "parse_config", "simulate",
    "simulate_config",
]
