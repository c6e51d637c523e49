"""Physical validation of the MLS-MPM solver (issue 11): analytic truth, a NumPy reference, PyBullet."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
import torch

from decoupled_gaussian.errors import UserError
from decoupled_gaussian.simulate import boundary as bc
from decoupled_gaussian.simulate import reference
from decoupled_gaussian.simulate.checks import SimulationError, stable_dt
from decoupled_gaussian.simulate.materials import Material, lame
from decoupled_gaussian.simulate.solver import MPMSolver, Particles, SolverOptions, simulate

G = 9.8


def cube(lo, hi, spacing) -> torch.Tensor:  # [N, 3] particles on a lattice filling [lo, hi)
    axes = [torch.arange(a + 0.5 * spacing, b, spacing, dtype=torch.float32) for a, b in zip(lo, hi)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def particles(x: torch.Tensor, spacing: float, **kw) -> Particles:
    return Particles(x=x, vol=torch.full((x.shape[0],), spacing**3), **kw)


def random_rotations(n: int, gen: torch.Generator) -> torch.Tensor:
    q = torch.randn(n, 4, generator=gen, dtype=torch.float64)
    q = q / q.norm(dim=1, keepdim=True)
    w, x, y, z = q.unbind(1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], 1).reshape(n, 3, 3)


@pytest.mark.parametrize("model, surface", [("fixed_corotated", None), ("stvk", None), ("neo_hookean", None),
                                            ("fixed_corotated", "slip"), ("fixed_corotated", "sticky"),
                                            ("fixed_corotated", "separate")])
def test_warp_matches_numpy_reference(model, surface):
    """20 substeps of a deformed, spinning cube with gravity, walls (and a tilted collider): positions agree to 1e-5."""
    n, dx, dt = 16, 1 / 16, 2e-4
    gen = torch.Generator().manual_seed(0)
    x = cube((0.35, 0.35, 0.3), (0.65, 0.6, 0.6), dx / 2)
    F0 = torch.eye(3) + 0.03 * torch.randn(x.shape[0], 3, 3, generator=gen)
    v0 = (torch.cross(torch.tensor([0.0, 0.0, 3.0]).expand_as(x), x - 0.5, dim=1)
          + 0.2 * torch.randn(x.shape, generator=gen))
    v0[:, 2] -= 2.0 if surface else 0.0  # drive the cube into the collider
    mat = Material(model, E=5e4, nu=0.3, density=300.0)
    opt = SolverOptions(n_grid=n, dt=dt, gravity=(0.0, 0.0, -G))
    planes = [((0.5, 0.5, 0.27), (0.2, 0.1, 1.0), surface)] if surface else []
    bcs = [bc.BoundingBox(padding=3)] + [bc.PlaneCollider(point=p, normal=nrm, surface=srf) for p, nrm, srf in planes]
    s = MPMSolver(particles(x, dx / 2, v=v0, F=F0), [mat], bcs, opt)
    s.step(20)
    mu, lam = lame(mat.E, mat.nu)
    rx, rv = x.double().numpy(), v0.double().numpy()
    rC, rF = np.zeros((x.shape[0], 3, 3)), F0.double().numpy()
    vol = np.full(x.shape[0], (dx / 2) ** 3)
    for _ in range(20):
        rx, rv, rC, rF = reference.substep(rx, rv, rC, rF, vol, mat.density, mu, lam, n, dx, dt, (0, 0, -G),
                                           padding=3, model=model, planes=planes)
    assert np.abs(rx - rx.mean(0)).max() > 0.1  # the test exercises a real deformation, not a tiny cube
    np.testing.assert_allclose(s.in_input_order(s.x).double().numpy(), rx, atol=1e-5, rtol=0)
    np.testing.assert_allclose(s.in_input_order(s.F).double().numpy(), rF, atol=1e-4, rtol=0)
    if surface:  # the collider really acted: the cube was slowed compared with no collider
        free = x.double().numpy()[:, 2].mean() + dt * 20 * (v0[:, 2].double().mean().item() - 10.5 * G * dt)
        assert rx[:, 2].mean() > free + 1e-4


def test_elastic_stress_matches_reference_and_vanishes_under_rotation():
    gen = torch.Generator().manual_seed(1)
    n_p = 64
    R = random_rotations(n_p, gen).float()
    F = torch.eye(3) + 0.2 * torch.randn(n_p, 3, 3, generator=gen)
    x = torch.full((n_p, 3), 0.5)
    for model in ["fixed_corotated", "stvk", "neo_hookean"]:
        mat = Material(model, E=1e5, nu=0.35, density=100.0)
        mu, lam = lame(mat.E, mat.nu)
        opt = SolverOptions(n_grid=16, dt=1e-5)
        s = MPMSolver(particles(x, 0.01, F=F), [mat], [], opt)
        expected = reference.kirchhoff(model, F.double().numpy(), mu, lam)
        np.testing.assert_allclose(s.in_input_order(s.tau).double().numpy(), expected, rtol=2e-4, atol=2e-4 * mu)
        s_rot = MPMSolver(particles(x, 0.01, F=R), [mat], [], opt)
        # A pure rotation stores no elastic energy: every model's stress is zero (relative to μ).
        assert s_rot.tau.abs().max() < 1e-5 * mu, model


def test_free_fall_follows_half_g_t_squared():
    dx, dt, steps = 1 / 32, 2.5e-4, 400
    x = cube((0.4, 0.4, 0.6), (0.6, 0.6, 0.8), dx / 2)
    s = MPMSolver(particles(x, dx / 2), [Material("jelly", E=1e4, nu=0.3, density=200.0)],
                  [bc.BoundingBox()], SolverOptions(n_grid=32, dt=dt, gravity=(0.0, 0.0, -G)))
    z0, xy0 = float(s.x[:, 2].mean()), s.x[:, :2].mean(0)
    s.step(steps)
    t = steps * dt
    drop = z0 - float(s.x[:, 2].mean())
    assert abs(drop - 0.5 * G * t * t) < 0.01 * 0.5 * G * t * t
    assert (s.x[:, :2].mean(0) - xy0).abs().max() < 1e-5  # no sideways drift


def test_impulse_changes_momentum_by_the_impulse():
    dx, dt = 1 / 24, 2e-4
    x = cube((0.35, 0.4, 0.4), (0.6, 0.6, 0.6), dx / 2)
    force, box_force = (3.0, -1.5, 2.0), (0.02, 0.0, -0.01)
    obj_impulse = bc.ObjectImpulse(force=force, num_dt=7, start_time=2 * dt)
    box = bc.ParticleImpulse(force=box_force, point=(0.4, 0.5, 0.5), size=(0.05, 0.2, 0.2), num_dt=3, start_time=0.0)
    s = MPMSolver(particles(x, dx / 2), [Material("jelly", E=2e4, nu=0.3, density=400.0)], [obj_impulse, box],
                  SolverOptions(n_grid=24, dt=dt, gravity=(0.0, 0.0, 0.0)))
    in_box = ((s.x - torch.tensor([0.4, 0.5, 0.5])).abs() <= torch.tensor([0.05, 0.2, 0.2])).all(1)
    assert 0 < int(in_box.sum()) < x.shape[0]
    s.step(15)
    p = (s.mass[:, None].double() * s.v.double()).sum(0).numpy()
    expected = np.array(force) * 7 * dt + np.array(box_force) * 3 * dt * int(in_box.sum())
    np.testing.assert_allclose(p, expected, rtol=1e-4, atol=1e-4 * np.linalg.norm(expected))


def test_stiff_jelly_rests_on_dirichlet_scene_surface():
    n, dx, dt = 32, 1 / 32, 4e-4
    surface = 0.3
    floor = cube((0.1, 0.1, surface - dx / 4), (0.9, 0.9, surface + dx / 4), dx / 2)  # a sheet of scene Gaussians
    floor[:, 2] = surface
    x = cube((0.4, 0.4, surface + 0.05), (0.6, 0.6, surface + 0.25), dx / 2)
    mat = Material("jelly", E=2e5, nu=0.3, density=1000.0)
    # Damping lets the elastic bounce die out within the test's 0.8 s.
    opt = SolverOptions(n_grid=n, dt=dt, gravity=(0.0, 0.0, -G), rpic_damping=0.5, grid_v_damping_scale=0.999)
    s = MPMSolver(particles(x, dx / 2), [mat], [bc.BoundingBox(), bc.SceneDirichlet(points=floor)], opt)
    deepest = 1.0
    for _ in range(20):
        s.step(100)
        deepest = min(deepest, float(s.x[:, 2].min()))
    assert deepest > surface - dx
    assert float(s.x[:, 2].min()) < surface + 2 * dx  # it did come down onto the surface, not stop in the air
    assert float(s.v.norm(dim=1).max()) < 0.02  # and is at rest


def _sand_pile(friction_angle: float) -> tuple[float, float]:
    """Collapse a square sand column; return (slope angle of the pile in degrees, runout radius)."""
    n, dx, dt = 32, 1 / 32, 1e-3
    floor = 4 * dx
    x = cube((0.42, 0.42, floor), (0.58, 0.58, floor + 0.3), dx / 2)
    sand = Material("sand", E=1e5, nu=0.3, density=1000.0, friction_angle=friction_angle)
    s = MPMSolver(particles(x, dx / 2), [sand],
                  [bc.BoundingBox(), bc.PlaneCollider(point=(0, 0, floor), normal=(0, 0, 1), surface="sticky")],
                  SolverOptions(n_grid=n, dt=dt, gravity=(0.0, 0.0, -G)))
    s.step(800)  # 0.8 s
    assert float(s.v.norm(dim=1).max()) < 0.2
    r = (s.x[:, :2] - 0.5).norm(dim=1).double().numpy()
    h = s.x[:, 2].double().numpy() - floor
    # Pile surface: highest particle in radial bins; slope from a line fit over its flank.
    edges = np.arange(0.0, r.max() + dx, dx)
    idx = np.digitize(r, edges) - 1
    top = np.array([h[idx == i].max() if (idx == i).any() else 0.0 for i in range(len(edges) - 1)])
    centres = 0.5 * (edges[1:] + edges[:-1])
    flank = (top > 0.2 * top.max()) & (top < 0.8 * top.max()) & (centres > centres[np.argmax(top)])
    slope = -np.polyfit(centres[flank], top[flank], 1)[0]
    return math.degrees(math.atan(slope)), float(np.quantile(r, 0.98))


def test_drucker_prager_sand_column_collapse():
    low_angle, low_runout = _sand_pile(20.0)
    high_angle, high_runout = _sand_pile(40.0)
    assert low_angle < 20.0 + 5.0
    assert high_angle < 40.0 + 5.0
    assert low_runout > high_runout + 0.03125  # a lower friction angle spreads further (by more than a cell)


def _pybullet_drop(size: float, drop: float, dt: float, t_end: float) -> tuple[np.ndarray, np.ndarray]:
    pybullet = pytest.importorskip("pybullet")
    cid = pybullet.connect(pybullet.DIRECT)
    try:
        pybullet.setGravity(0, 0, -G, physicsClientId=cid)
        pybullet.setTimeStep(dt, physicsClientId=cid)
        plane = pybullet.createCollisionShape(pybullet.GEOM_PLANE, physicsClientId=cid)
        pybullet.createMultiBody(0, plane, physicsClientId=cid)
        box = pybullet.createCollisionShape(pybullet.GEOM_BOX, halfExtents=[size / 2] * 3, physicsClientId=cid)
        body = pybullet.createMultiBody(1.0, box, basePosition=[0, 0, drop + size / 2], physicsClientId=cid)
        pybullet.changeDynamics(body, -1, restitution=0.0, physicsClientId=cid)
        times, heights = [], []
        for k in range(int(round(t_end / dt))):
            pybullet.stepSimulation(physicsClientId=cid)
            times.append((k + 1) * dt)
            heights.append(pybullet.getBasePositionAndOrientation(body, physicsClientId=cid)[0][2])
    finally:
        pybullet.disconnect(cid)
    return np.array(times), np.array(heights)


def _rest(times: np.ndarray, heights: np.ndarray, tol: float) -> tuple[float, float]:
    """(time after which the height stays within tol of its final value, final height)."""
    final = heights[-1]
    moving = np.nonzero(np.abs(heights - final) > tol)[0]
    return float(times[moving[-1] + 1]) if len(moving) else float(times[0]), float(final)


def test_jelly_drop_matches_pybullet():
    n, dx, dt = 32, 1 / 32, 4e-4
    size, drop, plane = 0.125, 0.25, 0.2
    x = cube((0.5 - size / 2, 0.5 - size / 2, plane + drop), (0.5 + size / 2, 0.5 + size / 2, plane + drop + size),
             dx / 2)
    s = MPMSolver(particles(x, dx / 2), [Material("jelly", E=1e6, nu=0.3, density=1000.0)],
                  [bc.BoundingBox(), bc.PlaneCollider(point=(0, 0, plane), normal=(0, 0, 1), surface="sticky")],
                  SolverOptions(n_grid=n, dt=dt, gravity=(0.0, 0.0, -G), rpic_damping=0.3))
    times, heights = [], []
    for k in range(60):
        s.step(10)
        times.append(s.time)
        heights.append(float(s.x[:, 2].mean()) - plane)
    t_mpm, h_mpm = _rest(np.array(times), np.array(heights), tol=0.1 * dx)
    t_pb, h_pb = _rest(*_pybullet_drop(size, drop, 1 / 480, 0.6), tol=0.1 * dx)
    fall_time = math.sqrt(2 * drop / G)
    assert abs(h_mpm - h_pb) < 2 * dx
    assert abs(t_mpm - t_pb) < 0.1 * fall_time
    assert t_pb > 0.9 * fall_time  # PyBullet itself rests right at the analytic contact time


def test_two_jelly_cubes_rebound_without_interpenetrating():
    n, dx, dt = 32, 1 / 32, 2e-4
    a = cube((0.25, 0.42, 0.42), (0.41, 0.58, 0.58), dx / 2)
    b = cube((0.59, 0.42, 0.42), (0.75, 0.58, 0.58), dx / 2)
    x = torch.cat([a, b])
    obj = torch.cat([torch.zeros(len(a)), torch.ones(len(b))]).int()
    v = torch.zeros_like(x)
    v[: len(a), 0], v[len(a):, 0] = 1.5, -1.5
    s = MPMSolver(particles(x, dx / 2, object_id=obj, v=v), [Material("jelly", E=5e4, nu=0.3, density=200.0)],
                  [bc.BoundingBox()], SolverOptions(n_grid=n, dt=dt, gravity=(0.0, 0.0, 0.0)))
    worst_overlap = -1.0
    for _ in range(40):
        s.step(25)
        ia, ib = s.obj == 0, s.obj == 1
        # Cells (in x) that hold particles of both cubes, beyond one cell of contact.
        worst_overlap = max(worst_overlap, float(s.x[ia, 0].max() - s.x[ib, 0].min()))
    va, vb = float(s.v[s.obj == 0, 0].mean()), float(s.v[s.obj == 1, 0].mean())
    assert va < -0.2 and vb > 0.2  # they came apart again
    assert worst_overlap < dx


def test_unstable_time_step_is_refused_with_largest_stable_dt():
    """E = 2e6, ν = 0.3, ρ = 200 at n_grid 128: Δt = 1e-4 would blow up (peers segfault); we refuse."""
    mat = Material("jelly", E=2e6, nu=0.3, density=200.0)
    x = cube((0.3, 0.3, 0.3), (0.7, 0.7, 0.7), 0.05)
    opt = SolverOptions(n_grid=128, dt=1e-4)
    mu, lam = lame(2e6, 0.3)
    limit = 0.8 * (1 / 128) * math.sqrt(200.0 / (lam + 2 * mu))
    with pytest.raises(UserError, match="substep_dt") as e:
        MPMSolver(particles(x, 0.05), [mat], [bc.BoundingBox()], opt)
    assert f"{limit:.3g}" in str(e.value)
    assert limit < 7.8e-5  # below the naive Δx/√(E/ρ) estimate, as it must be for a P wave
    assert stable_dt(Material("jelly", E=2e5, nu=0.3, density=200.0), 1 / 128) >= 1e-4  # the benchmark case runs


def test_largest_accepted_time_step_stays_stable():
    """At the largest Δt the check lets through, a stiff jelly that hits the floor stays bounded."""
    mat = Material("jelly", E=2e6, nu=0.3, density=200.0)
    dx = 1 / 32
    x = cube((0.4, 0.4, 0.125), (0.6, 0.6, 0.325), dx / 2)
    F0 = torch.eye(3) + 0.02 * torch.randn(x.shape[0], 3, 3, generator=torch.Generator().manual_seed(3))
    dt = stable_dt(mat, dx)
    s = MPMSolver(particles(x, dx / 2, F=F0), [mat], [bc.BoundingBox()], SolverOptions(n_grid=32, dt=dt))
    s.step(int(0.07 / dt))  # lands on the wall (nodes below z = 3 cells) after ~0.05 s
    assert float(s.x[:, 2].min()) < 0.125 - 0.01  # it moved down onto the floor
    assert float(s.v.norm(dim=1).max()) < 3.0  # no blow-up (it only ever fell at ~1 m/s)


def test_run_stops_at_first_bad_substep_naming_it():
    """Forcing past the CFL check, the divergence is caught at the end of its frame (the one read-back), which
    names the frame and the same first bad substep as checking after every substep does; no later frame runs."""
    mat = Material("jelly", E=2e6, nu=0.3, density=200.0)
    dx = 1 / 16
    x = cube((0.35, 0.35, 0.35), (0.65, 0.65, 0.65), dx / 2)
    F0 = torch.eye(3) + 0.05 * torch.randn(x.shape[0], 3, 3, generator=torch.Generator().manual_seed(3))
    opt = SolverOptions(n_grid=16, dt=5 * stable_dt(mat, dx), cfl_safety=100.0)
    one_by_one = MPMSolver(particles(x, dx / 2, F=F0), [mat], [bc.BoundingBox()], opt)
    with pytest.raises(SimulationError, match=r"stopped at substep (\d+) ") as first:
        for _ in range(500):
            one_by_one.step(1)
    bad = int(re.search(r"substep (\d+)", str(first.value)).group(1))
    assert bad == one_by_one.substep < 500
    frames = []
    with pytest.raises(SimulationError) as caught:
        simulate(particles(x, dx / 2, F=F0), [mat], [bc.BoundingBox()], opt, 20 * opt.dt, 25,
                 on_frame=lambda f: frames.append(f.index))
    frame = (bad - 1) // 20 + 1
    assert f"stopped at substep {bad} " in str(caught.value) and f"in frame {frame}:" in str(caught.value)
    assert frames == list(range(frame))


def test_particles_outside_grid_margin_are_refused():
    x = torch.tensor([[0.5, 0.5, 0.5], [0.5, 0.5, 0.99]])
    with pytest.raises(UserError, match="particle 1 .* outside the grid margin"):
        MPMSolver(particles(x, 0.01), [Material()], [bc.BoundingBox()], SolverOptions(n_grid=32))
    x[1, 2] = float("nan")
    with pytest.raises(UserError, match="positions: non-finite"):
        MPMSolver(particles(x, 0.01), [Material()], [], SolverOptions(n_grid=32))
