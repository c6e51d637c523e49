"""The prepare stage as one function: dataset in, planar Gaussians in a workspace out.

Workspace files: ``workspace.json`` (which dataset, at which downscale and
resolution), ``gaussians/scene.ply`` (INRIA layout plus voted normals as
``nx ny nz``), ``gaussians/triangulated.ply`` (+ ``.json``, the cached
initial points of a dataset without any), ``prepare/checkpoint.pt`` (while interrupted), and a
``prepare`` entry in ``report.json`` with the config, timings, held-out
PSNR/SSIM and Gaussian counts.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from .. import log
from ..cameras import scaled_cameras, split_views
from ..errors import UserError
from ..gaussians import GaussianCloud
from ..io.atomic import write_json
from ..io.dataset import Dataset
from ..io.images import load_images
from ..io.load import load_dataset
from ..io.ply import read_ply, write_ply
from ..io.poses import check_pose_layout
from ..workspace import Workspace
from .normals import voted_normals
from .train import PrepareConfig, Trainer, apply_dataset_defaults, evaluate, initial_cloud, run_training

SCENE_PLY = ("gaussians", "scene.ply")
WORKSPACE_FILE = "workspace.json"


@dataclass
class PrepareResult:
    scene_ply: Path
    metrics: dict


def write_workspace_info(ws: Workspace, dataset_path: Path, downscale: int, resolution_scale: float) -> None:
    write_json(ws.path(WORKSPACE_FILE), {"dataset": str(Path(dataset_path).resolve()), "downscale": downscale,
                                         "resolution_scale": resolution_scale})


def training_background(ws: Workspace) -> torch.Tensor:
    """The colour the workspace's Gaussians were trained over (its last prepare run's), black if unknown.

    Later stages that compare renders with the captured images must render over the same colour:
    a benchmark scene's white sky is this background, not Gaussians.
    """
    for entry in reversed(ws.read_report()["stages"]):
        if entry["stage"] in ("prepare", "import-ply") and entry["config"].get("background") is not None:
            return torch.tensor([float(v) for v in entry["config"]["background"]], dtype=torch.float32)
    return torch.zeros(3)


def open_workspace_dataset(ws: Workspace) -> tuple[Dataset, float]:
    """The dataset a prepared workspace was trained on, and its resolution scale."""
    path = ws.path(WORKSPACE_FILE)
    if not path.exists():
        raise UserError(f"{ws.root}: not a prepared workspace (no {WORKSPACE_FILE}); run dgs prepare first")
    info = json.loads(path.read_text())
    return load_dataset(info["dataset"], info.get("downscale", 1)), float(info.get("resolution_scale", 1.0))


def _finish(ws: Workspace, trainer: Trainer, cameras, images, test, config: PrepareConfig, timings: dict,
            stage: str, extra_metrics: dict) -> PrepareResult:
    cloud = trainer.cloud()
    t0 = time.time()
    cloud.extras["normals"] = voted_normals(cloud, [cameras[i] for i in range(len(cameras)) if i not in test])
    out = ws.path(*SCENE_PLY)
    write_ply(out, cloud)
    held = evaluate(cloud, [cameras[i] for i in test], [images[i] for i in test], trainer.background)
    scales = cloud.scales
    flat_fraction = float(((scales.min(-1).values / scales.max(-1).values) < 0.1).float().mean())
    metrics = {"heldout_psnr": held["psnr"], "heldout_ssim": held["ssim"], "heldout_views": held["views"],
               "gaussians": len(cloud), "flat_fraction": flat_fraction, **extra_metrics}
    timings["finish_s"] = time.time() - t0
    ws.append_report(stage, config.to_json(), timings, metrics)
    ckpt = ws.path("prepare", "checkpoint.pt")
    if ckpt.exists():
        ckpt.unlink()
    return PrepareResult(out, metrics)


def check_poses(dataset: Dataset, source: Path, accept_poses: bool) -> None:
    """Refuse a capture whose SfM put many views turning on one spot (:mod:`io.poses`), unless accepted."""
    layout = check_pose_layout(dataset.cameras, dataset.points)
    if layout.degenerate:
        if not accept_poses:
            raise UserError(layout.message(str(source)))
        log.warn(f"{layout.summary(str(source))}; training anyway (--accept-poses)")


def prepare(dataset_path: str | Path, workspace: str | Path, config: PrepareConfig, downscale: int = 1,
            resume: bool = False, accept_poses: bool = False) -> PrepareResult:
    """Train planar Gaussians on a dataset (paper §4.1.1) and write them to the workspace."""
    t_start = time.time()
    dataset = load_dataset(dataset_path, downscale)
    check_poses(dataset, Path(dataset_path), accept_poses)
    ws = Workspace(workspace)
    torch.manual_seed(config.seed)
    apply_dataset_defaults(config, dataset.meta)
    cameras = scaled_cameras(dataset.cameras, config.resolution_scale)
    train, test = split_views(cameras, config.test_every)
    images = load_images(cameras)
    init = initial_cloud(dataset, config, ws.root)
    trainer = Trainer(init, [cameras[i] for i in train], [images[i] for i in train], config)
    ckpt = ws.path("prepare", "checkpoint.pt")
    if resume:
        if not ckpt.exists():
            raise UserError(f"{ckpt}: no checkpoint to resume from")
        trainer.load_state_dict(torch.load(ckpt, weights_only=False))
        log.info(f"resuming from step {trainer.step}")
    write_workspace_info(ws, Path(dataset_path), downscale, config.resolution_scale)
    init_eval = evaluate(init, [cameras[i] for i in test], [images[i] for i in test], trainer.background)
    timings = {"setup_s": time.time() - t_start}
    timings.update(run_training(trainer, ckpt))
    return _finish(ws, trainer, cameras, images, test, config, timings, "prepare",
                   {"init_heldout_psnr": init_eval["psnr"], "init_gaussians": len(init)})


def import_ply(ply_path: str | Path, dataset_path: str | Path, workspace: str | Path, config: PrepareConfig,
               downscale: int = 1, flatten_iterations: int = 0) -> PrepareResult:
    """Set up a prepared workspace from an existing 3DGS PLY, optionally fine-tuning with the planar losses.

    The fine-tune keeps the Gaussian count fixed (no densification); it only
    flattens and aligns the Gaussians the user brought.
    """
    t_start = time.time()
    cloud: GaussianCloud = read_ply(ply_path)
    cloud.extras.pop("normals", None)
    dataset = load_dataset(dataset_path, downscale)
    apply_dataset_defaults(config, dataset.meta)
    ws = Workspace(workspace)
    cameras = scaled_cameras(dataset.cameras, config.resolution_scale)
    train, test = split_views(cameras, config.test_every)
    images = load_images(cameras)
    config.iterations = flatten_iterations
    config.normal_from_fraction = 0.0
    trainer = Trainer(GaussianCloud(cloud.means, cloud.quats, cloud.log_scales, cloud.opacity_logits, cloud.sh),
                      [cameras[i] for i in train], [images[i] for i in train], config, densify=False)
    write_workspace_info(ws, Path(dataset_path), downscale, config.resolution_scale)
    timings = {"setup_s": time.time() - t_start}
    if flatten_iterations > 0:
        timings.update(run_training(trainer, None, "flatten"))
    return _finish(ws, trainer, cameras, images, test, config, timings, "import-ply", {"source_ply": str(ply_path)})
