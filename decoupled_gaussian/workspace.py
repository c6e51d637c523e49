"""One workspace folder: where every stage's files live, and the readers that several stages share.

Stages take their paths and shared readers from here, never from another
stage's module, so that each file name is written once. The layout:

    workspace.json, report.json       which dataset (dgs prepare); one entry per stage run
    gaussians/                        scene.ply (prepared), triangulated.ply (+ .json, cached initial points)
    prepare/                          checkpoint.pt (while interrupted), colmap/ (the triangulation's)
    segment/                          see :class:`SegmentFiles`
    restore/                          see :class:`RestoreFiles`
    simulate/                         see :class:`SimulateFiles`, plus the sim.json ``dgs run`` used
    view/                             the browser viewer's sim.json and its simulate/ runs

Every stage writes through :func:`~decoupled_gaussian.io.atomic.atomic_write`
(temp file in the same folder, then ``os.replace``), so a crash never leaves a
half-written file and a stage can be rerun alone. A stage's outputs appear
together when it completes (prepare's in ``publish_prepared``, segment's and
restore's as a :class:`~decoupled_gaussian.io.atomic.StagedFolder`), and what the
later stages made from the previous ones goes first (:meth:`Workspace.derived_from`).
"""
from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from . import log
from .cameras import Camera, scaled_cameras, split_views
from .errors import UserError
from .gaussians import GaussianCloud
from .io.atomic import output_folder, write_json
from .io.dataset import Dataset
from .io.load import load_dataset
from .io.ply import read_ply
from .io.validate import json_list, json_object, number, read_json, string, vector

SIM_CONFIG = "sim.json"
"""A simulation config kept beside its runs (dgs run's in simulate/, the viewer's in view/)."""


def require_file(path: Path, what: str) -> Path:
    """``path`` if it is a file, else a UserError saying what it should have been."""
    if not path.is_file():
        raise UserError(f"{path}: not found ({what})")
    return path


def read_interior(path: Path) -> torch.Tensor:
    """Dense interior points ``[M, 3]`` (float32) from a ``.npy`` file; UserError naming it unless finite [M, 3]."""
    try:
        pts = np.load(path)
    except (OSError, ValueError) as e:
        raise UserError(f"{path}: cannot read interior points ({e})") from None
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.isfinite(pts).all():
        raise UserError(f"{path}: interior points must be a finite [M, 3] array, got shape {pts.shape}")
    return torch.from_numpy(pts.astype(np.float32))


class Support(NamedTuple):
    """The segment stage's support plane nᵀx + offset = 0 (unit n on the object's side) and unit gravity."""

    normal: np.ndarray
    offset: float
    gravity: np.ndarray


class InFolder:
    """A file or subfolder of a section, declared by its name: ``section.<attribute>`` is ``section.dir / name``.

    Declaring each name once, as a class attribute, keeps a section's layout readable as a table.
    """

    def __init__(self, *parts: str):
        self.parts = parts

    def __get__(self, section, owner=None) -> Path:
        return self if section is None else section.dir.joinpath(*self.parts)


@dataclass(frozen=True)
class PrepareFiles:
    """What ``dgs prepare`` and ``dgs import-ply`` write (``dir`` is the workspace root)."""

    dir: Path
    info = InFolder("workspace.json")
    """Which dataset, at which downscale and resolution scale."""
    scene_ply = InFolder("gaussians", "scene.ply")
    """The planar Gaussians (INRIA layout plus voted normals as ``nx ny nz``)."""
    triangulated_ply = InFolder("gaussians", "triangulated.ply")
    """Cached initial points of a dataset without any (a signature .json beside it)."""
    colmap = InFolder("prepare", "colmap")
    """The triangulation's COLMAP database and matches."""
    checkpoint = InFolder("prepare", "checkpoint.pt")
    """Training state while a run is interrupted (``--resume``)."""


@dataclass(frozen=True)
class SegmentFiles:
    """What ``dgs segment`` writes: object O, scene S and the support plane."""

    dir: Path
    features_ply = InFolder("features.ply")
    """Every Gaussian with its affinity feature as ``affinity_0..31``."""
    object_ply = InFolder("object.ply")
    """The selection (features included); written last, so its presence means 'segmented'."""
    scene_ply = InFolder("scene.ply")
    """The selection's complement (features included)."""
    head = InFolder("head.json")
    """The class head ζ."""
    masks = InFolder("masks")
    """Projected object masks M_O^proj, ``<view>.png`` (0/255)."""
    click_masks = InFolder("click_masks")
    """The label maps GrabCut made, when the labels came from clicks."""
    support_json = InFolder("support.json")
    """Plane, gravity and object box (read with :meth:`support`)."""
    contact_sheet = InFolder("contact_sheet.png")

    def support(self) -> Support:
        """The support plane and gravity, normalised; UserError naming the file when it is missing or malformed."""
        path = self.support_json
        try:
            d = json.loads(require_file(path, "run dgs segment on this workspace first").read_text())
            n, off = np.asarray(d["plane"]["normal"], float), float(d["plane"]["offset"])
            g = np.asarray(d["gravity"], float)
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            raise UserError(f"{path}: not a support.json of the segment stage ({e})") from None
        if n.shape != (3,) or g.shape != (3,) or not np.linalg.norm(g) > 0:
            raise UserError(f"{path}: plane.normal and gravity must be non-zero 3-vectors")
        return Support(n / np.linalg.norm(n), off / np.linalg.norm(n), g / np.linalg.norm(g))


