"""How the cost grows with the problem's size (issue 22, item 5): power laws, local slopes and where they bend.

Five series, each a median of ``--repeats`` timings after a warm-up:

- ``raster_n``: rasterizer forward+backward ms (bench_render.py's cell: its random scene, the cotangents given)
  against N Gaussians, 10k–1M at 256×256, C = 3;
- ``raster_res``: the same against the resolution, 128²–1024², at 100k Gaussians;
- ``mpm_n``: one MLS-MPM substep in ms (bench_mpm.py's jelly cube) against particles, 10k–1M at n_grid 64;
- ``mpm_grid``: the same against n_grid, 32–256, at 100k particles (bench_mpm's Δt, scaled above n_grid 128);
- ``carve``: ms a step of the decouple stage's UNCE carving (``restore.object.carve_with_unce``, the default
  ``DecoupleConfig``: SH degree 3, no hold-out) against the object Gaussians, 10k–300k: G_O as the stage builds
  it (``isometric_gaussians``: a quarter on a ball's surface, the rest inside it) seen by 8 views of 128 px,
  its masks those of the ball shrunk to 85 %. A step is the time between the starts of two consecutive renders
  (render, loss, backward, Adam), so the setup before the first is not in it; the first step is the warm-up.

Each series gets the least-squares power law t = a·x^b in log–log, the local slopes between consecutive points,
and its bend: the point where the local slope changes most, with the estimated working set in bytes there and
the caches whose size lies between its neighbours'. The working sets are estimates from the data
sizes: the rasterizer's inputs, their gradients and its per-Gaussian and per-pixel buffers (autograd.py; without
the tile-intersection lists, which grow with the Gaussians' footprints), the solver's allocation
(``simulate.checks.simulation_bytes``), and for carving G_O, its gradients and Adam moments plus the
rasterizer's. The machine's cache sizes come from /sys/devices/system/cpu/cpu0/cache. Writes JSON (default
benchmarks/results/scaling.json) and one log–log panel per series, the points and the fitted line (default
benchmarks/results/scaling.png).

    .venv/bin/python benchmarks/bench_scaling.py [--series raster_n,raster_res,mpm_n,mpm_grid,carve]
        [--repeats 5] [--device cpu] [--out benchmarks/results/scaling.json] [--plot benchmarks/results/scaling.png]
    .venv/bin/python benchmarks/bench_scaling.py --quick   # tiny sizes, 2 repeats: a smoke test
"""
from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import time
from pathlib import Path
from unittest import mock

import numpy as np
import torch
import warp as wp
from bench_mpm import make_solver
from bench_render import bench_cell, median_ms

from decoupled_gaussian import log
from decoupled_gaussian.io.atomic import write_json
from decoupled_gaussian.restore import object as object_module
from decoupled_gaussian.restore.config import DecoupleConfig
from decoupled_gaussian.restore.object import carve_with_unce, isometric_gaussians
from decoupled_gaussian.runtime import configure_runtime, kernel_threads
from decoupled_gaussian.sh import num_coeffs
from decoupled_gaussian.simulate.checks import simulation_bytes
from decoupled_gaussian.synthetic.rigs import ring_cameras, training_poses
from decoupled_gaussian.warp_interop import WarpLauncher

