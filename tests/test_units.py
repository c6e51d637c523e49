"""Physics in real units (issue 20), checked against independent truth.

- official configs under ``"units": "simulation"`` against a trajectory stored before the change;
- free fall in world units against ½gt² for objects of 0.1, 0.5 and 2 units at two metres per unit,
  and the issue's end-to-end check through ``dgs simulate``;
- momentum: impulses in a turned grid change the world momentum by F·Δt;
- a block on an inclined plane with friction μ against g(sin θ − μ cos θ);
- a stiff elastic drop against PyBullet's rigid body.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from decoupled_gaussian.cli import main
from decoupled_gaussian.errors import UserError
from decoupled_gaussian.io.ply import read_ply, write_ply
from decoupled_gaussian.simulate import validation
from decoupled_gaussian.simulate.config import parse_config
from decoupled_gaussian.simulate.setup import SimSpace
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


def summary_of(out: Path) -> dict:
    return json.loads((out / "simulation.json").read_text())["metrics"]


def cube_ply(path: Path, side: float, base_z: float = 0.0, per_side: int = 5) -> Path:
    """A cube of Gaussians (a lattice of per_side³ centres) standing on z = base_z, centred on the z axis."""
    write_ply(path, validation.gaussians_at(validation.lattice_cube(side, per_side, base_z), side / per_side / 2))
    return path


@pytest.mark.parametrize("side", [0.1, 0.5, 2.0])
@pytest.mark.parametrize("metres_per_unit", [1.0, 0.1])
def test_free_fall_in_world_units_is_half_g_t_squared(tmp_path, side, metres_per_unit):
    """No g key: gravity is 9.8 m/s² = 9.8 / metres_per_unit world units/s², whatever the object's size.
    The grid's scale differs twentyfold between the sizes (0.25/side box units per world unit), so a
    gravity left in box units would miss by that factor. Fall time: half the object's height."""
    r = validation.free_fall(side, metres_per_unit, tmp_path)
    assert r["fall"] == pytest.approx(r["half_g_t2"], rel=0.01)  # symplectic Euler is 1/250 = 0.4 % ahead here
    assert r["scale"] == pytest.approx(0.25 / side, rel=0.01)  # the lattice spans 0.8 side, the area 2.5 times that
    units = r["metrics"]["units"]
    assert units["units"] == "world" and units["why"] == "the default"
    assert units["metres_per_unit"] == metres_per_unit and units["metres_per_unit_source"] == "--metres-per-unit"
    assert units["gravity_world_units_per_s2"] == pytest.approx(9.8 / metres_per_unit)


def test_a_02_m_cube_falls_half_g_t_squared_through_dgs_simulate(tmp_path):
    """The issue's check: a 0.2 m cube at 1 m, g = [0, 0, −9.8] in a metric world, falls ½gt² (2 %)."""
    cube_ply(tmp_path / "cube.ply", 0.2, base_z=1.0)
    fall = {"g": [0, 0, -9.8], "metres_per_unit": 1, "material": "jelly", "E": 1e4, "nu": 0.3, "density": 500,
            "n_grid": 24, "substep_dt": 2.5e-4, "frame_dt": 0.02, "frame_num": 10}
    (tmp_path / "fall.json").write_text(json.dumps(fall))
    out = tmp_path / "out"
    assert main(["--quiet", "simulate", "--object", str(tmp_path / "cube.ply"), "--config", str(tmp_path / "fall.json"),
                 "--out", str(out), "--ply-every", "1", "--width", "16", "--height", "16"]) == 0
    z = np.array([float(read_ply(p).means.double()[:, 2].mean()) for p in sorted((out / "frames").glob("*.ply"))])
    t = 0.02 * np.arange(len(z))
    np.testing.assert_allclose(z[0] - z[1:], 0.5 * 9.8 * t[1:] ** 2, rtol=0.02)
    assert z[0] - z[-1] == pytest.approx(0.196, rel=0.01)  # 0.359 m before issue 20
    assert summary_of(out)["units"]["metres_per_unit_source"] == "the config's metres_per_unit"