class RestoredClouds(NamedTuple):
    """What the decouple stage restored, as the later stages and the benchmark read it."""

    object: GaussianCloud
    """G_O without its ``interior`` flag (those Gaussians are the interior points, and render like the rest)."""
    interior: torch.Tensor | None
    """Interior points ``[M, 3]`` to simulate besides G_O: None when G_O holds them, or after ``--no-dense``."""
    scene: GaussianCloud
    """The raw scene S plus the patch."""


@dataclass(frozen=True)
class RestoreFiles:
    """What ``dgs decouple`` writes (and the benchmark's method folders, in the same names)."""

    dir: Path
    object_ply = InFolder("object.ply")
    """G_O, INRIA layout, extra field ``interior``."""
    interior = InFolder("object_interior.npy")
    """Dense interior points [M, 3] for simulation; absent after ``--no-dense``."""
    scene_ply = InFolder("scene.ply")
    """The raw scene S plus the patch."""
    patch_ply = InFolder("patch.ply")
    proxy_points_ply = InFolder("proxy_points.ply")
    scene_poisson_ply = InFolder("scene_poisson.ply")
    object_poisson_ply = InFolder("object_poisson.ply")
    scene_patch_ply = InFolder("scene_patch.ply")

    def read(self) -> RestoredClouds:
        """The restored object, its interior points and the restored scene; UserError naming a missing file."""
        obj = read_ply(require_file(self.object_ply, "run dgs decouple on this workspace first"))
        scene = read_ply(require_file(self.scene_ply, "run dgs decouple on this workspace first"))
        interior = None
        if "interior" in obj.extras:
            # restore's G_O holds the dense interior P_O as Gaussians flagged 'interior', fine-tuned together with
            # the surface ones (paper §4.2.3): all of them render and each is one particle. object_interior.npy
            # holds the same positions, so it adds nothing here.
            obj.extras.pop("interior")
        elif self.interior.is_file():
            interior = read_interior(self.interior)
        else:
            log.info(f"{self.interior} not found (restore ran with --no-dense): simulating the object's Gaussians "
                     "alone")
        return RestoredClouds(obj, interior, scene)


@dataclass(frozen=True)
class SimulateFiles:
    """What one simulation run writes to its folder (WORKSPACE/simulate, or any ``--out``)."""

    dir: Path
    video = InFolder("simulation.mp4")
    contact_sheet = InFolder("contact_sheet.png")
    summary = InFolder("simulation.json")
    """Metrics, timings and the output names."""
    frames = InFolder("frames")
    config = InFolder(SIM_CONFIG)
    """The config ``dgs run`` simulated with (what the viewer starts from)."""

    def frame_ply(self, index: int) -> Path:
        """Frame ``index``'s object Gaussians (world frame, INRIA layout; frame 0 = the initial state)."""
        return self.frames / f"frame_{index:04d}.ply"

    def frame_plys(self) -> list[Path]:
        """The frame PLYs written so far, in frame order."""
        return sorted(self.frames.glob("frame_*.ply"))


@dataclass(frozen=True)
class ViewFiles:
    """The browser viewer's own folder: its saved config and its simulation runs."""

    dir: Path
    config = InFolder(SIM_CONFIG)

    @property
    def simulate(self) -> SimulateFiles:
        return SimulateFiles(self.dir / "simulate")


