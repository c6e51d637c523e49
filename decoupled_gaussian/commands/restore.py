"""``dgs decouple``: restore a closed object and a hole-free scene from a segmented workspace (paper §4.2)."""
from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from ..configs import load_config_file
from ..devices import add_device_flag
from ..presets import add_quality_flag, workspace_size
from ..restore.config import DecoupleConfig

EPILOG = """examples:
  dgs decouple out/duck_ws --masks out/duck/masks          # object masks M_O^GT from label maps
  dgs decouple out/duck_ws --object-iterations 500 --no-unce
  dgs decouple out/ws --inpainter lama --lama-checkpoint big-lama.pt
"""

# flag -> DecoupleConfig field for the numeric overrides
_OVERRIDES = {
    "object_iterations": "object_iterations", "scene_iterations": "scene_iterations",
    "poisson_depth": "poisson_depth", "tsdf_resolution": "tsdf_resolution", "seed": "seed",
}


def add_parser(sub) -> None:
    p = sub.add_parser(
        "decouple",
        help="restore the object and the scene after separation (proxy points, joint Poisson fields, UNCE)",
        description="Proxy points by TSDF fusion of unbiased depth, joint Poisson fields for scene and object "
        "with the scene winning conflicts, dense interior points, a scene patch of flattened Gaussians, "
        "object Gaussians carved by UNCE, and the patch texture fitted to inpainted views (paper §4.2). "
        "Reads WORKSPACE/segment/ and writes WORKSPACE/restore/{object.ply, object_interior.npy, scene.ply} "
        "with the intermediate meshes and a report.json entry.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("workspace", type=Path, help="a segmented workspace (dgs segment)")
    p.add_argument("--masks", type=Path, metavar="DIR",
                   help="object masks M_O^GT as label maps per view (default: segment's click masks, else the "
                   "dataset's masks)")
    p.add_argument("--object-iterations", type=int, help="object opacity/SH fine-tuning steps (default: --quality's)")
    p.add_argument("--scene-iterations", type=int, help="scene patch texture fine-tuning steps (default: --quality's)")
    p.add_argument("--poisson-depth", type=int, help="screened Poisson octree depth (default: --quality's)")
    p.add_argument("--tsdf-resolution", type=int, help="TSDF voxels along the object's cube (default: --quality's)")
    p.add_argument("--inpainter", choices=("telea", "lama"), help="2D inpainting (default telea)")
    p.add_argument("--lama-checkpoint", type=Path, metavar="PATH",
                   help="big-lama TorchScript weights for --inpainter lama")
    p.add_argument("--no-proxy", action="store_true", help="ablation: Poisson on object Gaussian centres, not P_O")
    p.add_argument("--no-joint", action="store_true",
                   help="ablation: independent Poisson fields, no conflicts resolved")
    p.add_argument("--no-dense", action="store_true", help="ablation: no dense interior points")
    p.add_argument("--no-unce", action="store_true", help="ablation: no UNCE carving and no opacity pruning")
    p.add_argument("--seed", type=int, help="random seed (default 0)")
    add_device_flag(p)
    p.add_argument("--config", type=Path, help="a JSON DecoupleConfig (as saved in report.json) to replay")
    add_quality_flag(p, "Poisson depth, TSDF resolution, carving and scene steps")
    p.set_defaults(func=_run)


def config_from_args(args, size=None) -> DecoupleConfig:
    """--config as saved, else ``size``'s (the --quality preset's) sizes; flags win over both."""
    if args.config is None:
        config = DecoupleConfig() if size is None else size.decouple_config()
    else:
        config = load_config_file(args.config, DecoupleConfig, "decouple config", run_keys=("test_every", "device"))
    flags = {name: getattr(args, flag) for flag, name in _OVERRIDES.items() if getattr(args, flag) is not None}
    if args.inpainter is not None:
        flags["inpainter"] = args.inpainter
    if args.lama_checkpoint is not None:
        flags["lama_checkpoint"] = str(args.lama_checkpoint)
        if args.inpainter is None:
            flags["inpainter"] = "lama"
    for name in ("proxy", "joint", "dense", "unce"):
        if getattr(args, f"no_{name}"):
            flags[name] = False
    return replace(config, **flags)


def _run(args) -> int:
    from ..restore.stage import decouple_workspace

    decouple_workspace(args.workspace, config_from_args(args, workspace_size(args.workspace, args.quality)),
                       args.masks, args.device)
    return 0
