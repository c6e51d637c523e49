"""MLS-MPM solver in NVIDIA Warp, CPU and CUDA from the same code (paper §3.2, §4.3; Hu et al. 2018).

One substep reads in the order of the algorithm:

1. particle conditions (impulses, enforced velocities, tears) on particle velocities;
2. P2G: mass, APIC momentum and the stress term −Δt·V·(4/Δx²)·τ scattered with
   quadratic B-splines (MLS-MPM, Hu et al. 2018 eq. 16–17);
3. grid update on the touched blocks only: v = mv/m + Δt g, damping, scene
   Dirichlet nodes, colliders, cuboids and the bounding box; the momentum
   grid is zeroed as it is read, so it is clear for the next P2G, and on the
   CPU so is each block's flag (on CUDA ``clear_flags`` clears them after);
4. G2P: v, APIC C, x += Δt v, F ← (I + Δt C) F, then in the same pass the
   return mapping and the Kirchhoff stress of the next substep.

Speed: the stress is computed in G2P where F is already in registers (no
separate stress pass), the fixed-corotated rotation is a polar decomposition
warm-started from the last substep (no SVD), only the 4³-node blocks that a
particle touched are updated and cleared, not the whole n_grid³ grid, and the
particles are kept sorted by grid block so the transfers walk memory in order
(``in_input_order`` maps results back to the caller's order).

On the CPU, where Warp runs a launch on one thread, each kernel of the substep is split over ``DGS_THREADS``
threads (``WarpLauncher.split``): the grid update by blocks and G2P by particles, each writing only its own
nodes' or particles' state; P2G scatters the particles' :data:`P2G_PARTS` fixed blocks into as many grid
accumulators, which the grid update sums in block order. Every thread count thus computes the same sums in the same
order: bit-identical states (tests/test_mpm_threads.py). On CUDA each kernel is one launch, as before.

Nothing in a substep reads back from the device: its time is a device clock's
(:func:`begin_substep`), the grid update is launched over every block and
returns at the untouched ones' flags, and the error code is read once per
:meth:`MPMSolver.step` (a frame). On CUDA a run of substeps between two host
events is captured once as a graph and replayed.
"""

from __future__ import annotations

import math
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Callable, Iterator

import torch
import warp as wp

from decoupled_gaussian.errors import UserError
from decoupled_gaussian.simulate import boundary as bcm
from decoupled_gaussian.simulate.checks import (
    CFL_SAFETY,
    SimulationError,
    check_finite,
    check_inside_grid,
    check_memory,
    check_padding,
    check_run_length,
    check_time_step,
)
from decoupled_gaussian.simulate.kinematics import polar_rotation
from decoupled_gaussian.simulate.materials import Material, MaterialParams, update_material
from decoupled_gaussian.warp_interop import SPLIT_MIN, WarpLauncher, to_warp

BLOCK = wp.constant(4)
"""Edge of a grid block in nodes; blocks are the unit of sparse update and clearing."""

P2G_PARTS = 2
"""Grid accumulators of a CPU P2G (``MPMSolver.p2g_parts``): the particles are cut into this many blocks, each
scattered into its own copy of the grid by one thread, and the copies summed in block order by the grid update.
Warp's CPU ``atomic_add`` is a plain read-add-write, so two threads must never share an accumulator; and the count is
fixed, not the thread count, so every ``DGS_THREADS`` sums the same numbers in the same order (bit-identical runs).
Each one beyond the first is a copy of the momentum grid (16 bytes a node: 34 MB at n_grid 128): two use both cores
of the machine this project runs on; more cores run G2P and the grid update on all of them, P2G on two."""


def default_p2g_parts(device: str, n_particles: int) -> int:
    """The P2G grid accumulators a solver of ``n_particles`` on ``device`` uses: :data:`P2G_PARTS` on the CPU
    from :data:`SPLIT_MIN` particles, else 1 (one launch, CUDA's atomics); the stage's memory check counts them."""
    return P2G_PARTS if torch.device(device).type == "cpu" and n_particles >= SPLIT_MIN else 1


PIECES_PER_THREAD = 2
"""Pieces per thread of the split per-particle launches. Interleaved pieces share out uneven work (sand's return
mapping costs more than jelly's, and the block-sorted particles keep each material together), but every piece is a
launch: on this 2-core machine, busy with two other runs, a 20k-particle substep on two threads took 14.5 ms with one
piece a thread, 15.0 with two, 15.7 with four and 17.1 with eight (docs/decisions.md, issue 22)."""

GRID_PIECES_PER_THREAD = 4
"""Pieces per thread of the split grid update: the touched blocks lie together wherever the object is in the grid
(one half of the block range may hold all of them), so the blocks are dealt out in finer interleaved pieces."""

ERR_OUTSIDE = wp.constant(1)
ERR_CFL = wp.constant(2)
ERR_NONFINITE = wp.constant(3)
_ERR_TEXT = {
    1: "a particle left the grid (its B-spline stencil is out of range)",
    2: "|v|·Δt exceeded Δx (a particle moved more than one cell in one substep)",
    3: "a non-finite position or velocity appeared",
}