class Workspace:
    """A folder holding one scene's stage outputs and its ``report.json``."""

    def __init__(self, root: str | os.PathLike, writable: bool = False):
        """``writable``: a stage about to write here; the folder is made if missing and must take new files, so a
        stage finds out before its work. Readers (a plan, a viewer of someone else's run, ``--into`` a scene)
        leave a missing or read-only folder as it is."""
        root = Path(root)
        if not writable and root.exists() and not root.is_dir():
            raise UserError(f"{root}: exists and is not a folder")
        self.root = output_folder(root) if writable else root
        self.prepare = PrepareFiles(self.root)
        self.segment = SegmentFiles(self.root / "segment")
        self.restore = RestoreFiles(self.root / "restore")
        self.simulate = SimulateFiles(self.root / "simulate")
        self.view = ViewFiles(self.root / "view")
        self.read_report()  # a damaged report.json stops a stage before its work, not after its outputs

    def derived_from(self, stage: str) -> tuple[Path, ...]:
        """The folders of every stage that reads ``stage``'s outputs, directly or through another: stale, so removed,
        once ``stage`` publishes new ones (the viewer's saved sim.json stays: it is the user's, not an output)."""
        later = {"prepare": (self.segment.dir, self.restore.dir, self.simulate.dir, self.view.simulate.dir),
                 "segment": (self.restore.dir, self.simulate.dir, self.view.simulate.dir),
                 "decouple": (self.simulate.dir, self.view.simulate.dir)}
        return later[stage]

    @property
    def report_path(self) -> Path:
        return self.root / "report.json"

    def read_report(self) -> dict:
        """``report.json`` (no stages when absent); UserError naming it when it is not a report."""
        path = self.report_path
        if not path.exists():
            return {"stages": []}
        report = json_object(f"{path}", read_json(path))
        for i, entry in enumerate(json_list(f"{path}: stages", report.get("stages"))):
            json_object(f"{path}: stages[{i}]", entry)
            string(f"{path}: stages[{i}].stage", entry.get("stage"))
            config = json_object(f"{path}: stages[{i}].config", entry.get("config", {}))
            if config.get("background") is not None:
                vector(f"{path}: stages[{i}].config.background", config["background"], 3)
        return report

    def append_report(self, stage: str, config: dict, timings: dict, metrics: dict) -> None:
        """Record one stage run: its config, timings (s) and metrics, with a timestamp."""
        report = self.read_report()
        report["stages"].append(
            {
                "stage": stage,
                "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
                "config": config,
                "timings": timings,
                "metrics": metrics,
            }
        )
        write_json(self.report_path, report)

    def write_dataset_info(self, dataset_path: Path, downscale: int, resolution_scale: float) -> None:
        """Record which dataset the workspace is prepared from, for :meth:`dataset`."""
        write_json(self.prepare.info, {"dataset": str(Path(dataset_path).resolve()), "downscale": downscale,
                                       "resolution_scale": resolution_scale})

    def dataset(self) -> tuple[Dataset, float]:
        """The dataset a prepared workspace was trained on, and its resolution scale."""
        path = self.prepare.info
        if not path.exists():
            raise UserError(f"{self.root}: not a prepared workspace (no {path.name}); run dgs prepare first")
        info = json_object(f"{path}", read_json(path))
        dataset = string(f"{path}: dataset", info.get("dataset"))
        downscale = number(f"{path}: downscale", info.get("downscale", 1), positive=True, integer=True)
        scale = number(f"{path}: resolution_scale", info.get("resolution_scale", 1.0), positive=True)
        return load_dataset(dataset, downscale), scale

    def cameras(self, split: str = "all", test_every: int = 8) -> list[Camera]:
        """The cameras at the training resolution (what clicks refer to): all, or the ``"train"`` or ``"test"``
        views of :func:`~decoupled_gaussian.cameras.split_views` with ``test_every``."""
        dataset, scale = self.dataset()
        cameras = scaled_cameras(dataset.cameras, scale)
        if split == "all":
            return cameras
        train, test = split_views(cameras, test_every)
        picked = {"train": train, "test": test}.get(split)
        if picked is None:
            raise ValueError(f"split must be 'all', 'train' or 'test', got {split!r}")
        return [cameras[i] for i in picked]

    def background(self) -> torch.Tensor:
        """The colour the workspace's Gaussians were trained over (its last prepare run's), black if unknown.

        Later stages that compare renders with the captured images must render over the same colour:
        a benchmark scene's white sky is this background, not Gaussians.
        """
        for entry in reversed(self.read_report()["stages"]):
            if entry["stage"] in ("prepare", "import-ply") and entry["config"].get("background") is not None:
                return torch.tensor([float(v) for v in entry["config"]["background"]], dtype=torch.float32)
        return torch.zeros(3)

    def copy_to(self, dst: str | os.PathLike, stages: tuple[str, ...]) -> None:
        """Copy ``report.json`` and what ``stages`` ("prepare", "segment") wrote into the workspace folder ``dst``,
        which then continues from there (the benchmark branches every method off one segmented workspace)."""
        outputs = {"prepare": (self.prepare.info, self.prepare.scene_ply.parent), "segment": (self.segment.dir,)}
        for src in (self.report_path, *(p for stage in stages for p in outputs[stage])):
            target = Path(dst) / src.relative_to(self.root)
            if src.is_dir():
                shutil.copytree(src, target)
            elif src.exists():
                shutil.copy(src, target)