CARVE_VIEWS, CARVE_RADIUS, MASK_SHRINK = 8, 0.3, 0.85
SERIES = ("raster_n", "raster_res", "mpm_n", "mpm_grid", "carve")
# name: (what x is, with the fixed size, full sizes, --quick sizes)
SIZES = {
    "raster_n": ("Gaussians ({0}², C=3)", [10_000, 30_000, 100_000, 300_000, 1_000_000], [1_000, 3_000, 10_000]),
    "raster_res": ("image side, px ({0} Gaussians, C=3)", [128, 256, 512, 1024], [32, 64, 128]),
    "mpm_n": ("particles (n_grid {0})", [10_000, 30_000, 100_000, 300_000, 1_000_000], [1_000, 3_000, 10_000]),
    "mpm_grid": ("n_grid ({0} particles)", [32, 64, 128, 256], [16, 24, 32]),
    "carve": (f"object Gaussians ({CARVE_VIEWS} views, {{0}} px)", [10_000, 30_000, 100_000, 300_000],
              [1_000, 3_000, 10_000]),
}
# the fixed size of each series, full and --quick
FIXED = {"raster_n": (256, 64), "raster_res": (100_000, 2_000), "mpm_n": (64, 16), "mpm_grid": (100_000, 2_000),
         "carve": (128, 64)}


def caches() -> list[dict]:
    """cpu0's caches: level, type, size in bytes and the CPUs sharing each."""
    out = []
    for d in sorted(Path("/sys/devices/system/cpu/cpu0/cache").glob("index*")):
        try:
            size = (d / "size").read_text().strip()
            level, kind = int((d / "level").read_text()), (d / "type").read_text().strip()
        except (OSError, ValueError):
            continue
        scale = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30}.get(size[-1:].upper(), 1)
        shared = d / "shared_cpu_list"
        out.append({"level": level, "type": kind, "size": size,
                    "bytes": int(size.rstrip("KMGkmg")) * scale,
                    "shared_cpu_list": shared.read_text().strip() if shared.exists() else None})
    return out


def raster_bytes(n: int, pixels: int, channels: int, parts: int) -> int:
    """Estimated bytes a forward+backward touches (autograd.py's buffers, 4 bytes a number; not the tile lists)."""
    g = (channels + 3) // 4  # colour groups of 4
    per_gaussian = (2 * (11 + channels)  # means, quats, scales, opacity, colours and their gradients
                    + 2 + 8 + 2 + 2 + 1 + 4 + 1 + 2  # means2d, splats, depth keys, order, radii, rects, counts, bin
                    + 4 * g + parts * (7 + 4 * g))  # grouped colours; the backward's per-thread sums
    per_pixel = 4 * g + channels + 6 + 4 * g + channels + 1  # forward outputs and state; grad4, cotangents
    return 4 * (n * per_gaussian + pixels * per_pixel)


def carve_bytes(n: int, pixels: int, sh_degree: int, parts: int) -> int:
    """G_O (with its interior flag), the gradients and Adam moments of opacity and SH, and the rasterizer's."""
    k = 3 * num_coeffs(sh_degree)
    return 4 * n * (3 + 4 + 3 + 1 + k + 1 + 3 * (1 + k)) + raster_bytes(n, pixels, 3, parts)


def raster_point(n: int, res: int, repeats: int, device: str) -> dict:
    row = bench_cell(n, res, 3, repeats, device)
    parts = WarpLauncher(torch.device(device)).parts(res * res)
    return {**row, "ms": row["forward_backward_ms"], "cpu_ms": row["forward_backward_cpu_ms"], "parallel": parts > 1,
            "working_set_bytes": raster_bytes(n, res * res, 3, parts)}


def mpm_point(n: int, n_grid: int, repeats: int, device: str) -> dict:
    solver = make_solver(n, n_grid, device)
    solver.step(2)  # warm-up (kernel load, graph capture on CUDA); median_ms adds one more
    wall, cpu = median_ms(lambda: solver.step(1), repeats, device)
    return {"n_particles": n, "n_grid": n_grid, "dt": solver.options.dt, "p2g_parts": solver.p2g_parts,
            "ms": wall, "cpu_ms": cpu, "parallel": solver.p2g_parts > 1,
            "load_average_1min": round(os.getloadavg()[0], 2),
            "working_set_bytes": simulation_bytes(n_grid, n, False, solver.p2g_parts)}


