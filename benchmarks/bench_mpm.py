"""MLS-MPM substep timing (issue 11): ms per substep, median of 50 after warm-up, written as JSON.

Case: N particles uniform in [0.3, 0.7]³ of a unit domain, jelly E = 2e5, ν = 0.3,
ρ = 200, Δt = 1e-4, gravity on, bounding box; N = 20k / 100k / 500k at n_grid 64
and 128. Reference on this CPU (issue 11): the peers' Warp solver takes 124.5 ms
(100k, 128), 86.6 ms (100k, 64), 20.3 ms (20k, 64). Target: <= 60 ms at 100k, 128.

    .venv/bin/python benchmarks/bench_mpm.py [--out benchmarks/results/bench_mpm.json] [--device cpu]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import torch
import warp as wp

from decoupled_gaussian.simulate import boundary as bc
from decoupled_gaussian.simulate.materials import Material
from decoupled_gaussian.simulate.solver import MPMSolver, Particles, SolverOptions


def time_case(n_particles: int, n_grid: int, device: str, repeats: int = 50, warmup: int = 5, seed: int = 0) -> dict:
    gen = torch.Generator().manual_seed(seed)
    x = 0.3 + 0.4 * torch.rand(n_particles, 3, generator=gen)
    vol = torch.full((n_particles,), 0.4**3 / n_particles)
    solver = MPMSolver(Particles(x=x.to(device), vol=vol.to(device)), [Material("jelly", E=2e5, nu=0.3, density=200.0)],
                       [bc.BoundingBox()], SolverOptions(n_grid=n_grid, grid_lim=1.0, dt=1e-4), device=device)
    solver.step(warmup)
    times = []
    for _ in range(repeats):
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        solver.step(1)
        wp.synchronize_device(device)
        times.append((time.perf_counter() - t0) * 1e3)
    return {"n_particles": n_particles, "n_grid": n_grid, "ms_per_substep_median": statistics.median(times),
            "ms_min": min(times), "ms_max": max(times), "repeats": repeats}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="benchmarks/results/bench_mpm.json")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--sizes", default="20000,100000,500000")
    ap.add_argument("--grids", default="64,128")
    args = ap.parse_args()
    wp.config.quiet = True
    wp.init()
    results = []
    load_before = os.getloadavg()
    for n_grid in (int(g) for g in args.grids.split(",")):
        for n in (int(s) for s in args.sizes.split(",")):
            r = time_case(n, n_grid, args.device)
            print(f"N={n:>7} n_grid={n_grid:>4}: {r['ms_per_substep_median']:.1f} ms/substep "
                  f"(min {r['ms_min']:.1f})", flush=True)
            results.append(r)
    out = {"benchmark": "mpm_substep", "device": args.device, "machine": platform.processor() or platform.machine(),
           "torch_threads": torch.get_num_threads(), "warp": wp.__version__, "cpu_count": os.cpu_count(),
           "load_average_before_after": [load_before[0], os.getloadavg()[0]],
           "peer_reference_ms": {"100k_128": 124.5, "100k_64": 86.6, "20k_64": 20.3},
           "target_ms_100k_128": 60.0, "results": results}
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
