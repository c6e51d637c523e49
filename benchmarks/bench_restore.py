"""Acceptance figures of the decouple stage (issue 7) on a benchmark scene, written as JSON.

Runs ``decouple`` on a prepared and segmented workspace of a benchmark scene
(``dgs make-scene`` → ``dgs prepare`` → ``dgs segment``) with the scene's label
maps as M_O^GT, then measures against the scene's ground truth:

* scene: PSNR inside the 21×21-dilated object mask on the training views
  against ``gt_scene``, for the restored scene, (a) raw S with its hole and
  (b) raw S fine-tuned on the inpainted views with no patch geometry;
* scene geometry: Chamfer distance between the patch Gaussian centres and the
  GT support surface inside the hole (the GT object's footprint on the support
  plane), in units of the object's height;
* object: novel-view PSNR against ``gt_object`` (black background) for G_O
  and for the raw segmented O; Chamfer distance of the Gaussian centres to the
  GT object mesh, both directions, for both (``centres_to_solid`` counts a
  centre inside the GT mesh as distance 0, so the dense interior is not
  penalised for being inside);
* time of each step (report.json).

``--carving-ab STEPS`` first carves STEPS steps dense (``carve_visibility_every=0``: every step renders all
of G_O) and STEPS steps with the hold-out (as configured, or every 300 steps when it is off), on the same
inputs in the same process, then the real carving: the comparison's times come from the same load on a shared
machine. The JSON's ``carving_ab`` holds the three runs, the stage's time without the two short ones, and an
estimate of the dense stage's (its per-step cost over the first STEPS steps, for every step). The stage's own
``object_carving`` timing holds all three.

    .venv/bin/python benchmarks/bench_restore.py --scene out/duck_table --workspace out/duck_ws \\
        [--set KEY=JSON ...] [--object-iterations N] [--scene-iterations N] \\
        [--carving-ab STEPS] [--out benchmarks/results/bench_restore.json]
"""
from __future__ import annotations