def carve_inputs(n: int, res: int, config: DecoupleConfig, device: str, seed: int = 0):
    """G_O of ``n`` Gaussians on and in a ball, the ring's cameras, their renders and the shrunk ball's masks."""
    rng = np.random.default_rng(seed)
    n_surface = n // 4
    i = np.arange(n_surface) + 0.5  # Fibonacci sphere
    phi, theta = np.arccos(1 - 2 * i / n_surface), math.pi * (1 + 5**0.5) * i
    d = np.c_[np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)]
    surface, colors = CARVE_RADIUS * d, 0.5 + 0.4 * d
    inner = rng.normal(size=(n - n_surface, 3))
    inner *= CARVE_RADIUS * rng.random((len(inner), 1)) ** (1 / 3) / np.linalg.norm(inner, axis=1, keepdims=True)
    cell = CARVE_RADIUS * (4 * math.pi / 3 / max(1, len(inner))) ** (1 / 3)  # the interior's spacing
    cloud = isometric_gaussians(surface, colors, inner, cell, config).to(device)
    cameras = ring_cameras(np.zeros(3), 4 * CARVE_RADIUS, *training_poses(CARVE_VIEWS), res, 50.0)
    images, masks = [], []
    with torch.no_grad():
        for cam in cameras:
            img, _, _ = object_module.render_sh(cloud.means, cloud.quats, cloud.scales, cloud.opacities, cloud.sh, cam)
            _, alpha, _ = object_module.render_sh(cloud.means * MASK_SHRINK, cloud.quats, cloud.scales,
                                                  cloud.opacities, cloud.sh, cam)
            images.append(img.clamp(0, 1))
            masks.append(alpha[..., 0] > 0.5)
    return cloud, cameras, images, masks


def carve_point(n: int, res: int, repeats: int, device: str) -> dict:
    config = DecoupleConfig()
    cloud, cameras, images, masks = carve_inputs(n, res, config, device)
    stamps: list[tuple[float, float]] = []
    render = object_module.render_sh

    def stamped(*args, **kwargs):
        if device == "cuda":
            torch.cuda.synchronize()
        stamps.append((time.perf_counter(), time.process_time()))
        return render(*args, **kwargs)

    t0 = time.perf_counter()
    with mock.patch.object(object_module, "render_sh", stamped):
        carve_with_unce(cloud, cameras, images, masks, config, iterations=repeats + 2)
    whole = time.perf_counter() - t0
    steps = [(b[0] - a[0]) * 1e3 for a, b in zip(stamps[1:], stamps[2:])]  # the first step is the warm-up
    cpu = [(b[1] - a[1]) * 1e3 for a, b in zip(stamps[1:], stamps[2:])]
    parts = WarpLauncher(torch.device(device)).parts(res * res)
    return {"gaussians": n, "views": len(cameras), "res": res, "sh_degree": config.sh_degree,
            "mask_fraction": round(float(torch.stack(masks).float().mean()), 3),
            "ms": round(statistics.median(steps), 2), "cpu_ms": round(statistics.median(cpu), 2),
            "carve_call_s": round(whole, 2), "parallel": False,  # torch's Adam and losses: no split to check
            "load_average_1min": round(os.getloadavg()[0], 2),
            "working_set_bytes": carve_bytes(n, res * res, config.sh_degree, parts)}


