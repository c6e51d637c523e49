"""Rasterizer speed on random scenes: forward and forward+backward milliseconds.

Scene (issue 3): N Gaussians uniform in a unit cube seen from distance 2.5
with a 60° field of view, log-scales uniform in [log 0.005, log 0.02],
opacities uniform in [0.1, 0.9]. Each cell is the median of 10 runs after
one warm-up. Writes JSON (default benchmarks/results/bench_render.json).

``--threads`` instead compares the CPU kernel thread counts (``DGS_THREADS``)
at 50k and 200k Gaussians, 400×266, C=3: forward and backward milliseconds of
each count, run interleaved in one process (the order alternating each
repetition) so that a busy machine's load falls on all counts alike, and the
median over repetitions of each repetition's 1-thread / n-thread ratio.
The process CPU milliseconds (all threads) show what the split adds in work:
on a machine whose cores are all taken by other jobs, Linux's per-session
fair share (autogroup) gives the process the same CPU time whatever its
thread count, and the wall-clock ratios stay near 1 there. For such a machine
each count also gets an estimate for free cores: the step's CPU time with each
split launch counted at its busiest thread's CPU time (``split_thread_cpu``).
Writes benchmarks/results/bench_render_threads.json by default.

    python benchmarks/bench_render.py [--out PATH] [--device cpu|cuda] [--quick] [--cell N,W,H,C ...]
    python benchmarks/bench_render.py --threads [--thread-counts 1 2] [--repeats 10] [--out PATH]
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import numpy as np
import torch

from decoupled_gaussian.cameras import look_at
from decoupled_gaussian.render import rasterize
from decoupled_gaussian.runtime import configure_runtime, kernel_threads, kernel_threads_set
from decoupled_gaussian.warp_interop import WarpLauncher

# Taichi-splatting on Taichi's CPU backend (2 threads), ms: (fwd, fwd+bwd) — the anchor.
ANCHOR = {
    (10_000, 256, 3): (34, 63), (10_000, 256, 35): (44, 102),
    (50_000, 256, 3): (155, 300), (50_000, 256, 35): (197, 490),
    (200_000, 512, 3): (637, 1274), (200_000, 512, 35): (794, 1973),
}


def random_scene(n: int, channels: int, width: int, height: int, seed: int, device: str):
    g = torch.Generator().manual_seed(seed)
    means = torch.rand(n, 3, generator=g) - 0.5
    quats = torch.randn(n, 4, generator=g)
    scales = torch.exp(math.log(0.005) + torch.rand(n, 3, generator=g) * (math.log(0.02) - math.log(0.005)))
    opacities = 0.1 + 0.8 * torch.rand(n, generator=g)
    colors = torch.rand(n, channels, generator=g)
    f = 0.5 * width / math.tan(math.radians(30.0))  # 60° across the width
    K = torch.tensor([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])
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


def bench_cell(n: int, res: int, channels: int, repeats: int, device: str, seed: int = 0,
               height: int | None = None) -> dict:
    """One cell: ``res`` is the width, and the height too unless ``height`` is given."""
    width, height = res, res if height is None else height
    params, viewmat, K = random_scene(n, channels, width, height, seed, device)
    leaves = [p.clone().requires_grad_() for p in params]
    cot = torch.randn(height, width, channels, generator=torch.Generator().manual_seed(seed + 1)).to(device)
    ones = torch.ones(height, width, 1, device=device)

    def forward():
        with torch.no_grad():
            rasterize(*params, viewmat, K, width, height)

    def forward_backward():
        image, alpha, _ = rasterize(*leaves, viewmat, K, width, height)
        torch.autograd.backward([image, alpha], [cot, ones])  # cotangents given: no loss ops timed
        for p in leaves:
            p.grad = None

    with torch.no_grad():
        _, _, meta = rasterize(*params, viewmat, K, width, height)
    fwd, fwd_cpu = median_ms(forward, repeats, device)
    both, both_cpu = median_ms(forward_backward, repeats, device)
    return {
        "N": n, "res": res, "width": width, "height": height, "C": channels,
        "forward_ms": fwd, "forward_backward_ms": both,
        "forward_cpu_ms": fwd_cpu, "forward_backward_cpu_ms": both_cpu,
        "load_average_1min": round(os.getloadavg()[0], 2),
        "mean_gaussians_per_pixel": round(float(meta["n_touched"].float().mean()), 2),
        "anchor_ms": ANCHOR.get((n, res, channels)),
    }


@contextmanager
def split_thread_cpu() -> Iterator[dict]:
    """Inside, every ``WarpLauncher.split`` adds its threads' CPU seconds to ``["all"]`` and its busiest
    thread's to ``["busiest"]``. A step's process CPU time less ``all`` plus ``busiest`` is then what it
    would take with a free core per thread, less what cores fighting over memory would cost: the
    estimate for a machine whose cores other jobs hold (see the module docstring)."""
    totals = {"all": 0.0, "busiest": 0.0}
    per_thread: dict[int, float] = {}
    launch, split = WarpLauncher.__call__, WarpLauncher.split

    def timed_launch(self, kernel, dim, inputs):
        t0 = time.thread_time()
        launch(self, kernel, dim, inputs)
        key = threading.get_ident()
        per_thread[key] = per_thread.get(key, 0.0) + time.thread_time() - t0

    def timed_split(self, *args, **kwargs):
        per_thread.clear()
        split(self, *args, **kwargs)
        totals["all"] += sum(per_thread.values())
        totals["busiest"] += max(per_thread.values(), default=0.0)

    WarpLauncher.__call__, WarpLauncher.split = timed_launch, timed_split
    try:
        yield totals
    finally:
        WarpLauncher.__call__, WarpLauncher.split = launch, split


def thread_comparison(n: int, width: int, height: int, channels: int, counts: list[int], repeats: int) -> dict:
    """CPU forward and backward ms for each kernel thread count, interleaved; see the module docstring."""
    params, viewmat, K = random_scene(n, channels, width, height, 0, "cpu")
    leaves = [p.clone().requires_grad_() for p in params]
    cot = torch.randn(height, width, channels, generator=torch.Generator().manual_seed(1))
    ones = torch.ones(height, width, 1)

    def step(threads: int) -> tuple[float, float, float, float, float]:
        """Wall ms forward, backward, process CPU ms (all threads) of each, and the idle-core estimate of both."""
        with kernel_threads_set(threads), split_thread_cpu() as split_s:
            t0, c0 = time.perf_counter(), time.process_time()
            image, alpha, _ = rasterize(*leaves, viewmat, K, width, height)
            t1, c1 = time.perf_counter(), time.process_time()
            torch.autograd.backward([image, alpha], [cot, ones])
            t2, c2 = time.perf_counter(), time.process_time()
        for p in leaves:
            p.grad = None
        idle = c2 - c0 - split_s["all"] + split_s["busiest"]
        return (t1 - t0) * 1e3, (t2 - t1) * 1e3, (c1 - c0) * 1e3, (c2 - c1) * 1e3, idle * 1e3

    for threads in counts:
        step(threads)  # warm-up
    ms = {threads: [] for threads in counts}
    for rep in range(repeats):
        for threads in counts if rep % 2 == 0 else counts[::-1]:
            ms[threads].append(step(threads))
    base = counts[0]
    row = {"N": n, "width": width, "height": height, "C": channels, "load_average_1min": round(os.getloadavg()[0], 2)}
    for threads in counts:
        names = ("forward_ms", "backward_ms", "forward_cpu_ms", "backward_cpu_ms", "idle_cores_estimate_ms")
        columns = zip(names, zip(*ms[threads]))
        row[f"threads_{threads}"] = {name: round(statistics.median(values), 1) for name, values in columns}
        if threads != base:
            for name, k in (("forward", 0), ("backward", 1), ("both", None)):
                ratios = [(b[0] + b[1] if k is None else b[k]) / (t[0] + t[1] if k is None else t[k])
                          for b, t in zip(ms[base], ms[threads])]
                row[f"threads_{threads}"][f"speedup_{name}"] = round(statistics.median(ratios), 3)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, help="default: benchmarks/results/bench_render[_threads].json")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--quick", action="store_true", help="only 50k Gaussians at 256², C=3 (the target cell)")
    ap.add_argument("--threads", action="store_true", help="compare CPU kernel thread counts at 400×266 instead")
    ap.add_argument("--thread-counts", type=int, nargs="+", default=[1, 2],
                    help="with --threads; the first is the base of the speedups")
    ap.add_argument("--cell", action="append", default=[], metavar="N,W,H,C",
                    help="time these cells instead (N Gaussians, W×H pixels, C channels), e.g. 1000000,1920,1080,3")
    args = ap.parse_args()
    configure_runtime()
    out = {
        "machine": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "scene": "unit cube, distance 2.5, 60° horizontal FOV, log-scales U[log .005, log .02], opacities U[.1, .9]",
    }
    rows = out["rows"] = []
    if args.threads:
        out["timing"] = (f"medians of {args.repeats} interleaved repetitions after one warm-up each; speedups are "
                         "medians of per-repetition ratios to the first thread count")
        for n in (50_000, 200_000):
            rows.append(thread_comparison(n, 400, 266, 3, args.thread_counts, args.repeats))
            print(json.dumps(rows[-1]), flush=True)
    else:
        out.update(device=args.device, kernel_threads=kernel_threads(),
                   timing=f"median of {args.repeats} after one warm-up")
        cells = [(50_000, 256, 256, 3)] if args.quick else [
            (n, res, res, c) for n in (10_000, 50_000, 200_000) for res in (256, 512) for c in (3, 35)
        ]
        if args.cell:
            try:
                cells = [tuple(int(v) for v in c.split(",")) for c in args.cell]
                assert all(len(c) == 4 and min(c) > 0 for c in cells)
            except (ValueError, AssertionError):
                ap.error(f"--cell {args.cell}: each needs four positive whole numbers N,W,H,C")
        for n, width, height, c in cells:
            rows.append(bench_cell(n, width, c, args.repeats, args.device, height=height))
            print(json.dumps(rows[-1]), flush=True)
    path = args.out or Path(__file__).parent / "results" / f"bench_render{'_threads' if args.threads else ''}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
