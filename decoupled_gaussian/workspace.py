"""One workspace folder: where every stage's files live, and the readers that several stages share.

Stages take their paths and shared readers from here, never from another
stage's module, so that each file name is written once. The layout:

    workspace.json, report.json       which dataset (dgs prepare); one entry per stage run (a view: below)
    gaussians/                        scene.ply (prepared), record.json, triangulated.ply (+ .json, cached points)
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

Each stage run's record (its config, timings and metrics: what a replay and the viewer read) is a
``record.json`` among its outputs, written before they are published, so that a record and the outputs it
describes appear together (:meth:`Workspace.publish_stage`) and no kill leaves new outputs beside an older
run's record. ``report.json`` is the history of every run, rebuilt from the records after each publication;
:meth:`Workspace.read_report` adds to it the records it lacks (a kill between a publication and its rewrite,
a deleted report.json), so every reader sees the record of the outputs that are there as its stage's last
entry. A workspace from before records (report.json alone) reads as it did.
"""
from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np
import torch

from . import log
from .cameras import Camera, scaled_cameras, split_views
from .errors import UserError
from .gaussians import GaussianCloud
from .io.atomic import StagedFolder, output_folder, write_json
from .io.dataset import Dataset
from .io.load import load_dataset
from .io.ply import read_ply
from .io.validate import json_list, json_object, number, read_json, string, vector

SIM_CONFIG = "sim.json"
"""A simulation config kept beside its runs (dgs run's in simulate/, the viewer's in view/)."""

STAGE_RECORD = "record.json"
"""A stage run's report entry, kept among the outputs it describes."""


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


def _canonical(value) -> str:
    """One text per JSON value (keys sorted), so entries read from two files compare equal when they are."""
    return json.dumps(value, sort_keys=True)


def _same(a, b) -> bool:
    return _canonical(a) == _canonical(b)


def stage_entry(stage: str, config: dict, timings: dict, metrics: dict) -> dict:
    """One stage run's record, as report.json has always held it."""
    return {"stage": stage, "time": time.strftime("%Y-%m-%dT%H:%M:%S"), "config": config, "timings": timings,
            "metrics": metrics}