def fit(xs: list[float], ts: list[float], cache_list: list[dict], working_sets: list[int]) -> dict:
    """The power law, the local slopes and the bend (the module doc)."""
    lx, lt = np.log(xs), np.log(ts)
    b, log_a = np.polyfit(lx, lt, 1)
    residual = lt - (log_a + b * lx)
    r2 = 1 - float(residual @ residual) / max(float(((lt - lt.mean()) ** 2).sum()), 1e-30)
    slopes = [{"from": xs[i], "to": xs[i + 1], "slope": round(float((lt[i + 1] - lt[i]) / (lx[i + 1] - lx[i])), 3)}
              for i in range(len(xs) - 1)]
    data = [c for c in cache_list if c["type"] != "Instruction"]

    def fits_in(nbytes: int) -> str:
        return next((f"L{c['level']}" for c in sorted(data, key=lambda c: c["bytes"]) if nbytes <= c["bytes"]),
                    "memory")

    out = {"a": float(math.exp(log_a)), "b": round(float(b), 3), "r2": round(r2, 4), "local_slopes": slopes,
           "fits_in": [fits_in(w) for w in working_sets]}
    if len(slopes) >= 2:  # the bend: the point where the local slope changes most
        k = max(range(1, len(slopes)), key=lambda i: abs(slopes[i]["slope"] - slopes[i - 1]["slope"]))
        lo, at, hi = working_sets[k - 1], working_sets[k], working_sets[k + 1]
        out["bend"] = {
            "at": xs[k], "slope_before": slopes[k - 1]["slope"], "slope_after": slopes[k]["slope"],
            "working_set_bytes": at, "working_set_mb": round(at / 1e6, 2), "fits_in": fits_in(at),
            "caches_crossed": [f"L{c['level']} {c['type']} {c['size']}" for c in data
                               if min(lo, hi) < c["bytes"] <= max(lo, hi)],
        }
    return out


def starved_points(points: list[dict], threads: int, share: float = 0.65) -> list:
    """The sizes at which the process got less than ``share`` of the cores its launches were split over: process
    CPU time over wall time below ``share × threads``. Measured so because the split itself cannot be seen in the
    timings: the first scaling run's particle series took CPU time = wall time although each of its substeps ran
    P2G, the grid update and G2P on two threads (``docs/decisions.md``, "How cost grows"); a core taken by another
    process looks the same. Points whose work was not split (``parallel`` False) are never named."""
    if threads < 2:
        return []
    return [p["x"] for p in points if p["parallel"] and p["cpu_ms"] < share * threads * p["ms"]]


def run_series(name: str, quick: bool, repeats: int, device: str, cache_list: list[dict]) -> dict:
    label, full, small = SIZES[name]
    fixed = FIXED[name][1 if quick else 0]
    point = {"raster_n": lambda x: raster_point(x, fixed, repeats, device),
             "raster_res": lambda x: raster_point(fixed, x, repeats, device),
             "mpm_n": lambda x: mpm_point(x, fixed, repeats, device),
             "mpm_grid": lambda x: mpm_point(fixed, x, repeats, device),
             "carve": lambda x: carve_point(x, fixed, repeats, device)}[name]
    load_before = os.getloadavg()[0]
    points = []
    for x in small if quick else full:
        points.append({"x": x, **point(x)})
        p = points[-1]
        print(f"  {name} x={x:>9}  {p['ms']:10.2f} ms  (cpu {p['cpu_ms']:.2f} ms, working set "
              f"{p['working_set_bytes'] / 1e6:.2f} MB, load {os.getloadavg()[0]:.2f})", flush=True)
    xs, ts = [p["x"] for p in points], [p["ms"] for p in points]
    starved = starved_points(points, kernel_threads())
    if starved:
        print(f"  {name}: at {', '.join(str(x) for x in starved)} the process ran on fewer cores than its "
              f"{kernel_threads()} threads (CPU time / wall time): another job had the cores, so these points time "
              "the machine's load, not the code", flush=True)
    result = {"starved_sizes": starved, "series": name, "x": label.format(fixed), "fixed": fixed, "sizes": xs, "ms": ts,
              "working_set_bytes": [p["working_set_bytes"] for p in points],
              "load_average_before_after": [round(load_before, 2), round(os.getloadavg()[0], 2)],
              **fit(xs, ts, cache_list, [p["working_set_bytes"] for p in points]), "points": points}
    bend = result.get("bend")
    print(f"{name}: t = {result['a']:.3g}·x^{result['b']}  (r² {result['r2']}); local slopes "
          + ", ".join(f"{s['slope']}" for s in result["local_slopes"])
          + (f"; bend at {bend['at']} (slope {bend['slope_before']} -> {bend['slope_after']}, working set "
             f"{bend['working_set_mb']} MB, {bend['fits_in']}"
             f"{', between them ' + ', '.join(bend['caches_crossed']) if bend['caches_crossed'] else ''})"
             if bend else ""), flush=True)
    return result


