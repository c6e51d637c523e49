"""Physics in real units (issue 20), checked against independent truth.

- official configs under ``"units": "simulation"`` against a trajectory stored before the change;
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from decoupled_gaussian.io.ply import read_ply, write_ply
from decoupled_gaussian.simulate.config import parse_config
from decoupled_gaussian.simulate.stage import simulate_stage
from decoupled_gaussian.simulate.video import RenderOptions
from test_simulate_stage import base_config, cloud_at, lattice

DATA = Path(__file__).parent / "data"
OFFICIAL_REFERENCE = DATA / "official_config_trajectory.npz"

OFFICIAL = base_config(
    g=[0, 0, -9.8], rotation_degree=[90.0], rotation_axis=[0], z_offset=0.05, frame_num=5,
    boundary_conditions=[
        {"type": "bounding_box"},
        {"type": "particle_impulse", "force": [0.0, 0.02, 0.0], "point": [0.5, 0.5, 0.5], "size": [0.5, 0.5, 0.1],
         "num_dt": 10, "start_time": 0.0},
        {"type": "cuboid", "point": [0.5, 0.5, 0.55], "size": [0.2, 0.2, 0.03], "velocity": [0.2, 0.0, 0.0],
         "start_time": 0.01, "end_time": 0.03},
        {"type": "surface_collider", "point": [0.5, 0.5, 0.49], "normal": [0.0, 0.2, 1.0], "surface": "slip",
         "friction": 0.3},
    ])
"""An official DecoupledGaussian-style config: the rotation keys, z_offset, and boundary conditions whose
coordinates, velocities and forces are in the simulation box."""


def official_run(tmp_path: Path) -> dict[str, np.ndarray]:
    """The frames' Gaussian means [frames, N, 3] and the last frame's covariances of OFFICIAL on a small cube
    over a floor (its scene Gaussians are Dirichlet nodes)."""
    write_ply(tmp_path / "obj.ply", cloud_at(lattice((-0.1, 0.5, -0.1), (0.1, 0.7, 0.1), 0.04), seed=3))
    write_ply(tmp_path / "floor.ply", cloud_at(lattice((-0.4, 0.44, -0.4), (0.4, 0.48, 0.4), 0.04), seed=4,
                                               degree=0, log_scale=-4.5))
    res = simulate_stage(parse_config(OFFICIAL), out=tmp_path / "o", objects=[tmp_path / "obj.ply"],
                         scene=tmp_path / "floor.ply", render=RenderOptions(width=16, height=16, ply_every=1))
    frames = [read_ply(p) for p in res.frame_plys]
    return {"means": torch.stack([f.means for f in frames]).numpy(),
            "covariances": frames[-1].covariances.numpy()}


def test_official_config_moves_as_before_the_units_change(tmp_path):
    """OFFICIAL defaults to "units": "simulation" (it carries rotation_degree): its g, forces, velocities and
    boundary coordinates stay box quantities. The stored trajectory was made by official_run at commit 4db1aed,
    before physical units existed; each of its three boundary conditions moves the cube by 8e-5 to 6e-3 there,
    so a conversion applied to any of them shows."""
    ref = np.load(OFFICIAL_REFERENCE)
    run = official_run(tmp_path)
    np.testing.assert_allclose(run["means"], ref["means"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(run["covariances"], ref["covariances"], rtol=1e-4, atol=1e-10)
