"""``dgs make-scene``: a synthetic decoupling scene with ground truth (thin layer over :func:`make_scene`)."""
from __future__ import annotations

import argparse
from pathlib import Path

from .. import log
from ..synthetic.config import SUPPORTS, SceneConfig

EXAMPLE = """example:
  dgs make-scene out/duck --object duck --support table --views 48 --res 128 --seed 0
  dgs make-scene out/pair --objects duck,teddy --support tray --novel-views 16
  dgs info out/duck --json            # the training cameras; out/duck/gt_object for the GT views

writes images/ masks/ depth/ points3d.ply dataset.json, gt_scene/ gt_object/ (datasets),
gt_geometry/ (object_K.ply, support.ply, meta.json); see README "Benchmark scene format".
"""


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "make-scene",
        help="make a synthetic benchmark scene with ground truth (PyBullet)",
        description="Drop objects from pybullet_data (or your OBJ/URDF) onto a support until at rest, "
        "render training views with PyBullet's CPU TinyRenderer, the same views without the objects, "
        "novel views of the objects alone, and keep the posed meshes (paper §5.3).",
        epilog=EXAMPLE,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("out", type=Path, help="output folder (must be empty, or a previous scene with --overwrite)")
    p.add_argument("--object", default="duck",
                   help="object name (duck, teddy, bunny, soccerball, torus, random_urdfs/NNN) or an .obj/.urdf path")
    p.add_argument("--objects", default=None, help="several objects, comma separated (overrides --object)")
    p.add_argument("--support", default="table", choices=SUPPORTS, help="what the objects rest on")
    p.add_argument("--views", type=int, default=48, help="number of training views")
    p.add_argument("--novel-views", type=int, default=16, help="number of object ground-truth views")
    p.add_argument("--res", type=int, default=128, help="image width and height in pixels")
    p.add_argument("--seed", type=int, default=0, help="seeds the objects' yaw and placement")
    p.add_argument("--object-scale", type=float, default=1.0,
                   help="size multiplier: each object's longest side is 0.2 m times this")
    p.add_argument("--overwrite", action="store_true", help="replace a previous scene in OUT")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..synthetic.scene import make_scene

    objects = args.objects.split(",") if args.objects else [args.object]
    config = SceneConfig(objects=tuple(o.strip() for o in objects), support=args.support, views=args.views,
                         novel_views=args.novel_views, resolution=args.res, seed=args.seed,
                         object_scale=args.object_scale)
    out = make_scene(args.out, config, overwrite=args.overwrite)
    log.info(f"scene written to {out} ({config.views} training views, {config.novel_views} novel views, "
             f"{len(config.objects)} object(s) on a {config.support})")
    return 0