@dataclass(frozen=True)
class SolverOptions:
    """Grid and time stepping; the PhysGaussian config keys of the same names map onto these."""

    n_grid: int = 64
    """Grid nodes per axis."""
    grid_lim: float = 1.0
    """Edge length of the cubic domain [0, grid_lim]³ in simulation units."""
    dt: float = 1e-4
    """Substep Δt [s] (config key substep_dt)."""
    gravity: tuple[float, float, float] = (0.0, 0.0, -9.8)
    """Gravity vector in simulation space [box units/s²]; a config's g (world units/s²) is converted by
    :mod:`decoupled_gaussian.simulate.units`."""
    grid_v_damping_scale: float = 1.1
    """Node velocities are multiplied by this each substep when it is < 1 (PhysGaussian semantics)."""
    rpic_damping: float = 0.0
    """RPIC: fraction of the non-rotational part of C removed each substep (0 = pure APIC)."""
    cfl_safety: float = CFL_SAFETY
    """Fraction of the elastic CFL bound Δt may use."""
    sort_every: int = 100
    """Reorder particles by grid block every this many substeps (memory locality; 0 = only at start)."""

    @property
    def dx(self) -> float:
        return self.grid_lim / self.n_grid


@dataclass
class Particles:
    """Particles in simulation space: the object's Gaussians plus its interior points."""

    x: torch.Tensor  # [N, 3]
    vol: torch.Tensor  # [N] particle volumes
    material: torch.Tensor | None = None  # [N] int index into the material list (default 0)
    object_id: torch.Tensor | None = None  # [N] int object index (default 0)
    v: torch.Tensor | None = None  # [N, 3] initial velocity (default 0)
    F: torch.Tensor | None = None  # [N, 3, 3] initial deformation gradient (default I)


def estimate_particle_volumes(x: torch.Tensor, dx: float) -> torch.Tensor:  # [N]
    """Split each occupied cell's volume Δx³ among its particles (PhysGaussian's estimate)."""
    cell = torch.floor(x / dx).to(torch.int64)
    _, inverse, counts = torch.unique(cell, dim=0, return_inverse=True, return_counts=True)
    return (dx**3 / counts[inverse].to(x.dtype)).to(torch.float32)


@wp.func
def bspline_weights(fx: wp.vec3) -> wp.mat33:
    """Quadratic B-spline weights, row i = node offset i, column = axis."""
    w0 = 0.5 * wp.cw_mul(wp.vec3(1.5) - fx, wp.vec3(1.5) - fx)
    w1 = wp.vec3(0.75) - wp.cw_mul(fx - wp.vec3(1.0), fx - wp.vec3(1.0))
    w2 = 0.5 * wp.cw_mul(fx - wp.vec3(0.5), fx - wp.vec3(0.5))
    return wp.mat33(w0[0], w0[1], w0[2], w1[0], w1[1], w1[2], w2[0], w2[1], w2[2])


@wp.func
def stencil_base(xp: wp.vec3, n: int) -> wp.vec3i:
    """Lowest stencil node, or (-1, ·, ·) when the 3×3×3 stencil leaves the grid."""
    b = wp.vec3i(int(wp.floor(xp[0] - 0.5)), int(wp.floor(xp[1] - 0.5)), int(wp.floor(xp[2] - 0.5)))
    if b[0] < 0 or b[1] < 0 or b[2] < 0 or b[0] > n - 3 or b[1] > n - 3 or b[2] > n - 3:
        return wp.vec3i(-1, 0, 0)
    return b


