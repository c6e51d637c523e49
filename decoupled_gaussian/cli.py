"""The ``dgs`` command: a thin layer over the library's stage functions.

Each subcommand module exposes ``add_parser(subparsers)`` that registers its
parser with ``func=run``. A :class:`UserError` becomes a one-line message and
exit code 2; anything else is a bug and keeps its traceback.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import importlib
import json
import signal
import sys
import threading
from pathlib import Path

from . import log
from .commands.simulate import add_metres_per_unit_flag
from .devices import add_device_flag
from .errors import UserError
from .presets import (
    CaptureShape,
    add_quality_flag,
    estimate_stage_s,
    format_plan,
    read_size_overrides,
    size_for_capture,
)
from .runtime import configure_runtime

EPILOG = """examples:
  dgs make-scene out/duck --object duck --support table   # a benchmark scene with ground truth
  dgs info out/duck                                       # what is in a dataset or a PLY
  dgs demo                                                # the whole pipeline on the default scene
"""


def _add_info(sub) -> None:
    p = sub.add_parser(
        "info",
        help="summarise a 3DGS PLY or a dataset",
        description="Summarise a 3DGS PLY (count, SH degree, bbox, opacity/scale statistics, extra fields) "
        "or a dataset (our dataset.json folder, transforms.json, or a COLMAP model: camera count, "
        "resolution, intrinsics, masks).",
        epilog="example:\n  dgs info ../shared/data/fox --downscale 4 --json",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("path", type=Path, help="a .ply file, a dataset folder, or a dataset.json/transforms.json file")
    p.add_argument("--json", action="store_true", help="print the summary as JSON (datasets include every camera)")
    p.add_argument("--downscale", type=int, default=1,
                   help="dataset downscale factor N (reads images_N/, divides intrinsics)")
    p.add_argument("--skip-missing", action="store_true",
                   help="drop frames whose image file is missing instead of failing")
    p.set_defaults(func=_run_info)


def _run_info(args) -> int:
    from .info import format_summary, summarize_cloud, summarize_dataset

    if args.path.suffix.lower() == ".ply":
        from .io.ply import read_ply

        summary = summarize_cloud(read_ply(args.path), args.path)
    else:
        from .io.load import load_dataset

        summary = summarize_dataset(load_dataset(args.path, args.downscale, args.skip_missing), args.downscale)
    print(json.dumps(summary, indent=2) if args.json else format_summary(summary))
    return 0


def _add_demo(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="run the whole pipeline on the built-in duck-on-a-table scene",
        description="Generate the default scene (a duck resting on a table, PyBullet), then prepare, segment "
        "from one click on the duck, decouple, and simulate the duck knocked off the table with an orbiting "
        "camera. Writes OUT/demo.mp4, OUT/contact_sheet.png and OUT/report.json; finished stages are reused "
        "on a rerun (--force redoes them).",
        epilog="example:\n  dgs demo out/demo",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("out", nargs="?", type=Path, default=Path("out/demo"), help="output folder (default out/demo)")
    p.add_argument("--force", action="store_true", help="redo finished stages")
    p.add_argument("--tiny", action="store_true", help="a seconds-scale smoke run (tiny images, few iterations)")
    p.add_argument("--resolution", type=int, metavar="PX",
                   help="image width and height of the generated scene (default 64; the stages keep their sizes)")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    add_device_flag(p)
    p.set_defaults(func=_run_demo)

    r = sub.add_parser(
        "run",
        help="the whole pipeline on your capture, from your click(s)",
        description="prepare → segment (GrabCut from your click, SAM-free) → decouple → simulate on a dataset "
        "(COLMAP, transforms.json or our dataset.json), with the sim area and gravity derived from the scene. "
        "VIEW is a view index or camera name; X,Y are pixels of the training images (after --downscale). "
        "Writes OUT/demo.mp4, OUT/contact_sheet.png, OUT/report.json and the stage outputs in OUT/workspace.",
        epilog="example:\n  dgs run ../shared/data/fox out/fox --downscale 4 --click 0:225,195 --up 0,0,1  # the snout",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    r.add_argument("dataset", type=Path, help="dataset folder or transforms.json")
    r.add_argument("out", type=Path, help="output folder")
    r.add_argument("--click", required=True, action="append", metavar="VIEW:X,Y",
                   help="a pixel on the object (repeatable: several clicks, in one or more views)")
    r.add_argument("--click-negative", action="append", default=[], metavar="VIEW:X,Y",
                   help="a pixel that is not the object (repeatable)")
    r.add_argument("--config", type=Path, help="simulation config JSON (default: a kick off the support)")
    r.add_argument("--up", metavar="X,Y,Z", help="world up; needed when the support is not the floor (a wall)")
    add_metres_per_unit_flag(r)
    add_quality_flag(r, "every stage's steps, grids and video")
    r.add_argument("--settings", type=Path, metavar="FILE",
                   help="single stage sizes JSON over the preset, e.g. {\"prepare_iterations\": 3000, "
                   "\"object_iterations\": 1000} (keys: the 'size' block of OUT/report.json)")
    r.add_argument("--plan-only", action="store_true", help="print the plan and estimated times, run nothing")
    r.add_argument("--accept-poses", action="store_true",
                   help="train even when many views are posed turning on the spot (a degenerate SfM model)")
    r.add_argument("--downscale", type=int, default=1, help="dataset downscale factor N (reads images_N/)")
    r.add_argument("--force", action="store_true", help="redo finished stages")
    r.add_argument("--seed", type=int, default=0, help="random seed")
    add_device_flag(r)
    r.set_defaults(func=_run_capture)


def _run_demo(args) -> int:
    from .demo import RunSize, format_summary, run_demo

    size = RunSize.tiny() if args.tiny else RunSize()
    if args.resolution is not None:
        if args.resolution < 16:
            raise UserError(f"--resolution {args.resolution}: the scene needs at least 16 px")
        size = dataclasses.replace(size, resolution=args.resolution)
    summary = run_demo(args.out, size, args.force, args.seed, args.device)
    print(format_summary(summary))
    return 0


def _run_capture(args) -> int:
    from .demo import format_summary, run_capture
    from .io.load import load_dataset
    from .segment.select import parse_click
    from .simulate.config import load_config
    from .simulate.stage import check_metres_per_unit_flag
    from .support import parse_up

    sim = None
    if args.config is not None:
        check_metres_per_unit_flag(load_config(args.config), args.metres_per_unit)  # before hours of training
        sim = json.loads(args.config.read_text())
    up = parse_up(args.up) if args.up else None
    overrides = {} if args.settings is None else read_size_overrides(args.settings)  # before the capture is read
    cameras = load_dataset(args.dataset, args.downscale).cameras  # what the clicks refer to (dgs run trains at scale 1)
    picked = ([parse_click(c, cameras) for c in args.click],
              [parse_click(c, cameras, "--click-negative") for c in args.click_negative])  # checked before training
    shape = CaptureShape.of(cameras)
    size = dataclasses.replace(size_for_capture(shape, args.quality), **overrides)
    estimate = estimate_stage_s(size, shape)
    log.info(format_plan(size, shape, args.quality, estimate))
    if args.plan_only:
        return 0

    summary = run_capture(args.dataset, args.out, lambda ws: picked, up, sim, args.downscale, size, args.force,
                          args.seed, estimate=estimate, accept_poses=args.accept_poses,
                          metres_per_unit=args.metres_per_unit, device=args.device)
    print(format_summary(summary))
    return 0


# The modules of commands/ that register their subcommands with ``add_parser(subparsers)``, in help order.
SUBCOMMAND_MODULES: list[str] = [
    "decoupled_gaussian.commands.prepare",
    "decoupled_gaussian.commands.make_scene",
    "decoupled_gaussian.commands.segment",
    "decoupled_gaussian.commands.simulate",
    "decoupled_gaussian.commands.restore",
    "decoupled_gaussian.commands.view",
    "decoupled_gaussian.commands.bench",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dgs",
        description="DecoupledGaussian: separate an object from the surface it rests on in a 3D Gaussian "
        "Splatting scene, restore both, and simulate the object with MLS-MPM.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bars or info messages")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    _add_info(sub)
    _add_demo(sub)
    for name in SUBCOMMAND_MODULES:
        importlib.import_module(name).add_parser(sub)
    return parser


def check_device(device: str | None) -> None:
    """A device that is not cpu/cuda[:N], or CUDA asked for on a machine without it, is a user mistake, not a
    traceback from torch (:func:`.devices.parse_device`)."""
    if device is not None:
        from .devices import parse_device

        parse_device(device)


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where Ctrl-C's KeyboardInterrupt would be.

    ``kill``, ``timeout`` and cluster schedulers stop a job with SIGTERM; raising it as an interrupt lets every
    stage's Ctrl-C handling run (prepare saves its checkpoint) instead of the process dying with its progress.
    """


def _raise_terminated(signum, frame) -> None:
    raise Terminated


@contextlib.contextmanager
def sigterm_as_interrupt():
    """SIGTERM raises :class:`Terminated` inside the block (Python sets signal handlers in the main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    log.set_quiet(args.quiet)
    configure_runtime()
    try:
        with sigterm_as_interrupt():
            check_device(getattr(args, "device", None))
            return int(args.func(args) or 0)
    except UserError as e:
        log.error(str(e))
        return 2
    except Terminated:
        log.console.print("terminated")
        return 128 + signal.SIGTERM
    except KeyboardInterrupt:
        log.console.print("interrupted")
        return 128 + signal.SIGINT


if __name__ == "__main__":
    sys.exit(main())
