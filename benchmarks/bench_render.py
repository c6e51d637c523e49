"""Rasterizer speed on random scenes: forward and forward+backward milliseconds.

Scene (issue 3): N Gaussians uniform in a unit cube seen from distance 2.5
with a 60° field of view, log-scales uniform in [log 0.005, log 0.02],
opacities uniform in [0.1, 0.9]. Each cell is the median of 10 runs after
one warm-up. Writes JSON (default benchmarks/results/bench_render.json).

    python benchmarks/bench_render.py [--out PATH] [--device cpu|cuda] [--quick]
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from decoupled_gaussian.cameras import look_at
from decoupled_gaussian.render import rasterize

# Taichi-splatting on Taichi's CPU backend (2 threads), ms: (fwd, fwd+bwd) — the anchor.
ANCHOR = {
    (10_000, 256, 3): (34, 63), (10_000, 256, 35): (44, 102),
    (50_000, 256, 3): (155, 300), (50_000, 256, 35): (197, 490),
    (200_000, 512, 3): (637, 1274), (200_000, 512, 35): (794, 1973),
}


def random_scene(n: int, channels: int, res: int, seed: int, device: str):
    g = torch.Generator().manual_seed(seed)
    means = torch.rand(n, 3, generator=g) - 0.5
    quats = torch.randn(n, 4, generator=g)
    scales = torch.exp(math.log(0.005) + torch.rand(n, 3, generator=g) * (math.log(0.02) - math.log(0.005)))
    opacities = 0.1 + 0.8 * torch.rand(n, generator=g)
    colors = torch.rand(n, channels, generator=g)
    f = 0.5 * res / math.tan(math.radians(30.0))
    K = torch.tensor([[f, 0.0, res / 2], [0.0, f, res / 2], [0.0, 0.0, 1.0]])
    viewmat = torch.tensor(look_at(np.array([0.0, 0.0, -2.5]), np.zeros(3), np.array([0.0, -1.0, 0.0])),
                           dtype=torch.float32)
    params = [t.to(device) for t in (means, quats, scales, opacities, colors)]
    return params, viewmat.to(device), K.to(device)


def median_ms(fn, repeats: int, device: str) -> tuple[float, float]:
    """Median wall-clock and process-CPU milliseconds. On a CPU shared with other jobs
    the CPU time is the steadier number: Warp's CPU kernels use one thread."""
    fn()  # warm-up (and kernel compile on the first cell)
    wall, cpu = [], []
    for _ in range(repeats):
        if device == "cuda":
            torch.cuda.synchronize()
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        if device == "cuda":
            torch.cuda.synchronize()
        wall.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
    return round(statistics.median(wall), 2), round(statistics.median(cpu), 2)


def bench_cell(n: int, res: int, channels: int, repeats: int, device: str, seed: int = 0) -> dict:
    params, viewmat, K = random_scene(n, channels, res, seed, device)
    leaves = [p.clone().requires_grad_() for p in params]
    cot = torch.randn(res, res, channels, generator=torch.Generator().manual_seed(seed + 1)).to(device)
    ones = torch.ones(res, res, 1, device=device)

    def forward():
        with torch.no_grad():
            rasterize(*params, viewmat, K, res, res)

    def forward_backward():
        image, alpha, _ = rasterize(*leaves, viewmat, K, res, res)
        torch.autograd.backward([image, alpha], [cot, ones])  # cotangents given: no loss ops timed
        for p in leaves:
            p.grad = None

    with torch.no_grad():
        _, _, meta = rasterize(*params, viewmat, K, res, res)
    fwd, fwd_cpu = median_ms(forward, repeats, device)
    both, both_cpu = median_ms(forward_backward, repeats, device)
    return {
        "N": n, "res": res, "C": channels,
        "forward_ms": fwd, "forward_backward_ms": both,
        "forward_cpu_ms": fwd_cpu, "forward_backward_cpu_ms": both_cpu,
        "load_average_1min": round(os.getloadavg()[0], 2),
        "mean_gaussians_per_pixel": round(float(meta["n_touched"].float().mean()), 2),
        "anchor_ms": ANCHOR.get((n, res, channels)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "bench_render.json")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--quick", action="store_true", help="only 50k Gaussians at 256², C=3 (the target cell)")
    args = ap.parse_args()
    cells = [(50_000, 256, 3)] if args.quick else [
        (n, res, c) for n in (10_000, 50_000, 200_000) for res in (256, 512) for c in (3, 35)
    ]
    rows = []
    for n, res, c in cells:
        row = bench_cell(n, res, c, args.repeats, args.device)
        rows.append(row)
        print(json.dumps(row), flush=True)
    out = {
        "device": args.device,
        "torch_threads": torch.get_num_threads(),
        "machine": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "scene": "unit cube, distance 2.5, 60° FOV, log-scales U[log .005, log .02], opacities U[.1, .9]",
        "timing": f"median of {args.repeats} after one warm-up",
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