def _entry(where: str, entry, fields: str) -> dict:
    """``entry`` once checked to be a stage run's record (report.json's entries, a stage's record.json); errors
    name it ``where``, and its fields after ``fields``."""
    json_object(where, entry)
    string(f"{fields}stage", entry.get("stage"))
    config = json_object(f"{fields}config", entry.get("config", {}))
    if config.get("background") is not None:
        vector(f"{fields}config.background", config["background"], 3)
    return entry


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
    record = InFolder("gaussians", STAGE_RECORD)
    """The prepare (or import-ply) run that trained scene.ply; written before scene.ply moves in."""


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
    record = InFolder(STAGE_RECORD)
    """The segment run whose outputs these are (config, timings, metrics)."""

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
    record = InFolder(STAGE_RECORD)
    """The decouple run whose outputs these are (config, timings, metrics)."""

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
    record = InFolder(STAGE_RECORD)
    """The simulate run's record when it ran on a workspace: one of its staged outputs, published with them before
    simulation.json; it counts only while its metrics and timings are simulation.json's (:meth:`describes`)."""

    def describes(self, record: dict) -> bool:
        """Whether ``record`` is the run whose simulation.json is here (the same metrics and timings)."""
        try:
            summary = json.loads(self.summary.read_text())
        except (OSError, ValueError):
            return False
        return isinstance(summary, dict) and _same(record.get("metrics"), summary.get("metrics")) and \
            _same(record.get("timings"), summary.get("timings"))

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

    def _records(self) -> tuple[tuple[Path, Callable[[dict], bool]], ...]:
        """Where each stage keeps its record, in pipeline order, each with when it counts (:meth:`stage_records`)."""
        return ((self.prepare.record, lambda record: self.prepare.scene_ply.is_file()),
                (self.segment.record, lambda record: True), (self.restore.record, lambda record: True),
                (self.simulate.record, self.simulate.describes),
                (self.view.simulate.record, self.view.simulate.describes))

    def _record_of(self, stage: str) -> Path:
        return {"prepare": self.prepare.record, "import-ply": self.prepare.record}[stage]

    def stage_records(self) -> list[dict]:
        """The records of the stage outputs that are in the workspace, in pipeline order (prepare or import-ply,
        segment, decouple, dgs run's simulation, the viewer's); UserError naming a damaged one.

        A record arrives with its outputs (in the folder swap; prepare's just before scene.ply, so it counts once
        scene.ply is there), so one that is there describes them. A simulation's record is one of its staged
        outputs, moved in before simulation.json; it counts only while it is the run in simulation.json beside it."""
        records = []
        for path, counts in self._records():
            if path.is_file():
                record = _entry(f"{path}", read_json(path), f"{path}: ")
                if counts(record):
                    records.append(record)
        return records

    def _report_file(self) -> dict:
        """``report.json`` as written (no stages when absent); UserError naming it when it is not a report."""
        path = self.report_path
        if not path.exists():
            return {"stages": []}
        report = json_object(f"{path}", read_json(path))
        for i, entry in enumerate(json_list(f"{path}: stages", report.get("stages"))):
            _entry(f"{path}: stages[{i}]", entry, f"{path}: stages[{i}].")
        return report

    def read_report(self) -> dict:
        """The report: ``report.json``'s entries, then each stage record it lacks (in pipeline order); the one reader
        of both, so that the last entry of a stage whose outputs are here is their record even when report.json is
        missing or a kill came before its rewrite. UserError naming a damaged report.json or record."""
        report = self._report_file()
        known = {_canonical(e) for e in report["stages"]}
        report["stages"] += [r for r in self.stage_records() if _canonical(r) not in known]
        return report

    def _write_report(self, entry: dict | None = None) -> None:
        """Rewrite report.json as :meth:`read_report` reads it, with ``entry`` (a record kept outside the workspace's
        stage folders: a simulation's ``--out``) last if it lacks it."""
        report = self.read_report()
        if entry is not None and _canonical(entry) not in {_canonical(e) for e in report["stages"]}:
            report["stages"].append(entry)
        write_json(self.report_path, report)

    def publish_stage(self, staged: StagedFolder, stage: str, config: dict, timings: dict, metrics: dict) -> Path:
        """Publish a finished run of ``stage`` ("segment", "decouple"): its record (config, timings in s, metrics,
        a timestamp) goes into the staged folder, the folder is swapped in (what later stages made from the old
        outputs removed first: :meth:`derived_from`), then report.json is rewritten. Returns the folder."""
        write_json(staged.path / STAGE_RECORD, stage_entry(stage, config, timings, metrics))
        folder = staged.publish(self.derived_from(stage))
        self._write_report()
        return folder

    def record_stage(self, stage: str, config: dict, timings: dict, metrics: dict) -> None:
        """Record a run of prepare or import-ply, whose outputs are not a staged folder (called before scene.ply
        moves in, so the scene never appears beside another run's record); then rewrite report.json."""
        entry = stage_entry(stage, config, timings, metrics)
        write_json(self._record_of(stage), entry)
        self._write_report(entry)

    def report_published(self, record: Path) -> None:
        """Rewrite report.json once a stage that stages its own outputs (a simulation, whose record is among them)
        has published them; ``record`` last if it lacks it (a simulation's ``--out`` outside the workspace)."""
        self._write_report(read_json(record))

    def append_report(self, stage: str, config: dict, timings: dict, metrics: dict) -> None:
        """Add an entry to report.json alone, for a run that keeps no outputs in the workspace (stage outputs record
        themselves: :meth:`publish_stage`, :meth:`record_stage`)."""
        self._write_report(stage_entry(stage, config, timings, metrics))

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
