"""MLS-MPM substep timing (issues 11, 22): ms per substep and its phases, median after warm-up, written as JSON.

Case: N particles uniform in [0.3, 0.7]³ of a unit domain, jelly E = 2e5, ν = 0.3, ρ = 200, Δt = 1e-4 (scaled
down above n_grid 128: make_solver), gravity on, bounding box; by default 100k at n_grid 128 and 20k at n_grid 64.

On the CPU each case runs in one process as three solvers from the same state, their substeps interleaved so that
the load of a shared machine falls on all of them alike:

- ``single``: the one-launch path (``p2g_parts=1``, one thread), as before issue 22;
- ``threads=T`` for each ``--threads`` T: the split substep (``P2G_PARTS`` accumulators) on T threads.

Each substep is timed whole and by phase (``MPMSolver.on_phase``): particle conditions, P2G, the grid update, the
clearing of the block flags (``grid_clear``; the momentum grid itself is zeroed as the grid update reads it) and G2P
(with the substep's end). The reduction of the P2G accumulators is part of the grid update, which reads them
node by node: its cost is the grid update of ``threads=1`` less that of ``single``, printed as ``reduction``.
Ratios are ``threads=1`` over each ``threads=T``, of the same run. ``cpu`` is the process's CPU time a substep,
all threads together: what splitting adds to the work, whether or not a core was free to run the second thread.
On CUDA one solver (captured graphs), no phases.

    .venv/bin/python benchmarks/bench_mpm.py [--out benchmarks/results/bench_mpm.json] [--device cpu]
        [--cases 100000:128,20000:64] [--threads 1,2] [--repeats 50]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from collections import defaultdict
from pathlib import Path

import torch
import warp as wp

from decoupled_gaussian.runtime import kernel_threads_set
from decoupled_gaussian.simulate import boundary as bc
from decoupled_gaussian.simulate.materials import Material
from decoupled_gaussian.simulate.solver import MPMSolver, Particles, SolverOptions

PHASES = ("conditions", "p2g", "grid_update", "grid_clear", "g2p")


def make_solver(n_particles: int, n_grid: int, device: str, seed: int = 0, **kwargs) -> MPMSolver:
    """The jelly cube at Δt 1e-4, times 128 / n_grid above n_grid 128: 1e-4 exceeds the elastic CFL bound at 256
    (8.5e-5), where the solver refuses to start; a substep's work does not depend on Δt."""
    gen = torch.Generator().manual_seed(seed)
    x = 0.3 + 0.4 * torch.rand(n_particles, 3, generator=gen)
    vol = torch.full((n_particles,), 0.4**3 / n_particles)
    return MPMSolver(Particles(x=x.to(device), vol=vol.to(device)), [Material("jelly", E=2e5, nu=0.3, density=200.0)],
                     [bc.BoundingBox()], SolverOptions(n_grid=n_grid, grid_lim=1.0, dt=1e-4 * min(1.0, 128 / n_grid)),
                     device=device, **kwargs)


class PhaseClock:
    """``MPMSolver.on_phase``: the milliseconds since the last mark, by phase, for one substep at a time."""

    def __init__(self, device: str):
        self.device, self.ms, self.t = device, {}, 0.0

    def start(self) -> None:
        wp.synchronize_device(self.device)
        self.ms, self.t = {}, time.perf_counter()

    def __call__(self, name: str) -> None:
        wp.synchronize_device(self.device)
        now = time.perf_counter()
        self.ms[name] = self.ms.get(name, 0.0) + (now - self.t) * 1e3
        self.t = now


def summary(times: list[float]) -> dict:
    return {"ms_per_substep_median": statistics.median(times), "ms_min": min(times), "ms_max": max(times)}