def test_impulses_change_the_world_momentum_by_force_times_duration(tmp_path):
    """In world units (kg, world units/s) an object impulse F for n substeps adds F·nΔt, a particle impulse
    f·nΔt per particle inside its world box. rotation_degree turns up away from +z, so the grid is turned
    against the world and the world-axis-aligned box is a turned box in the grid; g = 0 (free flight)."""
    ply = cube_ply(tmp_path / "cube.ply", 0.2)
    dt, force, box_force = 1e-3, np.array([3.0, -1.5, 2.0]), np.array([0.2, 0.1, -0.3])
    box = {"point": [0.06, 0.0, 0.1], "size": [0.05, 0.2, 0.2]}  # x in [0.01, 0.11]: lattice layers 0.04, 0.08
    cfg = base_config(units="world", metres_per_unit=0.5, g=[0, 0, 0], rotation_degree=[35.0, 20.0],
                      rotation_axis=[0, 1], frame_num=4, substep_dt=dt, boundary_conditions=[
                          {"type": "bounding_box"},
                          {"type": "object_impulse", "force": force.tolist(), "num_dt": 7, "start_time": 2 * dt},
                          {"type": "particle_impulse", "force": box_force.tolist(), **box, "num_dt": 3}])
    parsed = parse_config(cfg)
    assert parsed.units == "world" and parsed.units_reason == "the config's units key"
    res = simulate_stage(parsed, out=tmp_path / "o", objects=[ply], render=RenderOptions(width=16, height=16))
    m = res.metrics
    R = torch.tensor(m["world_to_sim"]["R"])
    assert float((R - torch.eye(3)).abs().max()) > 0.1  # the grid is turned
    x = read_ply(ply).means.double().numpy()
    inside = int((np.abs(x - box["point"]) <= box["size"]).all(1).sum())
    assert 0 < inside < len(x)
    momentum = m["units"]["object_mass_kg"] * np.asarray(m["centre_of_mass_velocity_end"])
    expected = force * 7 * dt + box_force * 3 * dt * inside
    np.testing.assert_allclose(momentum, expected, rtol=1e-3, atol=1e-3 * np.linalg.norm(expected))
    # the mass in kg: density × the particles' volume (their occupied grid cells, PhysGaussian's estimate) in m³
    space = SimSpace(**{k: torch.tensor(v) if isinstance(v, list) else v for k, v in m["world_to_sim"].items()})
    cells = len(torch.unique(torch.floor(space.to_sim(torch.from_numpy(x).float()) * 16).long(), dim=0))
    cell_m = 0.5 / space.scale / 16
    assert m["units"]["object_mass_kg"] == pytest.approx(200 * cells * cell_m ** 3, rel=1e-5)


@pytest.mark.parametrize("patch, match", [
    ({"units": "metric"}, "units = 'metric'"),
    ({"rotation_degree": [10.0], "rotation_axis": [0], "metres_per_unit": 1.0}, "official-only keys rotation"),
    ({"metres_per_unit": 0}, "metres_per_unit = 0"),
])
def test_unit_keys_are_checked(patch, match):
    with pytest.raises(UserError, match=match):
        parse_config(base_config(**patch))


@pytest.mark.parametrize("theta_deg, mu", [(30.0, 0.3), (20.0, 0.5), (30.0, 0.0)])
def test_block_on_an_incline_sticks_or_slides_with_coulomb_friction(tmp_path, theta_deg, mu):
    """tan θ < μ: it stays put once settled; otherwise a = g(sin θ − μ cos θ) within 5 %."""
    case = validation.Incline(theta_deg, mu)
    r = validation.incline(case, tmp_path)
    if case.expected_acceleration() == 0:
        com = np.asarray(r["metrics"]["centre_of_mass"])[:, 0]
        settled = com[len(com) // 4:]
        assert settled.max() - settled.min() < 0.01 * r["frictionless_moved"]
        assert r["moved"] < 0.03 * r["frictionless_moved"]  # the slip while it settles onto the plane's nodes
    else:
        assert r["acceleration"] == pytest.approx(case.expected_acceleration(), rel=0.05)


def _check_drop(r: dict) -> None:
    """First contact within 3 % of PyBullet's, no tunnelling: the cube's lowest particle stays within a cell
    of the plane (the scene's nodes act through the B-spline stencil) and its centre above half its side."""
    mpm, bullet = r["mpm"], r["pybullet"]
    assert mpm["contact_time"] == pytest.approx(bullet["contact_time"], rel=0.03)
    assert bullet["contact_time"] == pytest.approx(r["analytic_contact_time"], rel=0.03)
    assert mpm["lowest_particle"] > -mpm["cell_m"]
    assert mpm["lowest_height"] > 0.3 * r["case"].side


def test_stiff_elastic_drop_touches_down_when_pybullet_does(tmp_path):
    """pybullet_data's cube, 0.1 m, dropped from 0.2 m onto a plane: our stiff jelly (surface Gaussians filled
    by our PhysGaussian filling, 32³ grid) against PyBullet's rigid body, through the bounce."""
    _check_drop(validation.elastic_drop(validation.Drop(n_grid=32, duration=0.3), tmp_path))


@pytest.mark.slow
def test_stiff_elastic_drop_comes_to_rest_where_pybullet_does(tmp_path):
    """The same drop on 48³ until the bounces die out (1.2 s, 80 s here): the centre of mass rests within 5 % of
    the cube's side of PyBullet's rest height. On 32³ it sinks 9 mm (a cell is 17 mm) and fails this."""
    r = validation.elastic_drop(validation.Drop(n_grid=48, duration=1.2), tmp_path)
    _check_drop(r)
    assert r["mpm"]["rest_height"] == pytest.approx(r["pybullet"]["rest_height"], abs=0.05 * r["case"].side)
