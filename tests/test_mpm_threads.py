"""The MPM substep over the CPU's cores (issue 22): the same particle states whatever ``DGS_THREADS`` is.

P2G cuts the particles into ``P2G_PARTS`` blocks, each scattered into its own grid accumulator, and the grid
update sums the accumulators in block order; the grid update and G2P write only their own node's or particle's
outputs. The block count does not depend on the thread count, so one and two threads must agree bit for bit; the
one-launch path of before (one accumulator) sums in another order and agrees to float rounding.
"""
from __future__ import annotations

import pytest
import torch
import warp as wp

from decoupled_gaussian.runtime import kernel_threads_set
from decoupled_gaussian.simulate import boundary as bc
from decoupled_gaussian.simulate import checks
from decoupled_gaussian.simulate.materials import Material
from decoupled_gaussian.simulate.solver import P2G_PARTS, MPMSolver, Particles, SolverOptions, grid_part
from decoupled_gaussian.warp_interop import SPLIT_MIN, WarpLauncher, to_warp

STATE = ("x", "v", "C", "F")


def _block(lo, hi, h):
    axes = [torch.arange(a + h / 2, b, h) for a, b in zip(lo, hi)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3).float()


def _scene(threads: int, **kwargs) -> MPMSolver:
    """A deformed, moving jelly block pressed against a sand block beside it (8788 particles: P2G's blocks meet
    where the two touch), a particle impulse, walls and a re-sort every 5 substeps."""
    h = 1 / 64
    jelly, sand = _block((0.3, 0.3, 0.4), (0.5, 0.7, 0.6), h), _block((0.5, 0.3, 0.4), (0.7, 0.7, 0.6), h)
    x = torch.cat([jelly, sand])
    gen = torch.Generator().manual_seed(1)
    v = 0.05 * torch.randn(x.shape, generator=gen)
    v[: len(jelly), 0] += 0.2  # into the sand
    F = torch.eye(3) + 0.02 * torch.randn(x.shape[0], 3, 3, generator=gen)
    material = torch.cat([torch.zeros(len(jelly)), torch.ones(len(sand))]).int()
    materials = [Material("jelly", E=2e4, nu=0.3, density=200.0), Material("sand", E=2e4, nu=0.3, density=200.0)]
    bcs = [bc.BoundingBox(), bc.ParticleImpulse(force=(0, 0, 1e-3), point=(0.4, 0.5, 0.5), size=(0.1, 0.1, 0.1),
                                                num_dt=3, start_time=0.0)]
    with kernel_threads_set(threads):
        return MPMSolver(Particles(x=x, vol=torch.full((x.shape[0],), h**3), material=material, v=v, F=F), materials,
                         bcs, SolverOptions(n_grid=32, dt=1e-4, sort_every=5), **kwargs)


def test_one_and_two_threads_give_bit_identical_states_and_match_the_one_launch_path():
    """After 12 substeps the one-launch path differs by 6e-8 in x, 8e-7 in v, 5e-5 in C (|C| up to 3) and 8e-6 in F
    (a rounding difference grows over the substeps): bounds 6-20x those; a missing or doubled part is O(1)."""
    one, two, single = _scene(1), _scene(2), _scene(1, p2g_parts=1)
    assert (one.p2g_parts, two.p2g_parts, single.p2g_parts) == (P2G_PARTS, P2G_PARTS, 1)
    assert two._launch.threads == 2 and two._launch.parts(two.x.shape[0]) == 2  # the split does run on two
    start = {name: one.in_input_order(getattr(one, name)) for name in STATE}  # the re-sorts permute the slots
    for s in (one, two, single):
        s.step(12)
    for name in STATE:
        assert torch.equal(getattr(one, name), getattr(two, name)), name
    assert torch.equal(one.order, two.order)
    for name, tol in (("x", 1e-6), ("v", 1e-5), ("C", 1e-3), ("F", 5e-5)):
        a, b = one.in_input_order(getattr(one, name)), single.in_input_order(getattr(single, name))
        assert (a - b).abs().max() <= tol, (name, float((a - b).abs().max()))
        assert (a - start[name]).abs().max() > 50 * tol, name  # while the state itself moved much further


def test_a_cpu_capture_of_the_split_substep_replays_it_bit_for_bit():
    """A CPU capture records the launches from one thread (``_serial``); its replay sums as the threads do."""
    launched, captured = _scene(2), _scene(2, capture=True)
    for _ in range(2):
        launched.step(7)
        captured.step(7)
    assert captured._graphs
    for name in STATE:
        assert torch.equal(getattr(launched, name), getattr(captured, name)), name


@wp.kernel
def _record_piece(offset: int, n: int, parts: int, first: wp.array(dtype=int), part: wp.array(dtype=int)):
    p = wp.tid() + offset
    first[p] = offset
    part[p] = grid_part(p, n, parts)


@pytest.mark.parametrize("n", [SPLIT_MIN, SPLIT_MIN + 1, 10_007, 100_003])
@pytest.mark.parametrize("parts, threads", [(2, 2), (4, 2), (4, 4), (3, 3), (P2G_PARTS, 2)])
def test_each_split_piece_is_one_p2g_part(n, parts, threads):
    """P2G's parts are the pieces ``WarpLauncher.split`` runs on one thread each: every index of a piece has the
    piece's part, and part b starts at n·b // parts, so no two threads scatter into one accumulator."""
    with kernel_threads_set(threads):
        launch = WarpLauncher("cpu")
    first, part = torch.full((n,), -1, dtype=torch.int32), torch.full((n,), -1, dtype=torch.int32)
    runners = max(d for d in range(1, min(parts, threads) + 1) if parts % d == 0)
    launch.split(_record_piece, n, [n, parts, to_warp(first), to_warp(part)], parts // runners, runners)
    starts = torch.tensor([n * b // parts for b in range(parts)], dtype=torch.int32)
    assert torch.equal(first, starts[part.long()])
    assert torch.equal(torch.bincount(part.long(), minlength=parts),
                       torch.tensor([n * (b + 1) // parts - n * b // parts for b in range(parts)]))


def test_the_memory_estimate_counts_the_p2g_accumulators():
    s = _scene(1)
    allocated = sum(t.nbytes for t in vars(s).values() if isinstance(t, torch.Tensor))
    assert s.grid.shape[0] == P2G_PARTS >= 2
    assert allocated == pytest.approx(checks.simulation_bytes(32, s.x.shape[0], False, P2G_PARTS), rel=0.02)
    assert allocated != pytest.approx(checks.simulation_bytes(32, s.x.shape[0], False), rel=0.02)