@wp.func
def grid_part(p: int, n_p: int, parts: int) -> int:
    """The P2G part (grid accumulator) of particle ``p``: part ``b`` holds particles ``[n_p·b // parts,
    n_p·(b + 1) // parts)``, the pieces :meth:`WarpLauncher.split` cuts ``n_p`` into when it cuts ``parts`` pieces,
    so no two threads ever scatter into one accumulator. In int64: ``(p + 1)·parts`` would overflow int32 at
    hundreds of millions of particles."""
    return int((wp.int64(p + 1) * wp.int64(parts) - wp.int64(1)) // wp.int64(n_p))


@wp.kernel
def p2g(
    offset: int,
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    C: wp.array(dtype=wp.mat33),
    tau: wp.array(dtype=wp.mat33),
    mass: wp.array(dtype=float),
    vol: wp.array(dtype=float),
    inv_dx: float,
    dt: float,
    n: int,
    parts: int,
    grid: wp.array4d(dtype=wp.vec4),
    flags: wp.array3d(dtype=wp.int32),
    err: wp.array(dtype=wp.int32),
):
    """Scatter into ``grid[part]``, the particle's accumulator (``grid_part``); the grid update sums them."""
    p = wp.tid() + offset
    part = grid_part(p, x.shape[0], parts)
    xp = x[p] * inv_dx
    base = stencil_base(xp, n)
    if base[0] < 0:
        wp.atomic_max(err, 0, ERR_OUTSIDE)
        return
    fx = xp - wp.vec3(float(base[0]), float(base[1]), float(base[2]))
    w = bspline_weights(fx)
    m = mass[p]
    dx = 1.0 / inv_dx
    # MLS-MPM eq. 16–17: the stress enters as an affine momentum term, node momentum weight·(mv + A·dpos) with
    # dpos = ((i, j, k) − fx)·dx. Expanded as mv − dx·A·fx plus i, j, k times A's columns (times dx), it is built
    # up by vector adds along the stencil instead of a matrix-vector product at each of its 27 nodes.
    affine_dx = dx * ((-dt * vol[p] * 4.0 * inv_dx * inv_dx) * tau[p] + m * C[p])
    at = wp.transpose(affine_dx)  # rows: A's columns, times dx
    m_base = m * v[p] - affine_dx * fx
    for i in range(3):
        m_i = m_base + float(i) * at[0]
        for j in range(3):
            m_ij = m_i + float(j) * at[1]
            w_ij = w[i, 0] * w[j, 1]
            for k in range(3):
                weight = w_ij * w[k, 2]
                mom = weight * (m_ij + float(k) * at[2])
                wp.atomic_add(grid, part, base[0] + i, base[1] + j, base[2] + k,
                              wp.vec4(mom[0], mom[1], mom[2], weight * m))
    for a in range(2):
        for b in range(2):
            for c in range(2):
                flags[(base[0] + 2 * a) // BLOCK, (base[1] + 2 * b) // BLOCK, (base[2] + 2 * c) // BLOCK] = 1


@wp.struct
class GridParams:
    """Everything the grid update needs besides the arrays of conditions; constant over a run (the time is the
    device clock's, :func:`begin_substep`), so a captured graph of substeps replays with it."""

    n: int
    blocks_per_axis: int
    lanes: int  # threads per 4³ block: 64 on CUDA (one a node), 1 on the CPU (one walks the block)
    dx: float
    dt: float
    gravity: wp.vec3
    damping: float
    padding: int
    bbox: int  # 0 off, 1 slip, 2 sticky
    scene: int  # 1 when a scene Dirichlet mask is given
    scene_velocity: wp.vec3  # while the scene moves (times[2] = 1)


@wp.kernel
def begin_substep(counter: wp.array(dtype=wp.int32), dt: wp.float64, scene_t0: wp.float64, scene_t1: wp.float64,
                  times: wp.array(dtype=float)):
    """The device clock: ``times`` = (t, t + Δt, 1 while the scene moves) of substep ``counter[0]``, in float64
    as the host computed them (``substep · Δt``), so a replayed graph reads the time of its substep."""
    t = wp.float64(counter[0]) * dt
    times[0] = wp.float32(t)
    times[1] = wp.float32(t + dt)
    moving = float(0.0)
    if scene_t0 <= t and t < scene_t1:
        moving = 1.0
    times[2] = moving


@wp.kernel
def end_substep(counter: wp.array(dtype=wp.int32), status: wp.array(dtype=wp.int32)):
    """Count the substep; the first one after which the error code (``status[0]``) is set goes to ``status[1]``,
    read once a frame (:meth:`MPMSolver.step`)."""
    if status[0] != 0 and status[1] < 0:
        status[1] = counter[0]
    counter[0] = counter[0] + 1


@wp.func
def update_node(i: int, j: int, k: int, prm: GridParams, times: wp.array(dtype=float),
                grid: wp.array4d(dtype=wp.vec4), scene_mask: wp.array3d(dtype=wp.uint8),
                conds: wp.array(dtype=bcm.GridCondition), grid_v: wp.array3d(dtype=wp.vec3)):
    if i >= prm.n or j >= prm.n or k >= prm.n:
        return
    # the reduction of P2G's accumulators, in part order (the same sum whichever thread scattered which part),
    # each zeroed as it is read: clear for the next P2G
    g = grid[0, i, j, k]
    grid[0, i, j, k] = wp.vec4(0.0)
    for part in range(1, grid.shape[0]):
        g += grid[part, i, j, k]
        grid[part, i, j, k] = wp.vec4(0.0)
    m = g[3]
    if m <= 0.0:
        grid_v[i, j, k] = wp.vec3(0.0)
        return
    t = times[0]
    v = wp.vec3(g[0], g[1], g[2]) / m + prm.dt * prm.gravity
    v = v * prm.damping
    if prm.scene == 1:
        if scene_mask[i, j, k] != wp.uint8(0):
            if times[2] > 0.5:
                v = prm.scene_velocity
            else:
                v = wp.vec3(0.0)
    xn = wp.vec3(float(i), float(j), float(k)) * prm.dx
    for c in range(conds.shape[0]):
        if t >= conds[c].t0 and t < conds[c].t1:
            v = bcm.apply_grid_condition(conds[c], xn, v)
    if prm.bbox > 0:
        lo = prm.padding
        hi = prm.n - prm.padding
        idx = wp.vec3i(i, j, k)
        for a in range(3):
            if (idx[a] < lo and v[a] < 0.0) or (idx[a] >= hi and v[a] > 0.0):
                if prm.bbox == 2:
                    v = wp.vec3(0.0)
                else:
                    v[a] = 0.0
    grid_v[i, j, k] = v


@wp.kernel
def grid_update(
    offset: int,
    prm: GridParams,
    flags: wp.array3d(dtype=wp.int32),
    times: wp.array(dtype=float),
    grid: wp.array4d(dtype=wp.vec4),
    scene_mask: wp.array3d(dtype=wp.uint8),
    conds: wp.array(dtype=bcm.GridCondition),
    grid_v: wp.array3d(dtype=wp.vec3),
):
    """Node velocities of the blocks P2G touched into grid_v, from the sum of P2G's accumulators, which are zeroed
    on the way (they are clear for the next P2G). Launched over every block (× ``prm.lanes``), untouched ones return
    at their flag: a fixed launch size, where a list of the touched blocks would need their count on the host."""
    tid = wp.tid() + offset
    blk = tid // prm.lanes
    nb = prm.blocks_per_axis
    bi, bj, bk = blk // (nb * nb), (blk // nb) % nb, blk % nb
    if flags[bi, bj, bk] == 0:
        return
    for loc in range(tid % prm.lanes, BLOCK * BLOCK * BLOCK, prm.lanes):
        update_node(bi * BLOCK + loc // (BLOCK * BLOCK), bj * BLOCK + (loc // BLOCK) % BLOCK, bk * BLOCK + loc % BLOCK,
                    prm, times, grid, scene_mask, conds, grid_v)
    if prm.lanes == 1:  # the block's one thread (the CPU) clears its flag; CUDA's 64 lanes leave it to clear_flags
        flags[bi, bj, bk] = 0


@wp.kernel
def clear_flags(offset: int, nb: int, flags: wp.array3d(dtype=wp.int32)):
    b = wp.tid() + offset
    flags[b // (nb * nb), (b // nb) % nb, b % nb] = 0


@wp.struct
class G2PParams:
    inv_dx: float
    dt: float
    n: int
    rpic: float


@wp.kernel
def g2p(
    offset: int,
    prm: G2PParams,
    times: wp.array(dtype=float),
    grid_v: wp.array3d(dtype=wp.vec3),
    materials: wp.array(dtype=MaterialParams),
    mat: wp.array(dtype=wp.int32),
    hold_until: wp.array(dtype=float),
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    C: wp.array(dtype=wp.mat33),
    F: wp.array(dtype=wp.mat33),
    tau: wp.array(dtype=wp.mat33),
    q: wp.array(dtype=wp.quat),
    plastic: wp.array(dtype=float),
    damage: wp.array(dtype=float),
    err: wp.array(dtype=wp.int32),
):
    p = wp.tid() + offset
    xp = x[p] * prm.inv_dx
    base = stencil_base(xp, prm.n)
    if base[0] < 0:
        return
    fx = xp - wp.vec3(float(base[0]), float(base[1]), float(base[2]))
    w = bspline_weights(fx)
    dx = 1.0 / prm.inv_dx
    # APIC: C = 4/Δx² Σ w·gv·dposᵀ with dpos = ((i, j, k) − fx)·Δx, i.e. 4/Δx (M − v fxᵀ) where M's columns are
    # Σ w·gv·i, Σ w·gv·j, Σ w·gv·k: sums along the stencil's rows instead of an outer product at each node.
    new_v = wp.vec3(0.0)
    m_i = wp.vec3(0.0)
    m_j = wp.vec3(0.0)
    m_k = wp.vec3(0.0)
    for i in range(3):
        for j in range(3):
            w_ij = w[i, 0] * w[j, 1]
            t0 = w[0, 2] * grid_v[base[0] + i, base[1] + j, base[2]]
            t1 = w[1, 2] * grid_v[base[0] + i, base[1] + j, base[2] + 1]
            t2 = w[2, 2] * grid_v[base[0] + i, base[1] + j, base[2] + 2]
            row = w_ij * (t0 + t1 + t2)
            new_v += row
            m_i += float(i) * row
            m_j += float(j) * row
            m_k += w_ij * (t1 + 2.0 * t2)
    moments = wp.mat33(m_i[0], m_j[0], m_k[0], m_i[1], m_j[1], m_k[1], m_i[2], m_j[2], m_k[2])
    new_C = (4.0 * prm.inv_dx) * (moments - wp.outer(new_v, fx))
    if prm.rpic > 0.0:
        skew = 0.5 * (new_C - wp.transpose(new_C))
        new_C = (1.0 - prm.rpic) * new_C + prm.rpic * skew
    if times[0] < hold_until[p]:
        new_v = wp.vec3(0.0)
        new_C = wp.mat33(0.0)
    x_new = x[p] + prm.dt * new_v
    if wp.length(new_v) * prm.dt > dx:
        wp.atomic_max(err, 0, ERR_CFL)
    if not (wp.isfinite(x_new) and wp.isfinite(new_v)):
        wp.atomic_max(err, 0, ERR_NONFINITE)
    F_trial = (wp.identity(n=3, dtype=float) + prm.dt * new_C) * F[p]
    u = update_material(materials[mat[p]], F_trial, q[p], plastic[p], damage[p], times[1], prm.dt)
    x[p] = x_new
    v[p] = new_v
    C[p] = new_C
    F[p] = u.F
    tau[p] = u.tau
    q[p] = u.q
    plastic[p] = u.plastic
    damage[p] = u.damage


@wp.kernel
def init_stress(
    offset: int,
    materials: wp.array(dtype=MaterialParams),
    mat: wp.array(dtype=wp.int32),
    dt: float,
    R0: wp.array(dtype=wp.mat33),
    F: wp.array(dtype=wp.mat33),
    tau: wp.array(dtype=wp.mat33),
    q: wp.array(dtype=wp.quat),
    plastic: wp.array(dtype=float),
    damage: wp.array(dtype=float),
):
    """Stress of the initial state; the polar rotation is warm-started from an exact (SVD) one."""
    p = wp.tid() + offset
    u = update_material(materials[mat[p]], F[p], wp.quat_from_matrix(R0[p]), plastic[p], damage[p], 0.0, dt)
    F[p] = u.F
    tau[p] = u.tau
    q[p] = u.q
    plastic[p] = u.plastic
    damage[p] = u.damage


@wp.kernel
def mark_scene_nodes(points: wp.array(dtype=wp.vec3), inv_dx: float, n: int, mask: wp.array3d(dtype=wp.uint8)):
    """A node is a scene node when a scene Gaussian centre is nearest to it (§4.3 Dirichlet condition)."""
    p = wp.tid()
    c = points[p] * inv_dx
    i = int(wp.round(c[0]))
    j = int(wp.round(c[1]))
    k = int(wp.round(c[2]))
    if i >= 0 and j >= 0 and k >= 0 and i < n and j < n and k < n:
        mask[i, j, k] = wp.uint8(1)


class MPMSolver:
    """Owns the particle and grid buffers of one simulation and advances them by substeps.

    Particle state is kept in torch tensors (``x``, ``v``, ``C``, ``F``, ``tau``,
    ``q`` …) that the Warp kernels see as zero-copy views, so callers read the
    state directly (Gaussian kinematics, output) without copies.
    """

    def __init__(self, particles: Particles, materials: list[Material], boundary_conditions: list,
                 options: SolverOptions, device: str = "cpu", capture: bool | None = None,
                 p2g_parts: int | None = None):
        """``capture``: replay each run of substeps as a captured graph (default: on CUDA; CPU graphs give the
        same results, which tests/test_mpm.py checks). ``p2g_parts``: grid accumulators of P2G (default
        :data:`P2G_PARTS` on the CPU from :data:`SPLIT_MIN` particles, else 1: one launch, CUDA's atomics)."""
        self.options, self.device, self.materials = options, device, list(materials)
        self.boundary_conditions = list(boundary_conditions)
        self.time, self.substep = 0.0, 0
        dev = torch.device(device)
        n_p = particles.x.shape[0] if particles.x.dim() == 2 else 0
        if p2g_parts is None:
            p2g_parts = default_p2g_parts(device, n_p)
        if p2g_parts < 1:
            raise ValueError(f"p2g_parts = {p2g_parts}: needs >= 1")
        self.p2g_parts = int(p2g_parts)
        self.on_phase: Callable[[str], None] | None = None
        """Called with each phase's name after its launches in a launched substep (benchmarks/bench_mpm.py)."""
        self._serial = False  # while capturing on the CPU: one thread records every launch
        # CUDA graphs cannot be captured on the legacy default stream, which is torch's: the solver works on a
        # stream of its own, ordered after the caller's work and before what the caller does next (_own_stream)
        self._stream = torch.cuda.Stream(device=dev) if dev.type == "cuda" else None
        with self._own_stream():
            self._launch = WarpLauncher(dev)
            self._check_setup(particles)
            self._init_particles(particles)
            self._check_initial_state()
            self._init_grid()
            self._init_conditions()
            self._bind_warp_views()
            self._init_substep(capture)
            self.order = torch.arange(self.x.shape[0], device=self.x.device)
            self._sort()
            self._init_stress()

    @contextmanager
    def _own_stream(self) -> Iterator[None]:
        """On CUDA: torch and Warp work inside goes to the solver's stream, after the caller's stream's work so
        far, and the caller's stream waits for it at the end. On the CPU: nothing."""
        if self._stream is None:
            yield
            return
        caller = torch.cuda.current_stream(self._stream.device)
        self._stream.wait_stream(caller)
        try:
            with torch.cuda.stream(self._stream):
                yield
        finally:
            caller.wait_stream(self._stream)

    @property
    def _f32(self) -> dict:
        return dict(dtype=torch.float32, device=torch.device(self.device))

    def _check_setup(self, particles: Particles) -> None:
        """Reject what no substep could run with: no particles, a tiny grid, unknown or doubled conditions."""
        n_p = particles.x.shape[0]
        if n_p == 0:
            raise UserError("simulation: no particles to simulate")
        if self.options.n_grid < 8:
            raise UserError(f"n_grid = {self.options.n_grid} must be >= 8")
        for i, m in enumerate(self.materials):
            m.validate(f"materials[{i}]")
        for bc in self.boundary_conditions:
            if not isinstance(bc, bcm.GRID_TYPES + bcm.PARTICLE_TYPES + (bcm.ReleaseParticlesSequentially,)):
                raise UserError(f"boundary_conditions: unsupported condition {type(bc).__name__}")
        for single in (bcm.BoundingBox, bcm.SceneDirichlet):
            if sum(isinstance(bc, single) for bc in self.boundary_conditions) > 1:
                raise UserError(f"boundary_conditions: at most one {single.__name__}")
        if particles.x.dim() != 2 or particles.x.shape[1] != 3 or particles.vol.shape != (n_p,):
            raise UserError(f"particles: need x [N, 3] and vol [N], got {tuple(particles.x.shape)} and "
                            f"{tuple(particles.vol.shape)}")
        scene = any(isinstance(bc, bcm.SceneDirichlet) for bc in self.boundary_conditions)
        check_memory(self.options.n_grid, n_p, scene, self.device, grid_parts=self.p2g_parts)

    def _init_particles(self, particles: Particles) -> None:
        """The per-particle state, copied from the caller's tensors (the solver updates it in place)."""
        f32, dev, n_p = self._f32, torch.device(self.device), particles.x.shape[0]
        self.x = particles.x.to(**f32).contiguous().clone()
        self.vol = particles.vol.to(**f32).contiguous().clone()
        self.mat = self._ints(particles.material, n_p, dev)
        self.obj = self._ints(particles.object_id, n_p, dev)
        if int(self.mat.max()) >= len(self.materials) or int(self.mat.min()) < 0:
            raise UserError(f"particle material ids must lie in [0, {len(self.materials)}); "
                            f"got up to {int(self.mat.max())}")
        self.v = (torch.zeros(n_p, 3, **f32) if particles.v is None else particles.v.to(**f32).clone()).contiguous()
        eye = torch.eye(3, **f32).expand(n_p, 3, 3)
        self.F = (eye.clone() if particles.F is None else particles.F.to(**f32).clone()).contiguous()
        self.C = torch.zeros(n_p, 3, 3, **f32)
        self.tau = torch.zeros(n_p, 3, 3, **f32)
        self.q = torch.zeros(n_p, 4, **f32)
        self.q[:, 3] = 1.0  # Warp quaternions are (x, y, z, w)
        self.plastic = torch.zeros(n_p, **f32)
        self.damage = torch.zeros(n_p, **f32)
        density = torch.tensor([m.density for m in self.materials], **f32)
        self.mass = (self.vol * density[self.mat.long()]).contiguous()
        self.hold_until = torch.full((n_p,), -1.0, **f32)
        for bc in self.boundary_conditions:
            if isinstance(bc, bcm.ReleaseParticlesSequentially):
                self.hold_until = torch.maximum(self.hold_until, bc.hold_until(self.x)).contiguous()

    def _check_initial_state(self) -> None:
        """Finite state, positive volumes, every stencil inside the padded grid and a stable Δt, before substep 0."""
        o = self.options
        bbox = next((bc for bc in self.boundary_conditions if isinstance(bc, bcm.BoundingBox)), None)
        self.padding = max(bbox.padding if bbox else 2, 2)
        check_padding(self.padding, o.n_grid)
        for name, t in (("positions", self.x), ("velocities", self.v), ("volumes", self.vol), ("F", self.F)):
            check_finite(name, t)
        if (self.vol <= 0).any():
            raise UserError("particle volumes must be > 0")
        check_inside_grid(self.x, o.n_grid, o.dx, self.padding)
        check_time_step(o.dt, self.materials, o.dx, self.v, o.cfl_safety)

    def _init_grid(self) -> None:
        """The node grids, the block flags of the sparse update, and the scene's Dirichlet nodes when given."""
        f32, dev = self._f32, torch.device(self.device)
        n, nb = self.options.n_grid, -(-self.options.n_grid // 4)
        self.blocks_per_axis = nb
        self.grid = torch.zeros(self.p2g_parts, n, n, n, 4, **f32)  # [part]: P2G's accumulators, summed into [0]
        self.grid_v = torch.zeros(n, n, n, 3, **f32)
        self.flags = torch.zeros(nb, nb, nb, dtype=torch.int32, device=dev)
        self.scene_mask = torch.zeros(1, 1, 1, dtype=torch.uint8, device=dev)
        scene = next((bc for bc in self.boundary_conditions if isinstance(bc, bcm.SceneDirichlet)), None)
        self._scene = scene
        if scene is not None:
            self.scene_mask = torch.zeros(n, n, n, dtype=torch.uint8, device=dev)
            pts = scene.points.to(**f32).contiguous()
            check_finite("scene points", pts)
            self._launch(mark_scene_nodes, dim=pts.shape[0],
                         inputs=[to_warp(pts, wp.vec3), 1.0 / self.options.dx, n, to_warp(self.scene_mask, wp.uint8)])

    def _init_conditions(self) -> None:
        """The materials and the grid and particle conditions as the Warp structs the kernels read."""
        o, device = self.options, self.device
        self._materials_wp = wp.array([m.to_struct() for m in self.materials], dtype=MaterialParams, device=device)
        gconds = bcm.grid_condition_structs(self.boundary_conditions, o.dt)
        self._gconds = wp.array(gconds, dtype=bcm.GridCondition, device=device)
        object_mass = {-1: float(self.mass.sum())}
        for oid in torch.unique(self.obj).tolist():
            object_mass[oid] = float(self.mass[self.obj == oid].sum())
        for bc in self.boundary_conditions:
            if isinstance(bc, bcm.ObjectImpulse) and bc.object_id not in object_mass:
                raise UserError(f"object_impulse.object_id = {bc.object_id} names no object")
            if isinstance(bc, bcm.REGION_TYPES):
                lo, hi = bcm.region_bounds(bc)
                if (hi < 0).any() or (lo > o.grid_lim).any():
                    raise UserError(f"{bcm.describe(bc)} lies entirely outside the simulation grid, so it never "
                                    "acts; move it onto the object")
        self._impulses_to_check = sorted((bc for bc in self.boundary_conditions
                                          if isinstance(bc, bcm.ParticleImpulse)), key=lambda bc: bc.start_time)
        pconds = bcm.particle_condition_structs(self.boundary_conditions, o.dt, object_mass)
        self._pconds = wp.array(pconds, dtype=bcm.ParticleCondition, device=device)
        self._pwindows = [(c.t0, c.t1) for c in pconds]

    def _bind_warp_views(self) -> None:
        """Zero-copy Warp views of the torch buffers, made once (``_sort`` permutes the buffers in place)."""
        self._wx, self._wv = to_warp(self.x, wp.vec3), to_warp(self.v, wp.vec3)
        self._wC, self._wF, self._wtau = (to_warp(t, wp.mat33) for t in (self.C, self.F, self.tau))
        self._wq = to_warp(self.q, wp.quat)
        self._wplastic, self._wdamage = to_warp(self.plastic, wp.float32), to_warp(self.damage, wp.float32)
        self._wmass, self._wvol = to_warp(self.mass, wp.float32), to_warp(self.vol, wp.float32)
        self._wmat, self._wobj = to_warp(self.mat, wp.int32), to_warp(self.obj, wp.int32)
        self._whold = to_warp(self.hold_until, wp.float32)
        self._wgrid = to_warp(self.grid, wp.vec4)
        self._wgrid_v = to_warp(self.grid_v, wp.vec3)
        self._wflags = to_warp(self.flags, wp.int32)
        self._wscene = to_warp(self.scene_mask, wp.uint8)

    def _init_stress(self) -> None:
        """The stress the first P2G scatters (later substeps get theirs from G2P), with the polar rotation
        warm-started from an exact one."""
        R0 = self.rotations().contiguous()
        self._split(init_stress, self.x.shape[0],
                    [self._materials_wp, self._wmat, self.options.dt, to_warp(R0, wp.mat33), self._wF, self._wtau,
                     self._wq, self._wplastic, self._wdamage])

    @staticmethod
    def _ints(t: torch.Tensor | None, n: int, dev: torch.device) -> torch.Tensor:
        if t is None:
            return torch.zeros(n, dtype=torch.int32, device=dev)
        return t.to(device=dev, dtype=torch.int32).contiguous().clone()

    def _grid_params(self) -> GridParams:
        o = self.options
        g = GridParams()
        g.n, g.blocks_per_axis, g.dx, g.dt = o.n_grid, self.blocks_per_axis, o.dx, o.dt
        g.lanes = 1 if self._launch.device.is_cpu else BLOCK * BLOCK * BLOCK
        g.gravity = wp.vec3(*o.gravity)
        g.damping = o.grid_v_damping_scale if o.grid_v_damping_scale < 1.0 else 1.0
        bbox = next((bc for bc in self.boundary_conditions if isinstance(bc, bcm.BoundingBox)), None)
        g.padding = self.padding
        g.bbox = 0 if bbox is None else (2 if bbox.sticky else 1)
        s = self._scene
        g.scene = 0 if s is None else 1
        g.scene_velocity = wp.vec3(*s.velocity) if s is not None else wp.vec3(0.0)
        return g

    def _init_substep(self, capture: bool | None) -> None:
        """The launch arguments of a substep, fixed for the run, and the device clock that gives each its time."""
        o = self.options
        dev = torch.device(self.device)
        self.counter = torch.zeros(1, dtype=torch.int32, device=dev)  # substeps done, counted on the device
        self.times = torch.zeros(3, dtype=torch.float32, device=dev)  # begin_substep's (t, t + Δt, scene moving)
        self.status = torch.tensor([0, -1], dtype=torch.int32, device=dev)  # error code, first substep with it
        self._wcounter, self._wtimes, self._wstatus = (to_warp(t) for t in (self.counter, self.times, self.status))
        self._werr = to_warp(self.status[:1])
        s = self._scene
        window = (s.start_time, s.end_time) if s is not None else (1.0, 0.0)
        self._begin_args = [self._wcounter, wp.float64(o.dt), wp.float64(window[0]), wp.float64(window[1]),
                            self._wtimes]
        g2p_prm = G2PParams()
        g2p_prm.inv_dx, g2p_prm.dt, g2p_prm.n, g2p_prm.rpic = 1.0 / o.dx, o.dt, o.n_grid, o.rpic_damping
        self._p2g_args = [self._wx, self._wv, self._wC, self._wtau, self._wmass, self._wvol, 1.0 / o.dx, o.dt,
                          o.n_grid, self.p2g_parts, self._wgrid, self._wflags, self._werr]
        grid = self._grid_params()
        n_blocks = self.blocks_per_axis ** 3
        self._grid_dim, self._grid_lanes = n_blocks * grid.lanes, grid.lanes
        self._grid_args = [grid, self._wflags, self._wtimes, self._wgrid, self._wscene, self._gconds, self._wgrid_v]
        self._clear_args = [self.blocks_per_axis, self._wflags]
        self._g2p_args = [g2p_prm, self._wtimes, self._wgrid_v, self._materials_wp, self._wmat, self._whold,
                          self._wx, self._wv, self._wC, self._wF, self._wtau, self._wq, self._wplastic,
                          self._wdamage, self._werr]
        self._pcond_args = [self._pconds, self._wtimes, o.dt, self._wx, self._wv, self._wmass, self._wobj,
                            self._wdamage]
        self.capture = self._launch.device.is_cuda if capture is None else bool(capture)
        self._graphs: dict[int, object] = {}  # captured runs of substeps by their length

    def _split(self, kernel, dim: int, inputs: list, pieces: int | None = None) -> None:
        """``kernel(offset, *inputs)`` over ``[0, dim)`` on the CPU's threads (one thread while a capture records
        the launches, one launch on CUDA): for kernels that write only their own index's outputs. (And the error
        code: two threads raising different codes at once may keep either, a plain read-max-write on the CPU; the
        substep that first raised one is counted by ``end_substep`` all the same.)"""
        self._launch.split(kernel, dim, inputs, pieces or PIECES_PER_THREAD, 1 if self._serial else None)

    def _p2g(self) -> None:
        """P2G's :attr:`p2g_parts` blocks of particles on as many threads as divide them (at most the launcher's),
        each thread's blocks in turn: ``split`` cuts ``parts·pieces_per_thread = p2g_parts`` pieces, the blocks of
        ``grid_part``, so a thread scatters only into its own blocks' accumulators."""
        parts, threads = self.p2g_parts, 1 if self._serial else self._launch.threads
        runners = max(d for d in range(1, min(parts, threads) + 1) if parts % d == 0)
        self._launch.split(p2g, self.x.shape[0], self._p2g_args, parts // runners, runners)

    def _launch_substep(self, t: float | None) -> None:
        """One substep's launches, reading nothing back. ``t`` (host time) skips the particle conditions while
        none is active; None, under capture, launches them every substep (the kernel checks their windows)."""
        n_p, phase = self.x.shape[0], self.on_phase or _no_phase
        self._launch(begin_substep, 1, self._begin_args)
        if self._pwindows and (t is None or any(t0 <= t < t1 for t0, t1 in self._pwindows)):
            self._split(bcm.apply_particle_conditions, n_p, self._pcond_args)
            phase("conditions")
        self._p2g()
        phase("p2g")
        self._split(grid_update, self._grid_dim, self._grid_args, GRID_PIECES_PER_THREAD)
        phase("grid_update")
        if self._grid_lanes > 1:
            self._launch(clear_flags, self.blocks_per_axis ** 3, [0, *self._clear_args])
            phase("grid_clear")
        self._split(g2p, n_p, self._g2p_args)
        self._launch(end_substep, 1, [self._wcounter, self._wstatus])
        phase("g2p")

    def _run_substeps(self, k: int) -> None:
        """``k`` substeps: one replay of a graph captured at the first run of that length, or launched one by one."""
        if not self.capture:
            for i in range(k):
                self._launch_substep((self.substep + i) * self.options.dt)
            return
        graph = self._graphs.get(k)
        if graph is None:
            # a CPU capture records launches; it is not made to record them from several threads at once
            self._serial = self._launch.device.is_cpu
            try:
                with wp.ScopedCapture(device=self._launch.device, stream=self._launch.stream) as capture:
                    for _ in range(k):
                        self._launch_substep(None)
            finally:
                self._serial = False
            graph = self._graphs[k] = capture.graph
        wp.capture_launch(graph, stream=self._launch.stream)

    def _substeps_to_next_event(self) -> int:
        """Substeps until the host must act between them: the next re-sort or particle-impulse check."""
        o = self.options
        k = o.sort_every - self.substep % o.sort_every if o.sort_every else None
        if self._impulses_to_check:
            due = self._impulses_to_check[0].start_time - 0.5 * o.dt
            s = max(self.substep + 1, math.ceil(due / o.dt) - 1)
            while s * o.dt < due:  # the first substep whose time s·Δt reaches it, as step checks it
                s += 1
            k = s - self.substep if k is None else min(k, s - self.substep)
        return k if k is not None else 1 << 30

    def step(self, n_substeps: int = 1, frame: int | None = None) -> None:
        """Advance by n substeps, then read back once whether any went wrong: a SimulationError names the first
        substep that did (and ``frame``, the caller's frame number, when given).

        No substep reads anything back from the device (the time is the device clock's, the grid update runs
        over every block), so on CUDA a run of substeps between two host events (a re-sort, an impulse's check)
        is a captured graph replayed (:meth:`_run_substeps`); the substeps after a bad one still run, harmlessly
        (particles outside the grid scatter nothing), until the check.
        """
        o = self.options
        left = n_substeps
        with self._own_stream():
            while left > 0:
                while self._impulses_to_check and self.time >= self._impulses_to_check[0].start_time - 0.5 * o.dt:
                    self._check_impulse_reaches(self._impulses_to_check.pop(0))
                k = min(left, self._substeps_to_next_event())
                self._run_substeps(k)
                left -= k
                self.substep += k
                self.time = self.substep * o.dt
                if o.sort_every and self.substep % o.sort_every == 0:
                    self._sort()
            code, first = self.status.tolist()  # the one read back of these substeps
        if code:
            self._raise(code, first + 1, frame)

    def _check_impulse_reaches(self, bc: bcm.ParticleImpulse) -> None:
        """A particle impulse whose box holds no particle when it starts would change nothing: a mistake to name
        (its box in the wrong units or frame, a start time after the object moved away), not a run to finish."""
        if not bcm.in_box_torch(self.x, bc).any():
            raise UserError(f"{bcm.describe(bc)} touches no particle at its start_time = {bc.start_time:g} s, so it "
                            "would do nothing; move its box onto the object (or use object_impulse)")

    def _per_particle(self) -> list[torch.Tensor]:
        return [self.x, self.v, self.C, self.F, self.tau, self.q, self.plastic, self.damage, self.mass, self.vol,
                self.mat, self.obj, self.hold_until, self.order]

    def _sort(self) -> None:
        """Permute all particle arrays in place into grid-block order, so P2G/G2P touch memory in sequence.

        `order` keeps each slot's index in the input; `in_input_order` undoes the permutation.
        """
        nb = self.blocks_per_axis
        c = torch.clamp((self.x / self.options.dx).long(), 0, self.options.n_grid - 1)
        b, loc = c // 4, c % 4
        key = (((b[:, 0] * nb + b[:, 1]) * nb + b[:, 2]) * 4 + loc[:, 0]) * 16 + loc[:, 1] * 4 + loc[:, 2]
        perm = torch.argsort(key)
        for t in self._per_particle():
            t.copy_(t[perm])

    def in_input_order(self, t: torch.Tensor) -> torch.Tensor:
        """A per-particle tensor of this solver reordered to the order the particles were given in."""
        out = torch.empty_like(t)
        out[self.order] = t
        return out

    def _raise(self, code: int, substep: int, frame: int | None) -> None:
        """``substep``: the substeps done when the error first showed (the state is the frame's end's)."""
        o = self.options
        vmax = float(torch.nan_to_num(self.v.norm(dim=1), nan=float("inf")).max())
        hint = f"; max |v| = {vmax:.3g}, largest advective-stable substep_dt = {o.dx / vmax:.3g}" if vmax > 0 else ""
        where = f" in frame {frame}" if frame is not None else ""
        raise SimulationError(
            f"simulation stopped at substep {substep} (t = {substep * o.dt:.5g} s){where}: {_ERR_TEXT[code]}{hint}"
        )

    def rotations(self) -> torch.Tensor:  # [N, 3, 3]
        """Rotation of each particle's polar decomposition of F (for Gaussian kinematics)."""
        return polar_rotation(self.F)


def _no_phase(name: str) -> None:
    pass


@dataclass
class FrameState:
    """What `simulate` hands to `on_frame`: views of the solver state at one frame."""

    index: int
    time: float
    solver: MPMSolver = field(repr=False)


def simulate(particles: Particles, materials: list[Material], boundary_conditions: list, options: SolverOptions,
             frame_dt: float, frame_num: int, on_frame: Callable[[FrameState], None] | None = None,
             device: str = "cpu") -> MPMSolver:
    """Run frame_num frames of frame_dt each; on_frame sees frame 0 (initial state) to frame_num."""
    steps = round(frame_dt / options.dt)
    if steps < 1 or abs(steps * options.dt - frame_dt) > 1e-6 * frame_dt + 1e-12:
        raise UserError(f"frame_dt = {frame_dt} must be a whole multiple of substep_dt = {options.dt}")
    check_run_length(frame_num, frame_dt, options.dt, "simulation")
    solver = MPMSolver(particles, materials, boundary_conditions, options, device)
    if on_frame:
        on_frame(FrameState(0, 0.0, solver))
    for f in range(1, frame_num + 1):
        solver.step(steps, frame=f)
        if on_frame:
            on_frame(FrameState(f, solver.time, solver))
    return solver