import argparse
import json
import platform
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from decoupled_gaussian import log
from decoupled_gaussian.bench.metrics import chamfer, masked_psnr, object_chamfer, sample_mesh, support_under
from decoupled_gaussian.bench.metrics import render_rgb as render
from decoupled_gaussian.io.images import load_image, load_mask
from decoupled_gaussian.io.load import load_dataset
from decoupled_gaussian.io.ply import read_ply
from decoupled_gaussian.render.losses import psnr
from decoupled_gaussian.restore import decouple as decouple_module
from decoupled_gaussian.restore.config import DecoupleConfig
from decoupled_gaussian.restore.inpaint import dilate_mask, make_inpainter
from decoupled_gaussian.restore.scene_texture import fine_tune_patch, inpaint_views
from decoupled_gaussian.restore.stage import decouple_workspace
from decoupled_gaussian.runtime import configure_runtime
from decoupled_gaussian.workspace import Workspace


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", type=Path, required=True, help="the benchmark scene folder (dgs make-scene)")
    ap.add_argument("--workspace", type=Path, required=True, help="its prepared and segmented workspace")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=JSON",
                    help="a decouple config key, e.g. silhouette_offset_fraction=0.375 (repeatable)")
    ap.add_argument("--object-iterations", type=int, default=None)
    ap.add_argument("--scene-iterations", type=int, default=None)
    ap.add_argument("--baseline-iterations", type=int, default=None,
                    help="inpaint-only baseline steps (default: scene's)")
    ap.add_argument("--skip-run", action="store_true", help="measure the existing restore/ outputs")
    ap.add_argument("--carving-ab", type=int, default=0, metavar="STEPS",
                    help="first carve STEPS steps dense (no visibility hold-out) and with the hold-out, in the "
                         "same run (module doc)")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/bench_restore.json"))
    args = ap.parse_args()
    log.set_quiet(True)
    configure_runtime()  # one torch thread, as the CLI (runtime.configure_runtime)
    config = DecoupleConfig.from_json({k: json.loads(v) for k, v in (s.split("=", 1) for s in args.set)})
    steps = {"object_iterations": args.object_iterations, "scene_iterations": args.scene_iterations}
    config = replace(config, **{k: v for k, v in steps.items() if v is not None})

    ab = {}
    if args.carving_ab:
        carve = decouple_module.carve_with_unce

        def both(cloud, cameras, images, masks, cfg, *a, **k):
            held = cfg if cfg.carve_visibility_every else replace(cfg, carve_visibility_every=300)
            runs = (("dense", replace(cfg, carve_visibility_every=0), args.carving_ab),
                    ("held_out", held, args.carving_ab), ("held_out_full", held, None))
            for name, c, steps in runs:
                t = time.time()
                res = carve(cloud, cameras, images, masks, c, *a, iterations=steps, **k)
                ab[name] = {"carving_s": time.time() - t, "steps": res.steps, "gaussians": len(res.cloud),
                            "pruned": res.pruned, "held_out_at_end": res.held_out, "final_train_psnr": res.final_psnr}
            return res

        decouple_module.carve_with_unce = both
    t0 = time.time()
    if not args.skip_run:
        decouple_workspace(args.workspace, config, args.scene / "masks")
    wall = time.time() - t0
    if args.carving_ab:
        decouple_module.carve_with_unce = carve
    entry = [s for s in Workspace(args.workspace).read_report()["stages"] if s["stage"] == "decouple"][-1]
    rdir = args.workspace / "restore"
    restored, patch = read_ply(rdir / "scene.ply"), read_ply(rdir / "patch.ply")
    g_o = read_ply(rdir / "object.ply")
    raw_s = read_ply(args.workspace / "segment" / "scene.ply")
    raw_o = read_ply(args.workspace / "segment" / "object.ply")
    for c in (raw_s, raw_o):
        c.extras.clear()
    meta = json.loads((args.scene / "gt_geometry" / "meta.json").read_text())
    height = float(meta["objects"][0]["height"])

    # --- scene: training views against gt_scene inside the dilated object masks
    ws = Workspace(args.workspace)
    cams = ws.cameras("train", entry["config"].get("test_every", 8))
    bg = ws.background()  # what the scene was trained over (white sky here)
    gt_scene = {c.name: c for c in load_dataset(args.scene / "gt_scene").cameras}
    truths = [torch.from_numpy(load_image(replace(c, image_path=gt_scene[c.name].image_path))) for c in cams]
    labels = [load_mask(replace(c, mask_path=args.scene / "masks" / f"{c.name}.png")) for c in cams]
    obj_label = int(meta["objects"][0]["label"])
    obj_masks = [lab == obj_label for lab in labels]
    regions = [torch.from_numpy(dilate_mask(m, config.inpaint_dilation)) for m in obj_masks]
    images = [torch.from_numpy(load_image(c)) for c in cams]
    t = time.time()
    targets = inpaint_views(images, obj_masks, make_inpainter(config.inpainter), config.inpaint_dilation)
    baseline = fine_tune_patch(raw_s, None, cams, targets, config,
                               iterations=args.baseline_iterations or config.scene_iterations,
                               background=bg, description="inpaint-only baseline")
    baseline_s = time.time() - t
    scene_psnr = {"restored": masked_psnr(restored, cams, truths, regions, bg),
                  "raw_with_hole": masked_psnr(raw_s, cams, truths, regions, bg),
                  "inpaint_only": masked_psnr(baseline, cams, truths, regions, bg)}

    # --- scene geometry: patch centres vs GT support inside the hole (the object's footprint)
    up = -np.asarray(meta["gravity"], np.float64)
    p0, n0 = np.asarray(meta["support"]["plane_point"]), np.asarray(meta["support"]["plane_normal"])
    lo, hi = np.asarray(meta["objects"][0]["bbox_min"]), np.asarray(meta["objects"][0]["bbox_max"])
    assert np.allclose(up, [0, 0, 1]), "the footprint test assumes z up (benchmark scenes are)"
    # the GT surface in the hole: rays straight down onto the support mesh over the object's footprint
    sup = support_under(args.scene / "gt_geometry" / meta["support"]["mesh"], lo, hi)

    def foot(p):  # z is up here
        return ((p[:, :2] >= lo[:2]) & (p[:, :2] <= hi[:2])).all(1)

    pc = patch.means.numpy().astype(np.float64)
    pin = pc[foot(pc)]
    geo = chamfer(pin, sup) if len(pin) else None
    scene_geometry = {"patch_gaussians_in_hole": int(len(pin)), "gt_surface_samples": int(len(sup)),
                      "chamfer": geo, "chamfer_over_height": geo["mean"] / height if geo else None,
                      "patch_height_above_plane": {"median": float(np.median((pin - p0) @ n0)) if len(pin) else None}}

    # --- object: novel views and geometry
    gt_obj = load_dataset(args.scene / "gt_object")
    ocams = gt_obj.cameras
    otruth = [torch.from_numpy(load_image(c)) for c in ocams]
    black = torch.zeros(3)
    o_psnr = {name: float(np.mean([psnr(render(c, cam, black), t) for cam, t in zip(ocams, otruth)]))
              for name, c in (("restored", g_o), ("raw", raw_o))}
    mesh, osamples = sample_mesh(args.scene / "gt_geometry" / meta["objects"][0]["mesh"], 100_000)
    surface_only = g_o.subset(g_o.extras["interior"] < 0.5) if "interior" in g_o.extras else g_o
    o_geo = {"restored": object_chamfer(g_o.means.numpy(), mesh, osamples, height),
             "restored_surface_only": object_chamfer(surface_only.means.numpy(), mesh, osamples, height),
             "raw": object_chamfer(raw_o.means.numpy(), mesh, osamples, height)}

    if ab:
        extra = ab["dense"]["carving_s"] + ab["held_out"]["carving_s"]
        ab["decouple_s"] = wall - extra  # the stage as configured, without the two short comparison runs
        ab["dense_over_held_out_per_step"] = ab["dense"]["carving_s"] / ab["held_out"]["carving_s"]
        # the dense stage's time if its per-step cost over the first steps held for the whole run (an estimate)
        ab["decouple_s_dense_estimate"] = (ab["decouple_s"] - ab["held_out_full"]["carving_s"]
                                           + ab["dense"]["carving_s"] * config.object_iterations / args.carving_ab)
    out = {
        "benchmark": "decouple stage acceptance (issue 7)", "scene": str(args.scene), "workspace": str(args.workspace),
        "machine": platform.platform(), "processor": platform.processor(), "device": "cpu",
        "config": entry["config"], "timings": entry["timings"], "stage_wall_s": wall, "baseline_s": baseline_s,
        "counts": {k: entry["metrics"][k] for k in ("proxy_points", "dense_points", "object_gaussians_initial",
                                                    "object_gaussians", "patch_gaussians", "interior_points_kept")},
        "conflicts": entry["metrics"]["conflicts"],
        "scene_psnr_in_dilated_mask": scene_psnr,
        "scene_beats_both": scene_psnr["restored"] > max(scene_psnr["raw_with_hole"], scene_psnr["inpaint_only"]),
        "scene_geometry": scene_geometry,
        "scene_chamfer_ok": bool(scene_geometry["chamfer_over_height"] is not None
                                 and scene_geometry["chamfer_over_height"] <= 0.02),
        "object_novel_psnr": o_psnr, "object_psnr_beats_raw": o_psnr["restored"] > o_psnr["raw"],
        "object_chamfer": o_geo, "carving_ab": ab or None,
        "object_chamfer_ratio_solid": o_geo["restored"]["chamfer_solid"] / o_geo["raw"]["chamfer_solid"],
        "object_chamfer_ratio_surface": o_geo["restored"]["chamfer_surface"] / o_geo["raw"]["chamfer_surface"],
        "object_chamfer_ratio_surface_only": (o_geo["restored_surface_only"]["chamfer_surface"]
                                              / o_geo["raw"]["chamfer_surface"]),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
