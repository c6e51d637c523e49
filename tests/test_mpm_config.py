"""Simulation config parsing, Gaussian kinematics and plastic return mappings (issue 11)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from decoupled_gaussian.errors import UserError
from decoupled_gaussian.sh import eval_sh
from decoupled_gaussian.simulate import boundary as bc
from decoupled_gaussian.simulate.config import load_config, parse_config
from decoupled_gaussian.simulate.kinematics import deform_gaussians, polar_rotation
from decoupled_gaussian.simulate.materials import Material, lame
from decoupled_gaussian.simulate.solver import MPMSolver, Particles, SolverOptions, simulate

PHYSGAUSSIAN_STYLE = {
    "material": "jelly", "E": 2e6, "nu": 0.4, "density": 200, "g": [0.0, 0.0, -4.0],
    "n_grid": 50, "grid_lim": 2.0, "substep_dt": 1e-4, "frame_dt": 4e-2, "frame_num": 125,
    "grid_v_damping_scale": 0.9999, "rpic_damping": 0.0, "opacity_threshold": 0.02,
    "sim_area": [-1, 1, -1, 1, -1, 1],
    "boundary_conditions": [
        {"type": "bounding_box"},
        {"type": "cuboid", "point": [1, 1, 1], "size": [0.1, 0.1, 0.1], "velocity": [0, 0, 0],
         "start_time": 0, "end_time": 1e3},
        {"type": "particle_impulse", "force": [0, 0, 1], "point": [1, 1, 1], "size": [1, 1, 1], "num_dt": 10,
         "start_time": 0},
        {"type": "enforce_particle_translation", "point": [1, 1, 1], "size": [0.1, 0.1, 0.1],
         "velocity": [0, 0, 1], "start_time": 0, "end_time": 0.1},
        {"type": "enforce_particle_velocity_rotation", "point": [1, 1, 1], "normal": [0, 0, 1],
         "half_height_and_radius": [0.1, 0.2], "rotation_scale": 1.0, "translation_scale": 0.0,
         "start_time": 0, "end_time": 1},
        {"type": "surface_collider", "point": [1, 1, 0.3], "normal": [0, 0, 1], "surface": "sticky",
         "friction": 0.0, "start_time": 0, "end_time": 1e3},
        {"type": "release_particles_sequentially", "normal": [0, 0, 1], "start_position": 0.5,
         "end_position": 1.5, "num_layers": 10, "start_time": 0, "end_time": 1},
        {"type": "object_impulse", "force": [1, 0, 0], "num_dt": 5, "start_time": 0.1},
        {"type": "enforce_scene_translation", "velocity": [0.1, 0, 0], "start_time": 0, "end_time": 0.5},
        {"type": "tear_object", "point": [1, 1, 1], "normal": [1, 0, 0], "width": 0.02, "start_time": 0.2},
    ],
    "default_camera_index": 0, "init_azimuthm": 30, "init_elevation": 10, "init_radius": 3,
    "move_camera": True, "delta_a": 1, "delta_e": 0, "delta_r": 0,
}


def test_physgaussian_config_is_accepted(tmp_path):
    path = tmp_path / "sim.json"
    path.write_text(json.dumps(PHYSGAUSSIAN_STYLE))
    cfg = load_config(path)
    assert cfg.materials[0].model == "fixed_corotated" and cfg.materials[0].E == 2e6
    assert cfg.options.n_grid == 50 and cfg.options.grid_lim == 2.0 and cfg.options.gravity == (0.0, 0.0, -4.0)
    assert cfg.frame_num == 125 and cfg.camera.move_camera and cfg.camera.init_azimuthm == 30
    kinds = [type(b) for b in cfg.boundary_conditions]
    assert kinds == [bc.BoundingBox, bc.Cuboid, bc.ParticleImpulse, bc.EnforceParticleTranslation,
                     bc.EnforceParticleRotation, bc.PlaneCollider, bc.ReleaseParticlesSequentially,
                     bc.ObjectImpulse, bc.TearObject]
    assert cfg.scene_translation.velocity == (0.1, 0.0, 0.0)
    scene = cfg.grid_conditions_with_scene(torch.zeros(4, 3))[-1]
    assert isinstance(scene, bc.SceneDirichlet) and scene.end_time == 0.5


def test_per_object_materials_and_melting():
    d = {"material": "jelly", "E": 1e5, "nu": 0.3, "density": 500,
         "materials": [{}, {"material": "plasticine", "yield_stress": 2e3,
                            "melting": {"start_time": 0.5, "end_time": 1.0, "E_end": 1e4, "yield_stress_end": 10}}]}
    cfg = parse_config(d)
    a, b = cfg.materials
    assert a.model == "fixed_corotated" and b.model == "von_mises"
    assert b.E == 1e5 and b.density == 500 and b.melting.E_end == 1e4  # inherited, then overridden


@pytest.mark.parametrize("patch, key", [
    ({"E_modulus": 1}, "E_modulus"),
    ({"nu": 0.5}, "nu"),
    ({"nu": -0.1}, "nu"),
    ({"E": 0}, "E"),
    ({"density": "heavy"}, "density"),
    ({"material": "lava"}, "material"),
    ({"n_grid": 4}, "n_grid"),
    ({"frame_dt": 1.5e-4}, "frame_dt"),
    ({"g": [0, -9.8]}, "g"),
    ({"boundary_conditions": [{"type": "surface_collider", "point": [0, 0, 0]}]}, "normal"),
    ({"boundary_conditions": [{"type": "bounding_box", "colour": 1}]}, "colour"),
    ({"boundary_conditions": [{"type": "vortex"}]}, "type"),
    ({"boundary_conditions": [{"type": "particle_impulse", "force": [0, 0, 1], "point": [1, 1, 1],
                               "size": [1, 1, 1], "num_dt": 0}]}, "num_dt"),
    ({"materials": [{"nu": 0.7}]}, "materials[0].nu"),
    ({"boundary_conditions": [{"type": "tear_object", "point": [1, 1, 1], "normal": [1, 0, 0], "width": 0}]}, "width"),
    ({"boundary_conditions": [{"type": "release_particles_sequentially", "normal": [0, 0, 1], "start_position": 1,
                               "end_position": 1, "num_layers": 2, "start_time": 0, "end_time": 1}]}, "end_position"),
])
def test_bad_config_names_the_key(patch, key):
    with pytest.raises(UserError, match=key.replace("[", r"\[").replace("]", r"\]")):
        parse_config({**PHYSGAUSSIAN_STYLE, **patch})


def test_config_file_errors_name_the_file(tmp_path):
    with pytest.raises(UserError, match="not found"):
        load_config(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{nope")
    with pytest.raises(UserError, match="bad.json"):
        load_config(bad)


def test_kinematics_covariance_and_sh_follow_f():
    gen = torch.Generator().manual_seed(0)
    n = 32
    A = torch.randn(n, 3, 3, generator=gen, dtype=torch.float64)
    Q, _ = torch.linalg.qr(A)
    Q = Q * torch.det(Q)[:, None, None]  # proper rotations
    S = torch.eye(3, dtype=torch.float64) + 0.2 * torch.diag_embed(torch.rand(n, 3, generator=gen, dtype=torch.float64))
    F = (Q @ S).float()  # polar decomposition F = R S with R = Q
    L = torch.randn(n, 3, 3, generator=gen)
    cov0 = L @ L.transpose(1, 2) + 0.1 * torch.eye(3)
    sh0 = torch.randn(n, 16, 3, generator=gen)
    x = torch.rand(n, 3, generator=gen)
    means, cov, sh = deform_gaussians(x, F, cov0, sh0)
    torch.testing.assert_close(polar_rotation(F), Q.float(), atol=1e-5, rtol=0)
    torch.testing.assert_close(cov, F @ cov0 @ F.transpose(1, 2))
    assert torch.equal(means, x)
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=gen), dim=1)
    # The rotated SH seen from the rotated direction equals the original SH from the original direction.
    rd = (Q.float() @ d[:, :, None])[:, :, 0]
    torch.testing.assert_close(eval_sh(sh, rd), eval_sh(sh0, d), atol=1e-4, rtol=1e-4)


def _stress_after_projection(material: Material, F: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    x = torch.full((F.shape[0], 3), 0.5)
    s = MPMSolver(Particles(x=x, vol=torch.full((F.shape[0],), 1e-6), F=F), [material], [],
                  SolverOptions(n_grid=16, dt=1e-6))
    return s.in_input_order(s.tau).double(), s.in_input_order(s.F).double()


def test_von_mises_return_mapping_caps_deviatoric_stress_at_yield():
    gen = torch.Generator().manual_seed(2)
    F = torch.eye(3) + 0.3 * torch.randn(64, 3, 3, generator=gen)
    F = F * torch.sign(torch.det(F))[:, None, None]
    mat = Material("metal", E=1e6, nu=0.3, density=1000.0, yield_stress=5e3)
    tau, Fp = _stress_after_projection(mat, F)
    dev = tau - tau.diagonal(dim1=1, dim2=2).mean(1)[:, None, None] * torch.eye(3, dtype=torch.float64)
    np.testing.assert_allclose(dev.norm(dim=(1, 2)).numpy(), 5e3, rtol=1e-3)  # strained far beyond yield
    # Volume is untouched by von Mises plasticity.
    np.testing.assert_allclose(torch.det(Fp).numpy(), torch.det(F.double()).numpy(), rtol=1e-4)


def test_drucker_prager_return_mapping_lies_in_the_cone():
    gen = torch.Generator().manual_seed(3)
    F = torch.eye(3) + 0.2 * torch.randn(64, 3, 3, generator=gen)
    F = F * torch.sign(torch.det(F))[:, None, None]
    mat = Material("sand", E=1e5, nu=0.3, density=1000.0, friction_angle=30.0)
    _, Fp = _stress_after_projection(mat, F)
    sig = torch.linalg.svdvals(Fp)
    eps = torch.log(sig)
    tr = eps.sum(1)
    dev = (eps - tr[:, None] / 3).norm(dim=1)
    mu, lam = lame(mat.E, mat.nu)
    s = np.sin(np.radians(30.0))
    alpha = np.sqrt(2 / 3) * 2 * s / (3 - s)
    expanding = tr >= 0
    assert expanding.any() and (~expanding).any()
    assert torch.allclose(sig[expanding], torch.ones_like(sig[expanding]), atol=1e-4)  # stress-free when pulled apart
    yield_fn = dev + (3 * lam + 2 * mu) / (2 * mu) * tr * alpha
    assert (yield_fn[~expanding] < 1e-4).all()


def test_simulate_reports_frames_and_enforced_translation_moves_object():
    x = 0.45 + 0.1 * torch.rand(300, 3, generator=torch.Generator().manual_seed(4))
    p = Particles(x=x, vol=torch.full((300,), 1e-6 / 3))
    u = (0.5, 0.0, 0.0)
    bcs = [bc.EnforceParticleTranslation(point=(0.5, 0.5, 0.5), size=(1, 1, 1), velocity=u,
                                         start_time=0.0, end_time=1.0)]
    seen = []
    solver = simulate(p, [Material("jelly", E=1e4, nu=0.3, density=100.0)], bcs,
                      SolverOptions(n_grid=16, dt=1e-3, gravity=(0.0, 0.0, 0.0)), frame_dt=0.01, frame_num=4,
                      on_frame=lambda f: seen.append((f.index, round(f.time, 6), float(f.solver.x[:, 0].mean()))))
    assert [s[:2] for s in seen] == [(0, 0.0), (1, 0.01), (2, 0.02), (3, 0.03), (4, 0.04)]
    np.testing.assert_allclose(seen[-1][2] - seen[0][2], 0.5 * 0.04, rtol=1e-3)
    assert solver.substep == 40


def test_sim_space_aligns_gravity_and_fits_the_object_with_fall_space():
    from decoupled_gaussian.simulate.checks import check_inside_grid
    from decoupled_gaussian.simulate.setup import derive_sim_space

    gen = torch.Generator().manual_seed(5)
    up = torch.tensor([0.3, -0.5, 0.8])
    pts = torch.randn(500, 3, generator=gen) * torch.tensor([0.2, 0.1, 0.3]) + torch.tensor([2.0, -1.0, 0.5])
    space = derive_sim_space(pts, up, grid_lim=1.0, n_grid=32, padding=3)
    sim = space.to_sim(pts)
    check_inside_grid(sim, 32, 1 / 32, 3)  # raises if any point is outside the walls
    # Up maps to +z: heights along the world normal become sim z (up to the common scale).
    h_world = pts @ torch.nn.functional.normalize(up, dim=0)
    torch.testing.assert_close(sim[:, 2] - sim[:, 2].mean(), space.scale * (h_world - h_world.mean()),
                               atol=1e-5, rtol=0)
    # There is room below the object to fall into (at least one object height).
    assert float(sim[:, 2].min()) - 4 / 32 >= 0.99 * float(sim[:, 2].max() - sim[:, 2].min())
    torch.testing.assert_close(space.to_world(sim), pts, atol=1e-5, rtol=0)


def _block(lo, hi, h):
    axes = [torch.arange(a + h / 2, b, h) for a, b in zip(lo, hi)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def test_fracture_damage_removes_stress_beyond_the_threshold():
    F = torch.diag_embed(torch.tensor([[1.3, 1.0, 1.0], [1.05, 1.0, 1.0]]))
    mat = Material("jelly", E=1e5, nu=0.3, density=100.0, fracture_stretch=1.1, fracture_softening=0.1)
    tau, _ = _stress_after_projection(mat, F)
    assert tau[0].abs().max() == 0  # fully damaged: no stress
    intact, _ = _stress_after_projection(Material("jelly", E=1e5, nu=0.3, density=100.0), F[1:])
    torch.testing.assert_close(tau[1], intact[0])


def test_melting_lowers_the_yield_stress_over_time():
    n = 27
    F = torch.diag(torch.tensor([1.04, 1 / 1.04, 1.0])).expand(n, 3, 3).contiguous()
    dt = 1e-6
    mat = Material("plasticine", E=1e6, nu=0.3, density=1000.0, yield_stress=1e6,
                   melting=bc_melting(start_time=0.0, end_time=2 * dt, E_end=1e6, yield_stress_end=2e3))
    x = 0.5 + 0.01 * _block((0, 0, 0), (1, 1, 1), 1 / 3)
    s = MPMSolver(Particles(x=x, vol=torch.full((n,), 1e-7), F=F), [mat], [], SolverOptions(n_grid=16, dt=dt,
                                                                                            gravity=(0.0, 0.0, 0.0)))

    def dev_norm():
        tau = s.tau.double()
        mean_stress = tau.diagonal(dim1=1, dim2=2).mean(1)[:, None, None]
        return (tau - mean_stress * torch.eye(3, dtype=torch.float64)).norm(dim=(1, 2))

    assert float(dev_norm().min()) > 2e4  # elastic at t = 0 (yield 1e6 not reached)
    s.step(4)
    np.testing.assert_allclose(dev_norm().numpy(), 2e3, rtol=1e-2)  # molten: capped at the final yield stress


def bc_melting(**kw):
    from decoupled_gaussian.simulate.materials import Melting

    return Melting(**kw)


def _bar_with_pulled_ends(tear: bool) -> float:
    dx = 1 / 32
    x = _block((0.3, 0.45, 0.45), (0.7, 0.55, 0.55), dx / 2)
    bcs = [bc.EnforceParticleTranslation(point=(0.3, 0.5, 0.5), size=(0.03, 1, 1), velocity=(-0.5, 0, 0)),
           bc.EnforceParticleTranslation(point=(0.7, 0.5, 0.5), size=(0.03, 1, 1), velocity=(0.5, 0, 0))]
    if tear:
        bcs.append(bc.TearObject(point=(0.5, 0.5, 0.5), normal=(1, 0, 0), width=2 * dx))
    s = MPMSolver(Particles(x=x, vol=torch.full((x.shape[0],), (dx / 2) ** 3)),
                  [Material("jelly", E=1e4, nu=0.3, density=100.0)], bcs,
                  SolverOptions(n_grid=32, dt=5e-4, gravity=(0.0, 0.0, 0.0)))
    near_cut = (x[:, 0] > 0.5 + 1.5 * dx) & (x[:, 0] < 0.6)
    s.step(100)
    return float(s.in_input_order(s.v)[near_cut, 0].mean())


def test_tear_object_severs_the_material():
    # Torn, the right half is a free piece that moves with its pulled end; intact, the bar stretches.
    torn, intact = _bar_with_pulled_ends(True), _bar_with_pulled_ends(False)
    assert torn > 0.4
    assert intact < 0.3


def test_enforced_rotation_spins_particles_about_the_axis():
    x = _block((0.4, 0.4, 0.45), (0.6, 0.6, 0.55), 1 / 64)
    omega = 2.0
    spin = bc.EnforceParticleRotation(point=(0.5, 0.5, 0.5), normal=(0, 0, 1), half_height_and_radius=(0.1, 0.2),
                                      rotation_scale=omega)
    s = MPMSolver(Particles(x=x, vol=torch.full((x.shape[0],), (1 / 64) ** 3)),
                  [Material("jelly", E=1e4, nu=0.3, density=100.0)], [spin],
                  SolverOptions(n_grid=32, dt=5e-4, gravity=(0.0, 0.0, 0.0)))
    s.step(20)
    r = s.x - torch.tensor([0.5, 0.5, 0.5])
    expected = omega * torch.linalg.cross(torch.tensor([0.0, 0.0, 1.0]).expand_as(r), r)
    assert float((s.v - expected).norm(dim=1).max()) < 0.05 * omega * 0.14


def test_release_particles_sequentially_holds_then_drops_layers():
    x = _block((0.4, 0.4, 0.4), (0.6, 0.6, 0.6), 1 / 64)
    rel = bc.ReleaseParticlesSequentially(normal=(0, 0, -1), start_position=-0.6, end_position=-0.4, num_layers=2,
                                          start_time=0.0, end_time=0.1)
    s = MPMSolver(Particles(x=x, vol=torch.full((x.shape[0],), (1 / 64) ** 3)),
                  [Material("jelly", E=1e4, nu=0.3, density=100.0)], [rel],
                  SolverOptions(n_grid=32, dt=5e-4))
    top = x[:, 2] > 0.5  # first layer along -z: released at t = 0.05
    z0 = x[:, 2]
    s.step(80)  # t = 0.04: everything still held
    assert float((s.in_input_order(s.x)[:, 2] - z0).abs().max()) == 0
    s.step(40)  # t = 0.06: the top layer is free, the bottom one still held (the solver re-sorted at substep 100)
    z = s.in_input_order(s.x)[:, 2]
    assert float((z[top] - z0[top]).min()) < -1e-4
    assert float((z[~top] - z0[~top]).abs().max()) == 0


def test_deformed_cloud_round_trips_through_world_and_rotates_with_f():
    from decoupled_gaussian.gaussians import GaussianCloud
    from decoupled_gaussian.simulate.kinematics import deformed_cloud
    from decoupled_gaussian.simulate.setup import build_particles, derive_sim_space

    gen = torch.Generator().manual_seed(6)
    n = 50
    q = torch.randn(n, 4, generator=gen)
    cloud = GaussianCloud(torch.randn(n, 3, generator=gen), q, torch.randn(n, 3, generator=gen) * 0.1 - 3,
                          torch.randn(n, generator=gen), torch.randn(n, 9, 3, generator=gen))
    space = derive_sim_space(cloud.means, torch.tensor([0.0, 1.0, 0.2]), grid_lim=1.0, n_grid=32)
    sim = space.cloud_to_sim(cloud)
    torch.testing.assert_close(sim.means, space.to_sim(cloud.means), atol=1e-5, rtol=0)
    interior = sim.means[:10] * 0.99 + 0.005
    p = build_particles(sim.means, interior, 1 / 32)
    assert p.x.shape[0] == n + 10 and (p.vol > 0).all()  # Gaussians first, then interior
    torch.testing.assert_close(p.x[:n], sim.means)
    # A rigid rotation F = R about the origin: Gaussians rotate with it (covariance and SH).
    R = polar_rotation(torch.randn(1, 3, 3, generator=gen))[0]
    moved = deformed_cloud(sim, sim.means @ R.T, R.expand(n, 3, 3))
    expect = sim.transform(R)
    torch.testing.assert_close(moved.covariances, expect.covariances, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(moved.sh, expect.sh, atol=1e-4, rtol=1e-4)
    back = space.cloud_to_world(sim)
    torch.testing.assert_close(back.means, cloud.means, atol=1e-4, rtol=0)
    torch.testing.assert_close(back.covariances, cloud.covariances, atol=1e-6, rtol=1e-3)
    torch.testing.assert_close(back.sh, cloud.sh, atol=1e-4, rtol=1e-4)


def test_simulate_config_runs_a_parsed_config_with_scene_nodes():
    from decoupled_gaussian.simulate.config import simulate_config

    cfg = parse_config({"material": "jelly", "E": 1e4, "nu": 0.3, "density": 200, "n_grid": 16, "substep_dt": 1e-3,
                        "frame_dt": 0.01, "frame_num": 3, "g": [0, 0, -9.8],
                        "boundary_conditions": [{"type": "bounding_box"}]})
    x = _block((0.4, 0.4, 0.35), (0.6, 0.6, 0.5), 1 / 32)
    floor = _block((0.2, 0.2, 0.3), (0.8, 0.8, 0.32), 1 / 32)
    frames = []
    s = simulate_config(Particles(x=x, vol=torch.full((x.shape[0],), (1 / 32) ** 3)), cfg, scene_points=floor,
                        on_frame=lambda f: frames.append(f.index))
    assert frames == [0, 1, 2, 3] and int(s.scene_mask.sum()) > 0


def test_each_object_takes_its_own_material_block():
    from decoupled_gaussian.simulate.config import simulate_config

    cfg = parse_config({"E": 1e4, "nu": 0.3, "n_grid": 16, "substep_dt": 1e-3, "frame_dt": 1e-3, "frame_num": 1,
                        "g": [0, 0, 0], "materials": [{"density": 100}, {"density": 400}]})
    x = torch.cat([_block((0.3, 0.4, 0.4), (0.4, 0.5, 0.5), 1 / 32), _block((0.6, 0.4, 0.4), (0.7, 0.5, 0.5), 1 / 32)])
    obj = torch.cat([torch.zeros(27), torch.ones(27)]).int()
    vol = torch.full((54,), 1e-5)
    s = simulate_config(Particles(x=x, vol=vol, object_id=obj), cfg)
    mass = s.in_input_order(s.mass)
    assert torch.allclose(mass[:27], torch.tensor(1e-3)) and torch.allclose(mass[27:], torch.tensor(4e-3))
    with pytest.raises(UserError, match="object ids"):
        simulate_config(Particles(x=x, vol=vol), cfg)


def test_snow_clamps_stretches_and_hardens_under_compression():
    from decoupled_gaussian.simulate import reference

    F = torch.diag(torch.tensor([0.9, 1.0, 1.01]))[None]
    mat = Material("snow", E=1e5, nu=0.2, density=400.0, snow_compression=0.025, snow_stretch=0.0075,
                   snow_hardening=10.0)
    tau, Fp = _stress_after_projection(mat, F)
    np.testing.assert_allclose(torch.linalg.svdvals(Fp[0]).sort().values.numpy(), [0.975, 1.0, 1.0075], rtol=1e-5)
    Jp = 0.9 * 1.01 / (0.975 * 1.0075)  # the volume change the clamp made plastic
    h = np.exp(10.0 * (1 - Jp))
    mu, lam = lame(1e5, 0.2)
    expected = reference.kirchhoff("fixed_corotated", Fp.numpy(), mu * h, lam * h)
    np.testing.assert_allclose(tau.numpy(), expected, rtol=1e-3, atol=1e-3 * mu)


def test_viscoplastic_foam_relaxes_part_of_the_way_to_yield():
    F = torch.diag(torch.tensor([1.05, 1 / 1.05, 1.0]))[None]
    E, nu, y = 1e5, 0.3, 500.0
    mu, _ = lame(E, nu)

    def deviatoric_norm(mat: Material, dt: float) -> float:
        s = MPMSolver(Particles(x=torch.full((1, 3), 0.5), vol=torch.full((1,), 1e-6), F=F), [mat], [],
                      SolverOptions(n_grid=16, dt=dt))
        t = s.tau[0].double()
        return float((t - t.trace() / 3 * torch.eye(3, dtype=t.dtype)).norm())

    dt = 1e-4
    elastic = 2 * mu * np.log(1.05) * np.sqrt(2.0)  # 2μ |dev Hencky strain| of diag(ln 1.05, -ln 1.05, 0)
    np.testing.assert_allclose(deviatoric_norm(Material("metal", E=E, nu=nu, yield_stress=y), dt), y, rtol=1e-3)
    # η = 2μΔt makes the viscoplastic return go half way from the trial stress to the yield surface.
    foam = Material("foam", E=E, nu=nu, yield_stress=y, viscosity=2 * mu * dt)
    np.testing.assert_allclose(deviatoric_norm(foam, dt), 0.5 * (elastic + y), rtol=1e-3)


# ------------------------------------------------------------ issue 19, cause 5: what a run may ask for

@pytest.mark.parametrize("patch, fragments", [
    ({"frame_num": 1e12}, ["frame_num = 1000000000000", "4e+14 substeps", "1e+07"]),
    ({"substep_dt": 1e-300}, ["substep_dt = 1e-300", "5e+300 substeps", "1e+07"]),
    ({"frame_num": 200000, "frame_dt": 1e-4}, ["frame_num = 200000", "frames", "1e+05"]),
])
def test_runs_too_long_to_finish_are_refused_with_their_size(patch, fragments):
    """frame_num 1e12 or substep_dt 1e-300 would loop for ever: refused when the config is read (before dgs run
    trains), with the count it asked for."""
    with pytest.raises(UserError) as e:
        parse_config({**PHYSGAUSSIAN_STYLE, **patch})
    for fragment in fragments:
        assert fragment in str(e.value), str(e.value)


def test_a_grid_larger_than_the_memory_is_refused_with_the_estimate():
    """n_grid 10000 is 1e12 nodes: refused before anything is allocated, with the estimate and what is free."""
    from decoupled_gaussian.simulate.checks import available_memory

    x = 0.45 + 0.1 * torch.rand(50, 3, generator=torch.Generator().manual_seed(0))
    particles = Particles(x=x, vol=torch.full((50,), 1e-6))
    with pytest.raises(UserError) as e:
        MPMSolver(particles, [Material("jelly", E=1e4, nu=0.3, density=100.0)], [bc.BoundingBox()],
                  SolverOptions(n_grid=10000, dt=1e-5))
    free, where = available_memory("cpu")
    assert "n_grid = 10000" in str(e.value) and "28.1 TB" in str(e.value) and where in str(e.value), str(e.value)


def test_the_memory_estimate_is_what_the_solver_allocates(monkeypatch):
    """The estimate against the bytes of every grid and particle buffer of a solver with a scene; and a machine
    with less free memory than that is refused."""
    from decoupled_gaussian.simulate import checks

    x = _block((0.4, 0.4, 0.4), (0.6, 0.6, 0.6), 1 / 64)
    floor = _block((0.2, 0.2, 0.3), (0.8, 0.8, 0.32), 1 / 32)
    particles = Particles(x=x, vol=torch.full((x.shape[0],), (1 / 64) ** 3))
    material = [Material("jelly", E=1e4, nu=0.3, density=100.0)]
    options = SolverOptions(n_grid=48, dt=1e-4)
    s = MPMSolver(particles, material, [bc.BoundingBox(), bc.SceneDirichlet(floor)], options)
    allocated = sum(t.nbytes for t in vars(s).values() if isinstance(t, torch.Tensor))
    estimate = checks.simulation_bytes(48, x.shape[0], scene=True)
    assert allocated == pytest.approx(estimate, rel=0.02)
    monkeypatch.setattr(checks, "available_memory", lambda device: (estimate // 2, "MemAvailable in /proc/meminfo"))
    with pytest.raises(UserError, match=r"needs about 3\.62 MB .* 1\.81 MB free"):
        MPMSolver(particles, material, [bc.BoundingBox(), bc.SceneDirichlet(floor)], options)


def test_a_padding_that_leaves_no_room_names_its_limit():
    """Walls 40 cells in from each side of a 50-cell grid overlap: the message gives the largest padding that
    leaves the object room (it printed the backwards margin [0.8, 0.4] or a negative cell size)."""
    walls = [{"type": "bounding_box", "padding": 40}]
    with pytest.raises(UserError) as e:
        parse_config({**PHYSGAUSSIAN_STYLE, "boundary_conditions": walls})
    assert "boundary_conditions[0].padding = 40" in str(e.value) and "at most 23" in str(e.value), str(e.value)
    parse_config({**PHYSGAUSSIAN_STYLE, "boundary_conditions": [{"type": "bounding_box", "padding": 23}]})
    x = 0.45 + 0.1 * torch.rand(50, 3, generator=torch.Generator().manual_seed(0))
    with pytest.raises(UserError, match=r"padding = 7 .* at most 6 cells"):
        MPMSolver(Particles(x=x, vol=torch.full((50,), 1e-6)), [Material("jelly", E=1e4, nu=0.3, density=100.0)],
                  [bc.BoundingBox(padding=7)], SolverOptions(n_grid=16, dt=1e-4))


# ---------------------------------------------- issue 19, cause 9: conditions that could never act are named

def _cube_particles() -> Particles:  # a 0.1-wide cube of particles at the centre of the unit box
    x = _block((0.45, 0.45, 0.45), (0.55, 0.55, 0.55), 1 / 64)
    return Particles(x=x, vol=torch.full((x.shape[0],), (1 / 64) ** 3))


def _run_config(boundary_conditions, **kw) -> MPMSolver:
    from decoupled_gaussian.simulate.config import simulate_config

    cfg = parse_config({"material": "jelly", "E": 1e4, "nu": 0.3, "density": 200, "n_grid": 16, "substep_dt": 1e-3,
                        "frame_dt": 0.01, "frame_num": 3, "g": [0, 0, 0], "units": "simulation",
                        "boundary_conditions": boundary_conditions, **kw}, where="sim.json")
    return simulate_config(_cube_particles(), cfg)


IMPULSE = {"type": "particle_impulse", "force": [0, 0, 1e-3], "size": [0.1, 0.1, 0.1], "num_dt": 3}


@pytest.mark.parametrize("condition", [
    {**IMPULSE, "point": [5, 5, 5]},
    {"type": "cuboid", "point": [0.5, 0.5, -0.3], "size": [1, 1, 0.2], "velocity": [0, 0, 1]},
    {"type": "enforce_particle_translation", "point": [1.5, 0.5, 0.5], "size": [0.4, 1, 1], "velocity": [1, 0, 0]},
    {"type": "enforce_particle_velocity_rotation", "point": [0.5, -1, 0.5], "normal": [0, 0, 1],
     "half_height_and_radius": [0.5, 0.3], "rotation_scale": 1},
])
def test_a_condition_entirely_outside_the_grid_is_named_with_its_box(condition):
    with pytest.raises(UserError) as e:
        _run_config([condition])
    message = str(e.value)
    assert f"sim.json.boundary_conditions[0] ({condition['type']} at point {condition['point']}" in message, message
    assert "entirely outside the simulation grid" in message, message


def test_an_impulse_that_touches_no_particle_at_its_start_is_named():
    """In the grid but beside the cube at its start time (5 ms, mid-run): nothing would be kicked. Its box over the
    cube kicks it by f·num_dt·Δt per particle (impulse = momentum change)."""
    beside = {**IMPULSE, "point": [0.3, 0.5, 0.5], "start_time": 0.005}
    with pytest.raises(UserError) as e:
        _run_config([beside])
    message = str(e.value)
    assert "boundary_conditions[0] (particle_impulse at point [0.3, 0.5, 0.5], size [0.1, 0.1, 0.1])" in message
    assert "touches no particle at its start_time = 0.005 s" in message, message
    s = _run_config([{**beside, "point": [0.5, 0.5, 0.5]}])
    momentum = (s.mass[:, None] * s.v.double()).sum(0)
    expect = s.x.shape[0] * 1e-3 * 3 * 1e-3
    np.testing.assert_allclose(momentum.numpy(), [0, 0, expect], rtol=1e-4, atol=1e-6 * expect)


def test_a_condition_that_starts_after_the_run_is_named():
    with pytest.raises(UserError, match=r"boundary_conditions\[0\]\.start_time = 0\.05 .* ends at t = 0\.03 s"):
        _run_config([{**IMPULSE, "point": [0.5, 0.5, 0.5], "start_time": 0.05}])