def time_case(n_particles: int, n_grid: int, device: str, threads: list[int], repeats: int = 50,
              warmup: int = 5) -> dict:
    """The case's configurations, their substeps interleaved; each with its whole-substep and phase medians."""
    if device == "cpu":
        configs = [("single", 1, {"p2g_parts": 1})] + [(f"threads={t}", t, {}) for t in threads]
    else:
        configs = [("default", 1, {})]
    solvers, clocks = {}, {}
    for name, t, kwargs in configs:
        with kernel_threads_set(t):  # the launcher reads the thread count when the solver is made
            solvers[name] = make_solver(n_particles, n_grid, device, **kwargs)
        solvers[name].step(warmup)
        if device == "cpu":
            clocks[name] = solvers[name].on_phase = PhaseClock(device)
    whole: dict[str, list[float]] = defaultdict(list)
    cpu: dict[str, list[float]] = defaultdict(list)  # the process's CPU time: every thread's work
    phases: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for _ in range(repeats):
        for name, _, _ in configs:
            solver, clock = solvers[name], clocks.get(name)
            if clock:
                clock.start()
            wp.synchronize_device(device)
            t0, c0 = time.perf_counter(), time.process_time()
            solver.step(1)
            wp.synchronize_device(device)
            whole[name].append((time.perf_counter() - t0) * 1e3)
            cpu[name].append((time.process_time() - c0) * 1e3)
            for phase, ms in (clock.ms if clock else {}).items():
                phases[name][phase].append(ms)
    rows = []
    for name, t, kwargs in configs:
        s = solvers[name]
        rows.append({"config": name, "threads": s._launch.threads, "p2g_parts": s.p2g_parts, **summary(whole[name]),
                     "cpu_ms_per_substep_median": statistics.median(cpu[name]),
                     "phases_ms_median": {p: statistics.median(phases[name][p]) for p in PHASES if phases[name][p]}})
    base = rows[-1]  # the most threads: the figures gpu_check.py and the tables read
    return {"n_particles": n_particles, "n_grid": n_grid, "repeats": repeats,
            **{k: base[k] for k in ("ms_per_substep_median", "ms_min", "ms_max")}, "configs": rows}


def print_case(r: dict) -> None:
    rows = r["configs"]
    head = f"N={r['n_particles']} n_grid={r['n_grid']}"
    print(f"{head:<22}" + "".join(f"{row['config']:>12}" for row in rows)
          + ("".join(f"{'ratio ' + row['config'][8:]:>12}" for row in rows[2:]) if len(rows) > 2 else ""))
    for key in ("total", "cpu") + PHASES:
        vals = [row["ms_per_substep_median"] if key == "total" else row["cpu_ms_per_substep_median"] if key == "cpu"
                else row["phases_ms_median"].get(key) for row in rows]
        if all(v is None for v in vals):
            continue
        cells = "".join(f"{v:12.2f}" if v is not None else f"{'-':>12}" for v in vals)
        ratios = ""
        if len(rows) > 2 and vals[1]:  # threads=1 over threads=T, same run
            ratios = "".join(f"{vals[1] / v:11.2f}x" if v else f"{'-':>12}" for v in vals[2:])
        print(f"  {key:<20}{cells}{ratios}", flush=True)
    if len(rows) > 1 and "grid_update" in rows[1]["phases_ms_median"]:
        extra = rows[1]["phases_ms_median"]["grid_update"] - rows[0]["phases_ms_median"]["grid_update"]
        print(f"  {'(reduction)':<20}{'-':>12}{extra:12.2f}   grid_update of threads=1 less single's")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="benchmarks/results/bench_mpm.json")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--cases", default="100000:128,20000:64", help="N:n_grid pairs")
    ap.add_argument("--sizes", default=None, help="N list, with --grids: every pair (the older interface)")
    ap.add_argument("--grids", default=None)
    ap.add_argument("--threads", default="1,2", help="CPU thread counts to compare with the single-launch path")
    ap.add_argument("--repeats", type=int, default=50)
    args = ap.parse_args()
    wp.config.quiet = True
    wp.init()
    if args.sizes or args.grids:
        sizes = (args.sizes or "20000,100000").split(",")
        cases = [(int(n), int(g)) for g in (args.grids or "64,128").split(",") for n in sizes]
    else:
        cases = [tuple(int(v) for v in c.split(":")) for c in args.cases.split(",")]
    threads = [int(t) for t in args.threads.split(",")]
    results = []
    load_before = os.getloadavg()
    for n, n_grid in cases:
        r = time_case(n, n_grid, args.device, threads, args.repeats)
        print_case(r)
        results.append(r)
    out = {"benchmark": "mpm_substep", "device": args.device, "machine": platform.processor() or platform.machine(),
           "torch_threads": torch.get_num_threads(), "warp": wp.__version__, "cpu_count": os.cpu_count(),
           "load_average_before_after": [load_before[0], os.getloadavg()[0]],
           "peer_reference_ms": {"100k_128": 124.5, "100k_64": 86.6, "20k_64": 20.3},
           "target_ms_100k_128": 20.0, "results": results}
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2))
    print(f"wrote {path} (load average {load_before[0]:.2f} -> {os.getloadavg()[0]:.2f})")


if __name__ == "__main__":
    main()
