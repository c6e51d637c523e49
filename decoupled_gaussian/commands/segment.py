"""``dgs segment``: pick the object in a prepared workspace and find its support plane."""
from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from .. import log
from ..configs import load_config_file
from ..devices import add_device_flag
from ..errors import UserError
from ..presets import add_quality_flag, workspace_size
from ..segment.config import SegmentConfig

EPILOG = """examples:
  dgs segment out/duck_ws --masks out/duck/masks                 # label maps shipped with the scene
  dgs segment out/duck_ws --click 0:64,70                        # SAM-free: GrabCut from one click
  dgs segment out/fox_ws --click 0:130,260 --up 0,0,1            # wall-mounted: gravity is not the wall normal
  dgs segment out/ws --sam2-checkpoint sam2.1_hiera_tiny.pt \
--sam2-config configs/sam2.1/sam2.1_hiera_t.yaml --click 0:64,70
"""


def add_parser(sub) -> None:
    p = sub.add_parser(
        "segment",
        help="separate the clicked object from the scene and find its support plane (paper §4.1.2)",
        description="Train per-Gaussian affinity features on multi-view label maps (from --masks, from clicks "
        "with GrabCut, or from SAM2), select the object Gaussians by the feature under the click, remove "
        "outliers, and fit the support plane by RANSAC. Writes WORKSPACE/segment/{object,scene,features}.ply, "
        "masks/, support.json and a report.json entry. VIEW is a view index or camera name; X,Y are pixels "
        "of the workspace's training resolution.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("workspace", type=Path, help="a prepared workspace (dgs prepare)")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--masks", type=Path, metavar="DIR", help="label-map images per view (<image stem>.png)")
    src.add_argument("--sam2-checkpoint", type=Path, metavar="PATH", help="SAM2 weights (needs the sam2 package)")
    p.add_argument("--sam2-config", metavar="NAME", help="SAM2 model config name, with --sam2-checkpoint")
    p.add_argument("--click", action="append", default=[], metavar="VIEW:X,Y",
                   help="a pixel on the object (repeatable); alone it makes masks with GrabCut")
    p.add_argument("--click-negative", action="append", default=[], metavar="VIEW:X,Y",
                   help="a pixel that is not the object (repeatable)")
    p.add_argument("--up", metavar="X,Y,Z", help="world up direction; overrides gravity from the support normal")
    p.add_argument("--tau", type=float, help="cosine similarity threshold of the selection (default 0.5)")
    p.add_argument("--iterations", type=int, help="affinity feature training steps (default: --quality's)")
    p.add_argument("--seed", type=int, help="random seed (default 0)")
    add_device_flag(p)
    p.add_argument("--config", type=Path, help="a JSON SegmentConfig (as saved in report.json) to replay")
    add_quality_flag(p, "affinity feature steps")
    p.set_defaults(func=_run)


def _config(args) -> SegmentConfig:
    if args.config is None:
        size = workspace_size(args.workspace, args.quality)
        config = SegmentConfig() if size is None else size.segment_config()
    else:
        config = load_config_file(args.config, SegmentConfig, "segment config")
    flags = (("tau", "tau"), ("iterations", "feature_iterations"), ("seed", "seed"))
    return replace(config, **{name: getattr(args, flag) for flag, name in flags if getattr(args, flag) is not None})


def _run(args) -> int:
    from ..segment.masks import ClickGrabCut, MaskDir, Sam2Video
    from ..segment.select import parse_click
    from ..segment.stage import segment
    from ..support import parse_up
    from ..workspace import Workspace

    config = _config(args)
    ws = Workspace(args.workspace)
    cameras = ws.cameras()
    clicks = [parse_click(c, cameras) for c in args.click]
    negatives = [parse_click(c, cameras, "--click-negative") for c in args.click_negative]
    up = parse_up(args.up) if args.up is not None else None
    if args.sam2_checkpoint is not None or args.sam2_config is not None:
        if args.sam2_checkpoint is None or args.sam2_config is None:
            raise UserError("--sam2-checkpoint and --sam2-config go together")
        if not clicks:
            raise UserError("--sam2-checkpoint needs at least one --click to prompt SAM2")
        source = Sam2Video(args.sam2_checkpoint, args.sam2_config, clicks, negatives, args.device)
    elif args.masks is not None:
        source = MaskDir(args.masks)
    elif clicks:
        source = ClickGrabCut(clicks, negatives, ws.segment.click_masks)
    else:
        raise UserError("give --masks DIR, --click VIEW:X,Y or --sam2-checkpoint PATH")
    result = segment(args.workspace, source, config, clicks, negatives, up, args.device, cameras)
    m = result.metrics
    log.info(f"object: {m['object_gaussians']} of {m['gaussians']} Gaussians -> {result.object_ply}; "
             f"support normal {[round(v, 3) for v in m['plane_normal']]}, "
             f"gravity {[round(v, 3) for v in m['gravity']]}")
    return 0
