"""Acceptance figures of the prepare stage (issue 5) and its step time at real size (issue 18), written as JSON.

Duck-on-table benchmark scene: held-out PSNR, median |unbiased depth − GT
depth| over object and support pixels (as a fraction of the scene extent),
the fraction of flat Gaussians (min/max scale < 0.1), and the same model
trained with --no-planar. Optionally the real fox capture.

    .venv/bin/python benchmarks/bench_prepare.py --iterations 3000 [--fox --fox-iterations 3000 --fox-init triangulate]
    .venv/bin/python benchmarks/bench_prepare.py --skip-duck --capture out/bonsai --downscale 2 \\
        [--sizes 50000,200000,500000]

``--capture`` times training steps on a real capture at fixed Gaussian counts
(the SfM points, each repeated with jitter to the count, planar losses on and
SH at full degree from the first timed step, as in a run's second half;
densification off), split into the phases of ``Trainer.train_step``, with the
peak resident memory of the process.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import torch

from decoupled_gaussian.cameras import scene_extent, split_views
from decoupled_gaussian.io.images import load_images
from decoupled_gaussian.io.load import load_dataset
from decoupled_gaussian.io.ply import read_ply
from decoupled_gaussian.prepare.config import PrepareConfig
from decoupled_gaussian.prepare.densify import DensifyConfig
from decoupled_gaussian.prepare.init import cloud_from_points
from decoupled_gaussian.prepare.stage import prepare
from decoupled_gaussian.prepare.train import PHASES, Trainer
from decoupled_gaussian.render.helpers import render_planar
from decoupled_gaussian.runtime import configure_runtime
from decoupled_gaussian.synthetic.config import SceneConfig
from decoupled_gaussian.synthetic.scene import make_scene
from decoupled_gaussian.workspace import Workspace


def depth_error(scene_dir: Path, ply: Path) -> dict:
    """Median depth error on pixels showing the object (mask > 0) or the support surface."""
    ds = load_dataset(scene_dir)
    meta = json.loads((scene_dir / "gt_geometry" / "meta.json").read_text())
    p0, n = np.array(meta["support"]["plane_point"]), np.array(meta["support"]["plane_normal"])
    lo, hi = np.array(meta["objects"][0]["bbox_min"]), np.array(meta["objects"][0]["bbox_max"])
    centre, size = (lo + hi) / 2, float(np.linalg.norm(hi - lo))
    cloud = read_ply(ply)
    errs = []
    for i, cam in enumerate(ds.cameras):
        gt = np.load(scene_dir / "depth" / f"{cam.name}.npy")
        mask = cv2.imread(str(cam.mask_path), cv2.IMREAD_UNCHANGED) > 0
        v, u = np.mgrid[0 : cam.height, 0 : cam.width]
        rays = np.stack([(u + 0.5 - cam.cx) / cam.fx, (v + 0.5 - cam.cy) / cam.fy, np.ones_like(u, float)], -1)
        pts = (rays * gt[..., None]) @ cam.world_to_camera[:3, :3] + cam.center  # camera -> world
        on_support = (np.abs((pts - p0) @ n) < 2e-3) & (np.linalg.norm(pts - centre, axis=-1) < 1.5 * size)
        sel = (gt > 0) & (mask | on_support)
        with torch.no_grad():
            out = render_planar(cloud.means, cloud.quats, cloud.scales, cloud.opacities, torch.zeros(len(cloud), 1),
                                cam)
        errs.append(np.abs(out.depth[..., 0].numpy() - gt)[sel])
    e = np.concatenate(errs)
    extent = scene_extent(ds.cameras)
    return {"median_depth_error": float(np.median(e)), "scene_extent": extent,
            "median_depth_error_fraction": float(np.median(e) / extent), "pixels": int(e.size)}


def step_times(capture: Path, downscale: int, sizes: list[int], steps: int, warmup: int = 3) -> list[dict]:
    """ms per training step at each Gaussian count, split into the trainer's phases."""
    dataset = load_dataset(capture, downscale)
    cams = dataset.cameras
    train, _ = split_views(cams, 8)
    images = load_images([cams[i] for i in train])
    rows = []
    for n in sizes:
        rng = np.random.default_rng(0)
        idx = rng.integers(0, len(dataset.points), n)
        spacing = float(np.median(np.linalg.norm(np.diff(dataset.points[:1000], axis=0), axis=1)))
        points = dataset.points[idx] + rng.normal(0, 0.01 * spacing, (n, 3)).astype(np.float32)
        # the second half of a run: planar losses on and SH at full degree (reached by the warm-up steps)
        config = PrepareConfig(iterations=10 ** 6, normal_from_fraction=0.0, sh_up_every=1).with_dataset_defaults(
            dataset.meta)
        trainer = Trainer(cloud_from_points(points, dataset.point_colors[idx], flat=True), [cams[i] for i in train],
                          images, config, densify=True)
        # accumulate gradients as training does, never edit
        trainer.strategy.config = replace(trainer.strategy.config, start_iter=10 ** 7)
        for _ in range(warmup):
            trainer.train_step()
        trainer.phase_s = dict.fromkeys(PHASES, 0.0)
        t = time.perf_counter()
        for _ in range(steps):
            trainer.train_step()
        wall = time.perf_counter() - t
        row = {"gaussians": n, "width": cams[0].width, "height": cams[0].height, "steps": steps,
               "ms_per_step": 1000 * wall / steps,
               **{f"{p}_ms": 1000 * trainer.phase_s[p] / steps for p in PHASES},
               "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
        print(json.dumps(row), flush=True)
        rows.append(row)
    return rows


def main() -> None:
    configure_runtime()
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/bench_prepare.json"))
    ap.add_argument("--work", type=Path, default=Path("out/bench_prepare"))
    ap.add_argument("--iterations", type=int, default=3000)
    ap.add_argument("--fox", action="store_true")
    ap.add_argument("--fox-iterations", type=int, default=3000)
    ap.add_argument("--fox-init", choices=["points", "triangulate", "random"], default="triangulate",
                    help="fox initialisation (it has no points: 'points' triangulates too, saying so)")
    ap.add_argument("--fox-resolution-scale", type=float, default=1.0)
    ap.add_argument("--fox-max-gaussians", type=int, default=None, help="densification cap (default: DensifyConfig's)")
    ap.add_argument("--fox-opacity-reset-every", type=int, default=None,
                    help="opacity reset period at the 30k-step reference schedule, 0 = never "
                    "(default: DensifyConfig's)")
    ap.add_argument("--skip-duck", action="store_true")
    ap.add_argument("--capture", type=Path, help="a real capture to time training steps on (e.g. a dgs sfm dataset)")
    ap.add_argument("--downscale", type=int, default=2)
    ap.add_argument("--sizes", default="50000,200000,500000", help="Gaussian counts to time")
    ap.add_argument("--steps", type=int, default=10, help="timed steps per size")
    args = ap.parse_args()
    results = {"machine_note": "2-core CPU, possibly shared", "iterations": args.iterations}
    if not args.skip_duck:
        scene = make_scene(args.work / "duck_table",
                           SceneConfig(objects=("duck",), support="table", views=48, resolution=128, seed=0),
                           overwrite=True)
        for name, planar in (("planar", True), ("no_planar", False)):
            t = time.time()
            res = prepare(scene, args.work / f"ws_{name}", PrepareConfig(iterations=args.iterations, planar=planar))
            results[name] = {**res.metrics, "wall_s": time.time() - t, **depth_error(scene, res.scene_ply)}
            print(name, json.dumps(results[name], indent=1), flush=True)
    if args.fox:
        fox = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "fox"
        ws = args.work / "ws_fox"
        cache = ws / "gaussians" / "triangulated.json"
        cache.unlink(missing_ok=True)  # time the triangulation itself, not a cached rerun
        load_start = os.getloadavg()
        t = time.time()
        densify = {"max_gaussians": args.fox_max_gaussians, "reset_every": args.fox_opacity_reset_every}
        config = PrepareConfig(iterations=args.fox_iterations, init=args.fox_init,
                               resolution_scale=args.fox_resolution_scale,
                               densify=DensifyConfig(**{k: v for k, v in densify.items() if v is not None}))
        res = prepare(fox, ws, config, downscale=4)
        results["fox"] = {**res.metrics, "wall_s": time.time() - t, "iterations": args.fox_iterations,
                          "init": args.fox_init, "resolution_scale": args.fox_resolution_scale,
                          "max_gaussians": config.densify.max_gaussians, "reset_every": config.densify.reset_every,
                          "load_average_start": load_start,
                          "train_s": Workspace(ws).read_report()["stages"][-1]["timings"]["train_s"],
                          "load_average_end": os.getloadavg()}
        if cache.exists():
            results["fox"]["triangulate_s"] = json.loads(cache.read_text())["triangulate_s"]
            results["fox"]["triangulated_points"] = json.loads(cache.read_text())["points"]
        print("fox", json.dumps(results["fox"], indent=1), flush=True)
    if args.capture is not None:
        results["capture"] = {"path": str(args.capture), "downscale": args.downscale,
                              "load_average_start": os.getloadavg(),
                              "rows": step_times(args.capture, args.downscale, [int(v) for v in args.sizes.split(",")],
                                                 args.steps),
                              "load_average_end": os.getloadavg()}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