def plot(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(3, len(results))
    rows = -(-len(results) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 4 * rows), squeeze=False)
    for ax, r in zip(axes.flat, results):
        xs, ts = np.array(r["sizes"], float), np.array(r["ms"], float)
        ax.loglog(xs, ts, "o", label="measured")
        grid = np.geomspace(xs.min(), xs.max(), 50)
        ax.loglog(grid, r["a"] * grid ** r["b"], "-", label=f"t = {r['a']:.3g}·x^{r['b']}")
        bend = r.get("bend")
        if bend:
            ax.axvline(bend["at"], color="r", alpha=0.4, lw=2,
                       label=f"bend: slope {bend['slope_before']} → {bend['slope_after']} ({bend['fits_in']})")
        for x, t, w in zip(xs, ts, r["working_set_bytes"]):
            ax.annotate(f"{w / 1e6:.3g} MB", (x, t), textcoords="offset points", xytext=(4, -10), fontsize=7)
        ax.set_title(f"{r['series']}: b = {r['b']}, r² = {r['r2']}")
        ax.set_xlabel(r["x"])
        ax.set_ylabel("ms")
        ax.legend(fontsize=7)
        ax.grid(True, which="both", alpha=0.3)
    for ax in list(axes.flat)[len(results):]:
        ax.set_visible(False)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--series", default=",".join(SERIES), help=f"comma-separated, of {','.join(SERIES)}")
    ap.add_argument("--repeats", type=int, default=None, help="timings a point, their median (default 5; --quick 2)")
    ap.add_argument("--quick", action="store_true", help="tiny sizes and 2 repeats: a smoke test")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "scaling.json")
    ap.add_argument("--plot", type=Path, default=Path(__file__).parent / "results" / "scaling.png")
    args = ap.parse_args()
    names = [s.strip() for s in args.series.split(",") if s.strip()]
    if not names or any(s not in SERIES for s in names):
        ap.error(f"--series {args.series}: each of {', '.join(SERIES)}")
    repeats = args.repeats or (2 if args.quick else 5)
    if repeats < 1:
        ap.error("--repeats needs at least 1")
    configure_runtime()
    wp.config.quiet = True
    wp.init()
    log.set_quiet(True)
    cache_list = caches()
    out = {
        "benchmark": "scaling", "quick": args.quick, "device": args.device, "repeats": repeats,
        "timing": f"median of {repeats} after a warm-up; carving: of {repeats} steps after the first",
        "machine": {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                    "python": platform.python_version(), "cpu_count": os.cpu_count(),
                    "cpus_usable": len(os.sched_getaffinity(0)), "DGS_THREADS": os.environ.get("DGS_THREADS"),
                    "kernel_threads": kernel_threads(), "torch_threads": torch.get_num_threads(),
                    "warp": wp.__version__, "torch": torch.__version__, "caches": cache_list},
        "load_average_before": [round(v, 2) for v in os.getloadavg()],
    }
    print("caches: " + ", ".join(f"L{c['level']} {c['type']} {c['size']}" for c in cache_list), flush=True)
    results = out["series"] = []
    for name in names:
        results.append(run_series(name, args.quick, repeats, args.device, cache_list))
    out["load_average_after"] = [round(v, 2) for v in os.getloadavg()]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.out, out)
    plot(results, args.plot)
    print(f"wrote {args.out} and {args.plot} (load average {out['load_average_before'][0]:.2f} -> "
          f"{out['load_average_after'][0]:.2f})")


if __name__ == "__main__":
    main()
