"""The prepare stage as one function: dataset in, planar Gaussians in a workspace out.

Writes the workspace's :class:`~decoupled_gaussian.workspace.PrepareFiles` (which
dataset, the planar Gaussians with voted normals, a checkpoint while
interrupted) and a ``prepare`` entry in ``report.json`` with the config,
timings, held-out PSNR/SSIM and Gaussian counts, all when the run completes
(:func:`publish_prepared`): an interrupted rerun leaves the previous preparation.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass, replace
from pathlib import Path

import torch

from .. import log
from ..cameras import scaled_cameras, split_views
from ..errors import UserError
from ..gaussians import GaussianCloud
from ..io.atomic import atomic_write, remove_path
from ..io.dataset import Dataset
from ..io.images import load_images
from ..io.load import load_dataset
from ..io.ply import read_ply, write_ply
from ..io.poses import check_pose_layout
from ..normals import voted_normals
from ..workspace import Workspace
from .config import PrepareConfig
from .train import Trainer, evaluate, initial_cloud, run_training


@dataclass
class PrepareResult:
    scene_ply: Path
    metrics: dict


def _finish(ws: Workspace, trainer: Trainer, cameras, images, test, config: PrepareConfig, timings: dict,
            stage: str, source: tuple[Path, int], extra_metrics: dict) -> PrepareResult:
    """Normals, held-out metrics, then :func:`publish_prepared`; ``source`` is the dataset path and downscale."""
    cloud = trainer.cloud().to("cpu")  # on the host: the voted normals and the PLY (devices.py)
    t0 = time.time()
    cloud.extras["normals"] = voted_normals(cloud, [cameras[i] for i in range(len(cameras)) if i not in test])
    staged = ws.prepare.scene_ply.with_name(".staged.scene.ply")
    write_ply(staged, cloud)
    held = evaluate(trainer.cloud(), [cameras[i] for i in test], [images[i] for i in test], trainer.background)
    scales = cloud.scales
    flat_fraction = float(((scales.min(-1).values / scales.max(-1).values) < 0.1).float().mean())
    metrics = {"heldout_psnr": held["psnr"], "heldout_ssim": held["ssim"], "heldout_views": held["views"],
               "gaussians": len(cloud), "flat_fraction": flat_fraction, "dataset": str(Path(source[0]).resolve()),
               **extra_metrics}
    timings["finish_s"] = time.time() - t0
    publish_prepared(ws, staged, source, config, stage, timings, metrics)
    return PrepareResult(ws.prepare.scene_ply, metrics)


def publish_prepared(ws: Workspace, staged_scene: Path, source: tuple[Path, int], config: PrepareConfig, stage: str,
                     timings: dict, metrics: dict) -> None:
    """Make a finished run the workspace's preparation, so that a kill at any moment leaves the previous one, none,
    or this one, and never a scene beside what was made from another.

    In order: what later stages made from the previous scene, then its workspace.json and scene.ply go (a reader
    needs both: without either the workspace reads as not prepared); the report entry (whose background later
    stages render over) and workspace.json are written; scene.ply, complete on disk already, moves in last.
    """
    for path in (*ws.derived_from("prepare"), ws.prepare.info, ws.prepare.scene_ply):
        remove_path(path)
    ws.record_stage(stage, config.to_json(), timings, metrics)
    ws.write_dataset_info(Path(source[0]), source[1], config.resolution_scale)
    os.replace(staged_scene, ws.prepare.scene_ply)
    remove_path(ws.prepare.checkpoint)


def check_poses(dataset: Dataset, source: Path, accept_poses: bool) -> None:
    """Refuse a capture whose SfM put many views turning on one spot (:mod:`io.poses`), unless accepted."""
    layout = check_pose_layout(dataset.cameras, dataset.points)
    if layout.degenerate:
        if not accept_poses:
            raise UserError(layout.message(str(source)))
        log.warn(f"{layout.summary(str(source))}; training anyway (--accept-poses)")


def run_signature(dataset_path: Path, downscale: int, config: PrepareConfig) -> dict:
    """What a checkpoint shares with the run that may resume it: the dataset and every setting but the step count
    (a resumed run may train longer). Resuming anything else would train a mix of two runs."""
    settings = config.to_json()
    settings.pop("iterations")
    return {"dataset": str(Path(dataset_path).resolve()), "downscale": downscale, "config": settings}


def save_checkpoint(path: Path, trainer: Trainer, run: dict) -> None:
    with atomic_write(path) as f:
        torch.save({"run": run, "trainer": trainer.state_dict()}, f)


def _signature_difference(saved: dict, run: dict) -> str | None:
    """The first setting in which ``saved`` differs from ``run``, as "name: then, now"; None when none does."""
    pairs = [(k, saved.get(k), v) for k, v in run.items() if k != "config"]
    config = saved.get("config") if isinstance(saved.get("config"), dict) else {}
    pairs += [(f"config.{k}", config.get(k), v) for k, v in run["config"].items()]
    return next((f"{name}: {then!r} then, {now!r} now" for name, then, now in pairs if then != now), None)


def resume_from(path: Path, trainer: Trainer, run: dict) -> None:
    """Load the checkpoint at ``path`` into ``trainer``; a UserError naming the file when it is missing, damaged,
    or from another run (:func:`run_signature`)."""
    fix = "delete it, or run without --resume to start over"
    if not path.exists():
        raise UserError(f"{path}: no checkpoint to resume from")
    try:
        # tensors and plain containers only: no code in a pickle runs; read to the host, the trainer moves them
        saved = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as e:  # damaged bytes surface as whatever the unpickler trips on (IndexError, KeyError, ...)
        raise UserError(f"{path}: not a readable prepare checkpoint ({type(e).__name__}); {fix}") from None
    if not (isinstance(saved, dict) and isinstance(saved.get("run"), dict) and isinstance(saved.get("trainer"), dict)):
        raise UserError(f"{path}: not a prepare checkpoint; {fix}")
    difference = _signature_difference(saved["run"], run)
    if difference is not None:
        raise UserError(f"{path}: the checkpoint of another run ({difference}); {fix}")
    try:
        trainer.load_state_dict(saved["trainer"])
    except (KeyError, TypeError, ValueError, RuntimeError, IndexError) as e:
        raise UserError(f"{path}: does not fit this trainer ({type(e).__name__}); {fix}") from None
    log.info(f"resuming from step {trainer.step}")


def train_or_save(trainer: Trainer, checkpoint: Path, run: dict) -> dict:
    """:func:`run_training`; an interrupt (Ctrl-C, or SIGTERM through the CLI) saves ``checkpoint`` and goes on."""
    try:
        return run_training(trainer)
    except KeyboardInterrupt:
        save_checkpoint(checkpoint, trainer, run)
        log.console.print(f"interrupted at step {trainer.step}; checkpoint saved to {checkpoint} (rerun with --resume)",
                          markup=False, soft_wrap=True)
        raise


def prepare(dataset_path: str | Path, workspace: str | Path, config: PrepareConfig, downscale: int = 1,
            resume: bool = False, accept_poses: bool = False, device: str = "cpu") -> PrepareResult:
    """Train planar Gaussians on a dataset (paper §4.1.1) on ``device`` and write them to the workspace."""
    config.validate()
    t_start = time.time()
    dataset = load_dataset(dataset_path, downscale)
    check_poses(dataset, Path(dataset_path), accept_poses)
    ws = Workspace(workspace, writable=True)
    torch.manual_seed(config.seed)
    config = config.with_dataset_defaults(dataset.meta)
    cameras = scaled_cameras(dataset.cameras, config.resolution_scale)
    train, test = split_views(cameras, config.test_every)
    images = load_images(cameras)
    init = initial_cloud(dataset, config, ws.root)
    trainer = Trainer(init, [cameras[i] for i in train], [images[i] for i in train], config, device=device)
    ckpt = ws.prepare.checkpoint
    run = run_signature(Path(dataset_path), downscale, config)
    if resume:
        resume_from(ckpt, trainer, run)
    init_eval = evaluate(init.to(device), [cameras[i] for i in test], [images[i] for i in test], trainer.background)
    timings = {"setup_s": time.time() - t_start}
    timings.update(train_or_save(trainer, ckpt, run))
    return _finish(ws, trainer, cameras, images, test, config, timings, "prepare", (dataset_path, downscale),
                   {"init_heldout_psnr": init_eval["psnr"], "init_gaussians": len(init)})


def import_ply(ply_path: str | Path, dataset_path: str | Path, workspace: str | Path, config: PrepareConfig,
               downscale: int = 1, flatten_iterations: int = 0, device: str = "cpu") -> PrepareResult:
    """Set up a prepared workspace from an existing 3DGS PLY, optionally fine-tuning with the planar losses.

    The fine-tune keeps the Gaussian count fixed (no densification); it only
    flattens and aligns the Gaussians the user brought.
    """
    if flatten_iterations < 0:
        raise UserError(f"--flatten-iterations {flatten_iterations}: must be ≥ 0")
    config.validate()
    t_start = time.time()
    cloud: GaussianCloud = read_ply(ply_path)
    cloud.extras.pop("normals", None)
    dataset = load_dataset(dataset_path, downscale)
    config = replace(config.with_dataset_defaults(dataset.meta), iterations=flatten_iterations,
                     normal_from_fraction=0.0)
    ws = Workspace(workspace, writable=True)
    cameras = scaled_cameras(dataset.cameras, config.resolution_scale)
    train, test = split_views(cameras, config.test_every)
    images = load_images(cameras)
    trainer = Trainer(GaussianCloud(cloud.means, cloud.quats, cloud.log_scales, cloud.opacity_logits, cloud.sh),
                      [cameras[i] for i in train], [images[i] for i in train], config, densify=False, device=device)
    timings = {"setup_s": time.time() - t_start}
    if flatten_iterations > 0:
        timings.update(run_training(trainer, "flatten"))
    return _finish(ws, trainer, cameras, images, test, config, timings, "import-ply", (dataset_path, downscale),
                   {"source_ply": str(ply_path)})
