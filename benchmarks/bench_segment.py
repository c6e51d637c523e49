"""Segment-stage acceptance figures on a benchmark scene (issue 6), written as JSON.

Needs a scene from ``dgs make-scene`` and a workspace prepared on it
(``dgs prepare SCENE WS``). Two runs, each on a copy of the workspace:

* ``masks``: the scene's own label maps. 3D selection precision/recall against
  the Gaussians whose centre has signed distance ≤ 2% of the object height to
  the GT mesh (Open3D ray casting); projected-mask IoU against the GT masks on
  the held-out views; support-normal angle to the GT plane normal.
* ``click``: no masks, one click on the object in view 0 (its most interior
  GT-mask pixel, where a user would click); projected-mask IoU on all views.

    .venv/bin/python benchmarks/bench_segment.py out/duck out/duck_ws [--out benchmarks/results/bench_segment.json]
"""
from __future__ import annotations

import argparse
import json
import math
import shutil
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from decoupled_gaussian import log
from decoupled_gaussian.bench.metrics import gt_object_gaussians
from decoupled_gaussian.cameras import split_views
from decoupled_gaussian.io.images import load_mask
from decoupled_gaussian.io.load import load_dataset
from decoupled_gaussian.io.ply import read_ply
from decoupled_gaussian.segment.config import SegmentConfig
from decoupled_gaussian.segment.masks import ClickGrabCut, MaskDir
from decoupled_gaussian.segment.stage import auto_click, iou, segment
from decoupled_gaussian.workspace import Workspace


def copy_workspace(src: Path, dst: Path) -> Path:
    if dst.exists():
        shutil.rmtree(dst)
    (dst / "gaussians").mkdir(parents=True)
    shutil.copy(src / "workspace.json", dst / "workspace.json")
    shutil.copy(src / "gaussians" / "scene.ply", dst / "gaussians" / "scene.ply")
    return dst


def projected_ious(ws: Path, cameras, gt_masks, views) -> list[float]:
    out = []
    for i in views:
        m = cv2.imread(str(Workspace(ws).segment.masks / f"{cameras[i].name}.png"), cv2.IMREAD_UNCHANGED) > 0
        out.append(iou(m, gt_masks[i]))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene", type=Path)
    ap.add_argument("workspace", type=Path)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/bench_segment.json"))
    ap.add_argument("--runs", type=Path, default=Path("runs/bench_segment"))
    ap.add_argument("--iterations", type=int, default=SegmentConfig.feature_iterations)
    ap.add_argument("--only", choices=["masks", "click"])
    args = ap.parse_args()
    log.set_quiet(True)

    meta = json.loads((args.scene / "gt_geometry" / "meta.json").read_text())
    obj_meta = meta["objects"][0]
    cameras = Workspace(args.workspace).cameras()
    gt_masks = [load_mask_at(c, m) for c, m in zip(cameras, load_dataset(args.scene).cameras)]
    _, heldout = split_views(cameras, SegmentConfig.test_every)
    cfg = SegmentConfig(feature_iterations=args.iterations)
    results = {"scene": str(args.scene), "workspace": str(args.workspace), "config": cfg.to_json()}

    if args.only in (None, "masks"):
        ws = copy_workspace(args.workspace, args.runs / "masks")
        t0 = time.time()
        r = segment(ws, MaskDir(args.scene / "masks"), cfg, cameras=cameras)
        full = read_ply(Workspace(ws).segment.features_ply).means.numpy()
        selected = np.zeros(len(full), bool)
        picked = {tuple(p) for p in read_ply(Workspace(ws).segment.object_ply).means.numpy().tolist()}
        selected[[i for i, p in enumerate(full.tolist()) if tuple(p) in picked]] = True
        truth = gt_object_gaussians(full, args.scene / "gt_geometry" / obj_meta["mesh"], obj_meta["height"])
        tp = float((selected & truth).sum())
        gt_n = np.asarray(meta["support"]["plane_normal"], float)
        angle = math.degrees(math.acos(min(1.0, abs(float(np.dot(r.support.normal, gt_n))))))
        ious = projected_ious(ws, cameras, gt_masks, heldout)
        results["masks"] = {
            "precision": tp / max(selected.sum(), 1), "recall": tp / max(truth.sum(), 1),
            "selected": int(selected.sum()), "gt_gaussians": int(truth.sum()), "gaussians": len(full),
            "heldout_views": heldout, "heldout_mask_iou": ious, "mean_heldout_mask_iou": float(np.mean(ious)),
            "support_normal": r.support.normal.tolist(), "support_normal_error_deg": angle,
            "gravity": r.support.gravity.tolist(), "seconds": time.time() - t0,
            "click": [[c.view, c.x, c.y] for c in r.clicks],
        }
        print(json.dumps(results["masks"], indent=1))

    if args.only in (None, "click"):
        ws = copy_workspace(args.workspace, args.runs / "click")
        click = auto_click([m.astype(np.int64) for m in gt_masks], [0])
        t0 = time.time()
        click_masks = Workspace(ws).segment.click_masks
        r = segment(ws, ClickGrabCut([click], out_dir=click_masks), cfg, [click], cameras=cameras)
        ious = projected_ious(ws, cameras, gt_masks, range(len(cameras)))
        label_ious = [iou(cv2.imread(str(click_masks / f"{c.name}.png"), cv2.IMREAD_UNCHANGED) > 0, g)
                      for c, g in zip(cameras, gt_masks)]
        results["click"] = {"click": [click.view, click.x, click.y], "mask_iou": ious,
                            "mean_mask_iou": float(np.mean(ious)), "grabcut_label_mean_iou": float(np.mean(label_ious)),
                            "object_gaussians": r.metrics["object_gaussians"], "seconds": time.time() - t0}
        print(json.dumps({k: v for k, v in results["click"].items() if k != "mask_iou"}, indent=1))

    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1) + "\n")


def load_mask_at(cam, source_cam) -> np.ndarray:
    """The scene's GT label mask (object label > 0) at the workspace camera's resolution."""
    return load_mask(replace(cam, mask_path=source_cam.mask_path)) > 0


if __name__ == "__main__":
    main()
