"""``dgs prepare``, ``dgs sfm`` and ``dgs import-ply``."""
from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

from .. import log
from ..configs import load_config_file
from ..devices import add_device_flag
from ..presets import CaptureShape, add_quality_flag, size_for_capture

if TYPE_CHECKING:
    from ..prepare.config import PrepareConfig


def _config_from_args(args) -> PrepareConfig:
    """The replayed --config as saved, else the --quality preset's steps and cap for this capture; flags win."""
    # Here, not at the top: PrepareConfig composes the densification and triangulation configs, whose modules
    # load torch and OpenCV, and building the parser (dgs --help) must not.
    from ..prepare.config import PrepareConfig

    if args.config is not None:
        config = load_config_file(args.config, PrepareConfig, "prepare config")
    else:
        from ..io.load import load_dataset

        size = size_for_capture(CaptureShape.of(load_dataset(args.dataset, args.downscale).cameras), args.quality)
        config = size.prepare_config()
    flags = {name: getattr(args, name, None) for name in ("iterations", "resolution_scale", "seed", "init")}
    if getattr(args, "no_planar", False):
        flags["planar"] = False
    return replace(config, **{name: value for name, value in flags.items() if value is not None})


def _common(p) -> None:
    p.add_argument("--downscale", type=int, default=1, help="dataset downscale factor N (reads images_N/)")
    p.add_argument("--resolution-scale", type=float, help="train at this fraction of the images' resolution")
    p.add_argument("--seed", type=int, help="random seed (default 0)")
    p.add_argument("--config", type=Path, help="a JSON PrepareConfig (as saved in report.json) to replay")
    add_quality_flag(p, "steps and Gaussian cap")
    add_device_flag(p)


def add_parser(sub) -> None:
    p = sub.add_parser(
        "prepare",
        help="train planar 3D Gaussians on a dataset (paper §4.1.1)",
        description="Train a 3DGS scene whose Gaussians lie flat on the surfaces (PGSR-style flattening and "
        "depth-normal losses, exposure compensation, 3DGS densification). Writes WORKSPACE/gaussians/scene.ply "
        "(INRIA layout + normals) and the held-out PSNR/SSIM to WORKSPACE/report.json. Ctrl-C or SIGTERM "
        "(kill, timeout) saves a checkpoint.",
        epilog="example:\n  dgs prepare out/duck out/duck_ws --iterations 3000",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("dataset", type=Path, help="dataset folder (dataset.json, transforms.json or COLMAP)")
    p.add_argument("workspace", type=Path, help="output workspace folder")
    p.add_argument("--iterations", type=int, help="optimisation steps (default: the --quality preset's)")
    p.add_argument("--init", choices=["points", "triangulate", "random"],
                   help="initial Gaussians: dataset points (default; triangulated when the dataset has none), "
                   "triangulate (SIFT matches with the known poses, via pycolmap) or random")
    p.add_argument("--no-planar", action="store_true", help="plain 3DGS: no flattening or depth-normal losses")
    p.add_argument("--resume", action="store_true", help="continue from WORKSPACE/prepare/checkpoint.pt")
    p.add_argument("--accept-poses", action="store_true",
                   help="train even when many views are posed turning on the spot (a degenerate SfM model)")
    _common(p)
    p.set_defaults(func=_run_prepare)

    s = sub.add_parser(
        "sfm",
        help="camera poses and SfM points for a folder of photos (pycolmap), checked before training",
        description="Run structure from motion (SIFT, matching, global SfM by default) on SOURCE (a folder of "
        "photos, or a dataset folder with images/) and write a COLMAP dataset to OUT: images/ (and any images_N/ "
        "beside the source's), sparse/0. Fails if the model has views posed turning on the spot, the signature "
        "of a failed reconstruction that dgs prepare also refuses. Use it when a capture has no poses or when "
        "dgs prepare reports degenerate ones.",
        epilog="example:\n"
        "  dgs sfm ../shared/data/bonsai out/bonsai_sfm && dgs prepare out/bonsai_sfm out/ws --downscale 2",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    s.add_argument("source", type=Path, help="folder of photos, or a dataset folder holding images/")
    s.add_argument("out", type=Path, help="new dataset folder (must not exist)")
    s.add_argument("--mapper", choices=["global", "incremental"], default="global",
                   help="global SfM (GLOMAP, default) or COLMAP's incremental mapper")
    s.add_argument("--camera-model", default="SIMPLE_RADIAL", help="COLMAP camera model shared by all photos")
    s.add_argument("--max-features", type=int, default=8192, help="SIFT features per photo")
    s.add_argument("--seed", type=int, default=0, help="random seed of COLMAP's RANSAC")
    s.set_defaults(func=_run_sfm)

    q = sub.add_parser(
        "import-ply",
        help="set up a prepared workspace from an existing 3DGS PLY",
        description="Use a 3DGS PLY trained elsewhere as the prepared scene of a workspace, optionally "
        "fine-tuning it with the planar losses so that restoration gets flat Gaussians and normals.",
        epilog="example:\n  dgs import-ply point_cloud.ply my_capture out/ws --flatten-iterations 500",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    q.add_argument("ply", type=Path, help="a 3DGS PLY in the INRIA layout")
    q.add_argument("dataset", type=Path, help="the dataset it was trained on")
    q.add_argument("workspace", type=Path, help="output workspace folder")
    q.add_argument("--flatten-iterations", type=int, default=0, help="planar fine-tuning steps (default 0)")
    _common(q)
    q.set_defaults(func=_run_import)


def _print(result) -> None:
    m = result.metrics
    psnr = "n/a" if m["heldout_psnr"] is None else f"{m['heldout_psnr']:.2f} dB"
    log.info(f"wrote {result.scene_ply}: {m['gaussians']} Gaussians, held-out PSNR {psnr}")


def _run_prepare(args) -> int:
    from ..prepare.stage import prepare

    _print(prepare(args.dataset, args.workspace, _config_from_args(args), args.downscale, args.resume,
                   args.accept_poses, device=args.device))
    return 0


def _run_sfm(args) -> int:
    from ..prepare.sfm import SfmConfig, run_sfm

    run_sfm(args.source, args.out, SfmConfig(mapper=args.mapper, camera_model=args.camera_model,
                                            max_features=args.max_features, seed=args.seed))
    return 0


def _run_import(args) -> int:
    from ..prepare.stage import import_ply

    _print(import_ply(args.ply, args.dataset, args.workspace, _config_from_args(args), args.downscale,
                      args.flatten_iterations, device=args.device))
    return 0
