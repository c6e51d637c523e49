"""The MPM substep as a replayable graph (issue 23): nothing in it reads back from the device.

Warp records a CPU capture as well as a CUDA one, and a replay runs only what was recorded: a torch op or a host
read inside a substep would run once while capturing and never on replay, so a captured run that matches the
one launched substep by substep, bit for bit, has every substep's work (its time included) on the device. On CUDA
the same graphs are what ``MPMSolver`` replays by default (tests/test_render_cuda.py and scripts/gpu_check.sh
run it there).
"""
from __future__ import annotations

import pytest
import torch

from decoupled_gaussian.simulate import boundary as bc
from decoupled_gaussian.simulate.checks import SimulationError, stable_dt
from decoupled_gaussian.simulate.materials import Material
from decoupled_gaussian.simulate.solver import MPMSolver, Particles, SolverOptions


def _block(lo, hi, h):
    axes = [torch.arange(a + h / 2, b, h) for a, b in zip(lo, hi)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3).float()


def _solver(capture: bool) -> MPMSolver:
    """Every kind of time-windowed condition, a scene that moves for a while, and a re-sort every 5 substeps."""
    x = _block((0.4, 0.4, 0.4), (0.6, 0.6, 0.6), 1 / 48)
    scene = _block((0.2, 0.2, 0.3), (0.8, 0.8, 0.34), 1 / 24)
    bcs = [bc.BoundingBox(),
           bc.Cuboid(point=(0.5, 0.5, 0.7), size=(0.05, 0.05, 0.05), velocity=(0.0, 0.0, 0.1), end_time=1.0),
           bc.ParticleImpulse(force=(0, 0, 1e-4), point=(0.5, 0.5, 0.5), size=(0.1, 0.1, 0.1), num_dt=5,
                              start_time=0.002),
           bc.EnforceParticleTranslation(point=(0.45, 0.5, 0.5), size=(0.02, 1, 1), velocity=(0, 0, 0.2),
                                         end_time=0.005),
           bc.PlaneCollider(point=(0.5, 0.5, 0.38), normal=(0, 0, 1), surface="slip", friction=0.3),
           bc.ReleaseParticlesSequentially(normal=(0, 0, -1), start_position=-0.6, end_position=-0.4, num_layers=2,
                                           start_time=0.0, end_time=0.004),
           bc.ObjectImpulse(force=(1e-3, 0, 0), num_dt=3, start_time=0.003),
           bc.TearObject(point=(0.5, 0.5, 0.5), normal=(1, 0, 0), width=0.02, start_time=0.0025),
           bc.SceneDirichlet(points=scene, velocity=(0.05, 0.0, 0.0), start_time=0.001, end_time=0.003)]
    return MPMSolver(Particles(x=x, vol=torch.full((x.shape[0],), (1 / 48) ** 3)),
                     [Material("jelly", E=1e4, nu=0.3, density=100.0)], bcs,
                     SolverOptions(n_grid=24, dt=1.25e-4, sort_every=5, rpic_damping=0.1), capture=capture)


def test_captured_substeps_replay_the_launched_ones_bit_for_bit():
    launched, captured = _solver(False), _solver(True)
    for frame in range(6):  # 8 substeps a frame: runs of 5, 3, 2, ... between re-sorts and the impulse's check
        launched.step(8, frame=frame)
        captured.step(8, frame=frame)
        for name in ("x", "v", "C", "F", "tau", "q", "damage", "order"):
            assert torch.equal(getattr(launched, name), getattr(captured, name)), (frame, name)
    assert captured._graphs and not launched._graphs  # the captured solver did replay graphs
    assert int(captured.counter[0]) == captured.substep == 48  # the device clock kept pace with the host's
    assert float(launched.x[:, 0].max() - _solver(False).x[:, 0].max()) != 0  # and the run did move things


def test_a_captured_run_still_names_the_first_bad_substep():
    mat = Material("jelly", E=2e6, nu=0.3, density=200.0)
    dx = 1 / 16
    x = _block((0.35, 0.35, 0.35), (0.65, 0.65, 0.65), dx / 2)
    F0 = torch.eye(3) + 0.05 * torch.randn(x.shape[0], 3, 3, generator=torch.Generator().manual_seed(3))
    opt = SolverOptions(n_grid=16, dt=1.5 * stable_dt(mat, dx), cfl_safety=100.0)  # diverges at substep 12
    messages = []
    for capture in (False, True):
        s = MPMSolver(Particles(x=x, vol=torch.full((x.shape[0],), (dx / 2) ** 3), F=F0), [mat], [bc.BoundingBox()],
                      opt, capture=capture)
        with pytest.raises(SimulationError, match=r"stopped at substep 12 .* in frame 3:") as e:
            for frame in range(1, 100):
                s.step(5, frame=frame)
        messages.append(str(e.value))
    assert messages[0] == messages[1]
