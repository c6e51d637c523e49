"""``dgs bench run``: the decoupling benchmark (paper §5.3, Table 3) over a suite of generated scenes.

Per case: make the scene → prepare → segment (the scene's label maps) → each
method restores from the same segmented input → scene and object metrics →
each method's object dropped onto *our* restored scene, against the drop of
the GT object → interaction metrics. Every step is a cached stage: a folder
with ``stage.json`` holding the hash of every setting and of the code that fed
it (its own and its inputs'), so a rerun redoes only what changed. The stages,
what each runs after and what its key holds are declared in :mod:`.graph`;
:class:`CaseRun` walks them.

The GT object of the interaction test is the GT mesh as Gaussians: the mesh
isotropically remeshed, one flattened Gaussian per triangle
(:func:`restore.mesh2gaussians.mesh_to_gaussians`), opacity and SH fitted to
the ``gt_object`` views with the object's texture step
(:func:`restore.object.carve_with_unce`, UNCE and pruning off: the geometry is
exact), and a grid of interior points inside the mesh for the simulation.
"""
from __future__ import annotations

import copy
import functools
import hashlib
import json
import multiprocessing as mp
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from .. import log
from ..cameras import scene_extent
from ..configs import config_from_json
from ..errors import UserError
from ..gaussians import GaussianCloud
from ..io.atomic import write_json
from ..io.images import load_image, load_mask
from ..io.load import load_dataset
from ..io.ply import read_ply, write_ply
from ..io.validate import json_list
from ..prepare.config import PrepareConfig
from ..prepare.stage import prepare
from ..restore.config import DecoupleConfig
from ..restore.inpaint import dilate_mask
from ..restore.mesh2gaussians import mesh_to_gaussians
from ..restore.object import carve_with_unce
from ..restore.remesh import isotropic_remesh
from ..restore.stage import decouple_workspace, object_label
from ..runtime import configure_runtime
from ..segment.config import SegmentConfig
from ..segment.masks import MaskDir
from ..segment.stage import segment
from ..sh import rgb_to_sh0
from ..simulate.config import parse_config
from ..simulate.filling import PhysGaussianFill, physgaussian_object
from ..simulate.stage import SimInputs, SimObject
from ..simulate.stage import run as run_simulation
from ..simulate.video import RenderOptions
from ..synthetic.assets import resolve_object
from ..synthetic.config import SceneConfig
from ..synthetic.scene import make_scene
from ..workspace import RestoreFiles, Workspace
from . import metrics as M
from .fid import load_fid_inception
from .graph import STAGES, Stage
from .lpips import DEFAULT_WEIGHTS, file_sha256, load_lpips
from .report import write_report
from .schema import ABLATIONS, BASELINES, FID_METRICS, LPIPS_METRICS, METHODS, METRICS

STAGE_FILE = "stage.json"


@dataclass(frozen=True)
class DropConfig:
    """The interaction test (GIC's protocol, §5.3): the object dropped from a height onto our restored scene."""

    height: float = 0.5
    """Drop height above the object's rest position, in object heights."""
    material: str = "jelly"
    E: float = 2e5
    nu: float = 0.3
    density: float = 200.0
    n_grid: int = 32
    substep_dt: float = 2e-4
    """s; the elastic bound in metres of a 0.1 m object's 32³ drop grid is 2.7e-4 s (issue 20)."""
    frame_dt: float = 0.04
    frame_num: int = 16
    views: int = 2
    """Training views every frame is rendered from (scene + object) for PSNR/SSIM and optical flow."""
    fall_depth: float = 1.0
    """Object heights of simulation room below the object."""

    def sim_json(self) -> dict:
        # the benchmark scenes are metric (synthetic): g = 9.8 m/s², E in Pa on the objects' real size
        return {"metres_per_unit": 1.0, "material": self.material, "E": self.E, "nu": self.nu, "density": self.density,
                "n_grid": self.n_grid, "substep_dt": self.substep_dt, "frame_dt": self.frame_dt,
                "frame_num": self.frame_num, "boundary_conditions": [{"type": "bounding_box"}]}


@dataclass(frozen=True)
class GTObjectConfig:
    """The GT object as Gaussians (module doc)."""

    iterations: int = 300
    """Opacity/SH fitting steps on the gt_object views (colours start from the views that see each triangle)."""
    opacity: float = 0.9
    """Initial opacity of the triangle Gaussians."""
    footprint: float = 0.5
    """In-plane scale multiplier: Mesh2Gaussians' σ = |v2 − k| puts a Gaussian's 3σ reach far past its
    triangle, which fattens an exact mesh's silhouette by a few triangles."""
    edge_fraction: float = 0.05
    """Remeshing edge length, as a fraction of the object's height."""
    interior_cells: int = 16
    """Interior points per object height (simulation only)."""


@dataclass(frozen=True)
class EvalConfig:
    """How the metrics look at the results."""

    dilation: int = 21
    """Side of the square kernel dilating the object mask into the scene metrics' region."""
    cd_min_opacity: float = 0.1
    """Scene Gaussians fainter than this are left out of the hole's Chamfer distance."""
    mesh_samples: int = 20000
    """Points sampled on the GT object mesh for the object Chamfer distance."""


SECTIONS: dict[str, type] = {"scene": SceneConfig, "drop": DropConfig, "gt_object": GTObjectConfig, "eval": EvalConfig}


def _stage_sections() -> dict[str, type]:
    return {**SECTIONS, "prepare": PrepareConfig, "segment": SegmentConfig, "decouple": DecoupleConfig}


def _baseline_sections() -> dict[str, type]:
    """physgaussian/gic/vrgs config classes from baselines.py."""
    try:
        from . import baselines as B
    except ImportError as e:
        raise UserError(f"the baselines (decoupled_gaussian/bench/baselines.py) are not available: {e}; "
                        f"list only {', '.join(ABLATIONS)} in the suite's 'methods'") from None
    return {"physgaussian": PhysGaussianFill, "gic": B.GICFill, "vrgs": B.VRGSConfig}


@dataclass
class Case:
    """One benchmark case: the scene and every stage's settings (already validated)."""

    name: str
    settings: dict  # section -> dict of overrides, merged over the suite's defaults
    methods: tuple[str, ...]

    def config(self, section: str):
        classes = {**_stage_sections(), **(_baseline_sections() if section in BASELINES else {})}
        return config_from_json(classes[section], self.settings.get(section, {}), f"case {self.name}: {section}")


@dataclass
class Suite:
    name: str
    cases: list[Case]
    methods: tuple[str, ...]


def _merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else copy.deepcopy(v)
    return out


def load_suite(path: str | Path) -> Suite:
    """Read and validate a suite JSON; every error names the file and the field."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise UserError(f"{path}: cannot read the suite ({e})") from None
    if not isinstance(data, dict):
        raise UserError(f"{path}: a suite must be a JSON object")
    unknown = sorted(set(data) - {"name", "methods", "defaults", "cases"})
    if unknown:
        raise UserError(f"{path}: unknown key(s) {', '.join(map(repr, unknown))} (name, methods, defaults, cases)")
    methods = tuple(json_list(f"{path}: methods", data.get("methods", list(METHODS))))
    bad = [repr(m) for m in methods if not isinstance(m, str) or m not in METHODS]
    if bad or not methods:
        raise UserError(f"{path}: methods: unknown {', '.join(bad) or '(empty list)'}; "
                        f"choose from {', '.join(METHODS)}")
    if "ours" not in methods:
        raise UserError(f"{path}: methods must include 'ours' (every object drops onto our restored scene)")
    sections = {**_stage_sections(), **(_baseline_sections() if set(methods) & set(BASELINES) else {})}
    sections = {k: v for k, v in sections.items() if k not in BASELINES or k in methods}
    defaults = data.get("defaults", {})
    cases = data.get("cases")
    if not isinstance(cases, list) or not cases:
        raise UserError(f"{path}: cases must be a non-empty list")
    out, names = [], set()
    for i, c in enumerate(cases):
        where = f"{path}: cases[{i}]"
        if not isinstance(c, dict) or not isinstance(c.get("name"), str) or not c["name"]:
            raise UserError(f"{where}: each case needs a 'name' string")
        if c["name"] in names:
            raise UserError(f"{where}: duplicate case name {c['name']!r}")
        names.add(c["name"])
        for src, label in ((defaults, f"{path}: defaults"), (c, f"{where} ({c['name']})")):
            if not isinstance(src, dict):
                raise UserError(f"{label}: must be a JSON object")
            extra = sorted(set(src) - set(sections) - {"name"})
            if extra:
                raise UserError(f"{label}: unknown key(s) {', '.join(map(repr, extra))} "
                                f"(sections: {', '.join(sections)})")
        settings = {k: _merge(defaults.get(k, {}), c.get(k, {})) for k in sections}
        for k, cls in sections.items():
            cfg = config_from_json(cls, settings[k], f"{where} ({c['name']}).{k}")
            try:
                if hasattr(cfg, "validate"):
                    cfg.validate()
                if k == "scene":  # a mistyped object name fails now, not after other cases ran
                    for name in cfg.objects:
                        resolve_object(name)
            except UserError as e:
                raise UserError(f"{where} ({c['name']}).{k}: {e}") from None
        out.append(Case(c["name"], settings, methods))
    return Suite(str(data.get("name", path.stem)), out, methods)


# --------------------------------------------------------------------------- cache


def _digest(key) -> str:
    return hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:16]


def finished(stage_dir: Path, key) -> dict | None:
    """The result in ``stage_dir`` when it was made for the same ``key``, else None."""
    marker = stage_dir / STAGE_FILE
    if marker.exists():
        done = json.loads(marker.read_text())
        if done.get("key") == _digest(key):
            return done["result"]
    return None


def cached(stage_dir: Path, key, run: Callable[[Path], dict], timings: dict, name: str, force: bool = False) -> dict:
    """Run ``run(stage_dir)`` unless the folder holds a finished result for the same ``key`` (or ``force``).

    The returned result carries ``key`` (this stage's hash, for the stages that
    depend on it) and ``seconds`` (of the run that made it, also when reused).
    """
    digest = _digest(key)
    done = None if force else finished(stage_dir, key)
    if done is not None:
        timings[name] = done["seconds"]
        return done
    marker = stage_dir / STAGE_FILE
    shutil.rmtree(stage_dir, ignore_errors=True)
    stage_dir.mkdir(parents=True)
    log.info(f"{stage_dir.parent.name}/{stage_dir.name}", "bold")
    t = time.time()
    result = dict(run(stage_dir))
    result.setdefault("seconds", round(time.time() - t, 3))
    result["key"] = digest
    # when it finished, to the microsecond: the marker of a stage that ran again differs from the old one even
    # when its result and its rounded seconds repeat (a rerun is told by the marker alone)
    write_json(marker, {"key": digest, "settings": key, "result": result,
                        "finished": datetime.now(timezone.utc).isoformat(timespec="microseconds")})
    timings[name] = result["seconds"]
    return result


def rerun_names() -> dict[str, str]:
    """What ``--rerun`` takes, each with what it picks: a method (its stages), the GT object (its fit, evaluation
    and drop), a step (all its stages) or one stage by its name."""
    names = {m: "method" for m in METHODS}
    names["gt_object"] = "the GT object"
    for stage in STAGES:
        names.setdefault(stage.step, "step")
        for one in ([stage.for_method(m) for m in METHODS] if stage.each else [stage]):
            names.setdefault(one.name, "stage")
    return names


def check_rerun(rerun: tuple[str, ...], methods: tuple[str, ...], where: str = "--rerun") -> tuple[str, ...]:
    """``rerun`` when every name is one :func:`rerun_names` knows and no method outside ``methods``; else a
    one-line :class:`UserError`."""
    known = rerun_names()
    for name in rerun:
        if name not in known:
            steps = sorted(n for n, kind in known.items() if kind == "step")
            raise UserError(f"{where}: no method or stage named {name!r} (methods: {', '.join(METHODS)}, gt_object; "
                            f"steps: {', '.join(steps)}; or one stage, e.g. restore/ours)")
        method = name.split("/", 1)[-1]
        if method in METHODS and method not in methods:
            raise UserError(f"{where}: {name!r}: the suite does not run {method} (its methods: {', '.join(methods)})")
    return tuple(rerun)


def picked(stage: Stage, rerun: tuple[str, ...]) -> bool:
    """Whether ``--rerun`` names ``stage``: by its name, its step, or its method (the GT object's stages by
    ``gt_object``)."""
    return any(name in (stage.name, stage.step, stage.name.split("/", 1)[-1]) for name in rerun)


# --------------------------------------------------------------------------- method outputs


@dataclass
class Restored:
    """What a method hands to the metrics and the drop: an object (rendered + interior) and/or a scene."""

    object: GaussianCloud | None = None
    interior: torch.Tensor | None = None  # [M, 3]
    scene: GaussianCloud | None = None

    def save(self, folder: Path) -> None:
        files = RestoreFiles(folder)
        if self.object is not None:
            write_ply(files.object_ply, self.object)
            np.save(files.interior, (self.interior if self.interior is not None
                                     else torch.zeros(0, 3)).cpu().numpy().astype(np.float32))
        if self.scene is not None:
            write_ply(files.scene_ply, self.scene)

    @classmethod
    def load(cls, folder: Path) -> "Restored":
        r, files = cls(), RestoreFiles(folder)
        if files.object_ply.exists():
            r.object = read_ply(files.object_ply)
            r.interior = torch.from_numpy(np.load(files.interior))
        if files.scene_ply.exists():
            r.scene = read_ply(files.scene_ply)
        return r

    def object_points(self) -> np.ndarray:
        pts = [self.object.means.detach().double().numpy()]
        if self.interior is not None and len(self.interior):
            pts.append(self.interior.double().numpy())
        return np.concatenate(pts)


@dataclass
class CaseData:
    """Views and ground truth of one case, loaded once."""

    scene_dir: Path
    workspace: Path  # the segmented workspace every method starts from
    label: int  # the selected object's label in the masks
    meta: dict
    train: list  # training cameras (workspace cameras, train split)
    images: list  # [H, W, 3] training images
    labels: list  # [H, W] label maps of the training views
    background: torch.Tensor  # [3] the scene renders' background
    extent: float
    up: np.ndarray  # our segment stage's up (−gravity)
    device: str = "cpu"  # where our restore, the GT object's fit and the drops run (--device)

    @property
    def object_meta(self) -> dict:
        return self.meta["objects"][self.label - 1]


def _labels_for(cams, mask_dir: Path) -> list[np.ndarray]:
    return [load_mask(replace(c, mask_path=mask_dir / f"{c.name}.png")) for c in cams]


def load_case_data(scene_dir: Path, ws: Path, label: int, test_every: int, background,
                   device: str = "cpu") -> CaseData:
    workspace = Workspace(ws)
    cams = workspace.cameras("train", test_every)
    meta = json.loads((scene_dir / "gt_geometry" / "meta.json").read_text())
    gravity = workspace.segment.support().gravity
    return CaseData(scene_dir, ws, label, meta, cams, [torch.from_numpy(load_image(c)) for c in cams],
                    _labels_for(cams, scene_dir / "masks"), torch.tensor(background, dtype=torch.float32),
                    scene_extent(cams), -gravity, device)


# --------------------------------------------------------------------------- methods


def restore_ours(case: Case, method: str, data: CaseData, out: Path) -> dict:
    ws = out / "workspace"
    ws.mkdir()
    Workspace(data.workspace).copy_to(ws, ("prepare", "segment"))
    cfg = replace(case.config("decouple"), **ABLATIONS[method])
    t = time.time()
    decouple_workspace(ws, cfg, data.scene_dir / "masks", device=data.device,
                       test_every=case.config("prepare").test_every)
    seconds = time.time() - t
    restored = Workspace(ws).restore.read()
    Restored(restored.object, restored.interior, restored.scene).save(out)
    return {"seconds": round(seconds, 3)}


def _segmented(data: CaseData) -> tuple[GaussianCloud, GaussianCloud]:
    segmented = Workspace(data.workspace).segment
    obj, scene = read_ply(segmented.object_ply), read_ply(segmented.scene_ply)
    for c in (obj, scene):
        c.extras.clear()
    return obj, scene


def restore_baseline(case: Case, method: str, data: CaseData, out: Path) -> dict:
    from . import baselines as B

    obj, scene = _segmented(data)
    cfg = case.config(method)
    t = time.time()
    if method == "vrgs":
        masks = [lab == data.label for lab in data.labels]
        if cfg.background is None:  # as ours: over the training background
            cfg = replace(cfg, background=tuple(data.background.tolist()))
        cloud, _ = B.vrgs_scene(scene, obj, data.train, data.images, masks, cfg, seed=case.config("decouple").seed)
        seconds = time.time() - t
        Restored(scene=cloud).save(out)
    else:
        res = (physgaussian_object if method == "physgaussian" else B.gic_object)(obj, cfg)
        seconds = time.time() - t
        Restored(res.cloud, res.interior).save(out)
    return {"seconds": round(seconds, 3)}


def restore_method(case: Case, method: str, data: CaseData, out: Path) -> dict:
    return (restore_ours if method in ABLATIONS else restore_baseline)(case, method, data, out)


def visible_colours(points: np.ndarray, cams, images, depths, masks, tolerance: float) -> np.ndarray:
    """Mean colour ``[N, 3]`` of each point over the views that see it (depth test against the GT depth maps).

    Points no view sees are grey (0.5).
    """
    acc, n = np.zeros((len(points), 3)), np.zeros(len(points))
    for cam, img, depth, mask in zip(cams, images, depths, masks):
        u, v, z, ok = cam.pixels(points)
        idx = np.nonzero(ok)[0]
        seen = np.abs(depth[v[idx], u[idx]] - z[idx]) < tolerance
        seen &= mask.numpy()[v[idx], u[idx]]
        idx = idx[seen]
        acc[idx] += img.numpy()[v[idx], u[idx]]
        n[idx] += 1
    return np.where(n[:, None] > 0, acc / np.maximum(n, 1)[:, None], 0.5)


def gt_object(case: Case, data: CaseData, out: Path) -> dict:
    """The GT mesh as Gaussians fitted to the gt_object views (module doc)."""
    import open3d as o3d

    cfg: GTObjectConfig = case.config("gt_object")
    om = data.object_meta
    height = float(om["height"])
    mesh = o3d.io.read_triangle_mesh(str(data.scene_dir / "gt_geometry" / om["mesh"]))
    v, f = isotropic_remesh(np.asarray(mesh.vertices), np.asarray(mesh.triangles), cfg.edge_fraction * height)
    cloud = mesh_to_gaussians(v, f)
    cloud.extras.clear()
    cloud.log_scales[:, 1:] += float(np.log(cfg.footprint))
    # the masked training views (as our object step sees them) and the object-alone views
    novel = load_dataset(data.scene_dir / "gt_object").cameras
    cams = data.train + novel
    images = data.images + [torch.from_numpy(load_image(c)) for c in novel]
    masks = [torch.from_numpy(lab == data.label)
             for lab in data.labels + _labels_for(novel, data.scene_dir / "gt_object" / "masks")]
    depths = [np.load(data.scene_dir / "depth" / f"{Path(c.image_path).stem}.npy") for c in data.train]
    depths += [np.load(data.scene_dir / "gt_object" / "depth" / f"{Path(c.image_path).stem}.npy") for c in novel]
    rgb = visible_colours(cloud.means.double().numpy(), cams, images, depths, masks, 0.02 * height)
    cloud.sh[:, 0] = rgb_to_sh0(torch.from_numpy(rgb).float())
    cloud.opacity_logits[:] = float(np.log(cfg.opacity / (1 - cfg.opacity)))
    dev = data.device
    carved = carve_with_unce(cloud.to(dev), cams, [im.to(dev) for im in images], [m.to(dev) for m in masks],
                             DecoupleConfig(unce=False, seed=case.config("decouple").seed), cfg.iterations)
    # interior points: a grid inside the mesh
    lo, hi = np.asarray(om["bbox_min"]), np.asarray(om["bbox_max"])
    step = height / cfg.interior_cells
    axes = [np.arange(lo[i] + step / 2, hi[i], step) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    inside = rc.compute_occupancy(o3d.core.Tensor(grid.astype(np.float32)), nsamples=3).numpy() > 0.5
    Restored(carved.cloud, torch.from_numpy(grid[inside].astype(np.float32))).save(out)
    return {"gaussians": len(carved.cloud), "interior": int(inside.sum())}


# --------------------------------------------------------------------------- metrics


def scene_metrics(restored: Restored, data: CaseData, cfg: EvalConfig, lpips=None, fid=None) -> dict:
    """Training views against gt_scene: inside the dilated object mask and over the full image; hole Chamfer."""
    gt = {c.name: c for c in load_dataset(data.scene_dir / "gt_scene").cameras}
    truths = [torch.from_numpy(load_image(replace(c, image_path=gt[c.name].image_path))) for c in data.train]
    regions = [torch.from_numpy(dilate_mask(lab == data.label, cfg.dilation)) for lab in data.labels]
    renders = [M.render_rgb(restored.scene, c, data.background) for c in data.train]
    keep = [i for i, r in enumerate(regions) if r.any()]

    def sel(xs):
        return [xs[i] for i in keep]

    out = {"scene_psnr_mask": M.pooled_psnr(sel(renders), sel(truths), sel(regions)),
           "scene_ssim_mask": M.masked_ssim(sel(renders), sel(truths), sel(regions)),
           "scene_psnr_full": M.pooled_psnr(renders, truths)}
    if lpips is not None:
        out["scene_lpips_mask"] = M.mean_lpips(lpips, sel(renders), sel(truths), sel(regions))
    if fid is not None:
        out["scene_fid_mask"] = M.masked_fid(fid, sel(renders), sel(truths), sel(regions))
    # geometry: Gaussian centres over the object's footprint against the GT support surface below it (z up)
    om = data.object_meta
    lo, hi = np.asarray(om["bbox_min"]), np.asarray(om["bbox_max"])
    sup = M.support_under(data.scene_dir / "gt_geometry" / data.meta["support"]["mesh"], lo, hi, 100)
    c = restored.scene.means.detach().double().numpy()[restored.scene.opacities.detach().numpy() > cfg.cd_min_opacity]
    column = ((c[:, :2] >= lo[:2]) & (c[:, :2] <= hi[:2])).all(1) & (c[:, 2] <= hi[2]) \
        & (c[:, 2] >= sup[:, 2].min() - 0.25 * float(om["height"]))
    out["scene_cd"] = M.chamfer(c[column], sup)["mean"] / data.extent * 1e3 if column.any() else None
    return out


def object_metrics(restored: Restored, data: CaseData, cfg: EvalConfig, lpips=None, fid=None) -> dict:
    """Novel views against gt_object (pixels of other objects left out); Chamfer to the GT mesh (solid)."""
    cams = load_dataset(data.scene_dir / "gt_object").cameras
    truths = [torch.from_numpy(load_image(c)) for c in cams]
    labels = _labels_for(cams, data.scene_dir / "gt_object" / "masks")
    regions = [torch.from_numpy((lab == 0) | (lab == data.label)) for lab in labels]
    black = torch.zeros(3)
    renders = [M.render_rgb(restored.object, c, black) for c in cams]
    out = {"object_psnr": M.pooled_psnr(renders, truths, regions),
           "object_ssim": M.masked_ssim(renders, truths, regions)}
    if lpips is not None:
        out["object_lpips"] = M.mean_lpips(lpips, renders, truths, regions)
    if fid is not None:
        out["object_fid"] = M.masked_fid(fid, renders, truths, regions)
    mesh, samples = M.sample_mesh(data.scene_dir / "gt_geometry" / data.object_meta["mesh"], cfg.mesh_samples)
    c = M.object_chamfer(restored.object_points(), mesh, samples, 1.0)
    out["object_cd"] = (c["centres_to_solid"] + c["surface_to_centres"]) / 2 / data.extent * 1e3
    return out


# --------------------------------------------------------------------------- the drop


def drop(restored: Restored, scene: GaussianCloud, data: CaseData, cfg: DropConfig, out: Path, seed: int) -> dict:
    """Lift the object by ``height`` object heights, drop it onto ``scene``; render every frame from fixed views."""
    torch.manual_seed(seed)
    up = torch.tensor(data.up, dtype=torch.float32)
    pts = restored.object_points() @ data.up
    lift = up * float(cfg.height * (pts.max() - pts.min()))
    obj = restored.object.transform(torch.eye(3), lift)
    interior = restored.interior + lift if restored.interior is not None and len(restored.interior) else None
    sim = parse_config(cfg.sim_json(), "drop settings")
    res = run_simulation(SimInputs([SimObject(obj, interior)], scene, data.up), sim, out / "sim",
              RenderOptions(width=32, height=32, ply_every=1), device=data.device, fall_depth=cfg.fall_depth)
    frames = [read_ply(p) for p in res.frame_plys]
    views = data.train[:cfg.views]
    images = np.stack([[M.to_uint8(M.render_rgb(GaussianCloud.concat([scene, f]), cam, data.background))
                        for f in frames] for cam in views])
    np.save(out / "frames.npy", images)  # [V, T, H, W, 3]
    np.save(out / "start.npy", frames[0].means.numpy())
    np.save(out / "end.npy", frames[-1].means.numpy())
    shutil.rmtree(out / "sim" / "frames")
    return {"frames": len(frames), "sim_seconds": res.metrics["timings"]["total_s"]}


def interaction_metrics(drop_dir: Path, gt_dir: Path, lpips=None, fid=None) -> dict:
    """A drop's frames ``[V, T, H, W, 3]`` against the GT object's: per-pixel and network metrics over all
    frames, the flow's error and (with ``fid``) Motion-FID, and the rest pose."""
    a, b = np.load(drop_dir / "frames.npy"), np.load(gt_dir / "frames.npy")

    def unit_float(x):
        return torch.from_numpy(x.astype(np.float32) / 255)

    ra = [unit_float(x) for x in a.reshape(-1, *a.shape[2:])]
    rb = [unit_float(x) for x in b.reshape(-1, *b.shape[2:])]
    pos, rot = M.rest_pose_error(np.load(drop_dir / "start.npy"), np.load(drop_dir / "end.npy"),
                                 np.load(gt_dir / "start.npy"), np.load(gt_dir / "end.npy"))
    out = {"sim_psnr": M.pooled_psnr(ra, rb), "sim_ssim": M.masked_ssim(ra, rb),
           "sim_flow_epe": float(np.mean([M.flow_epe(list(a[v]), list(b[v])) for v in range(len(a))])),
           "rest_pos_err": pos, "rest_rot_err_deg": rot}
    if lpips is not None:
        out["sim_lpips"] = M.mean_lpips(lpips, ra, rb)
    if fid is not None:
        out["sim_fid"] = M.masked_fid(fid, ra, rb)
        out["sim_motion_fid"] = M.motion_fid(fid, a, b)
    return out


# --------------------------------------------------------------------------- one case


def _measured(stage_result: dict) -> dict:
    """The metrics in a stage's result (not its own ``seconds``: a method's time is its restore step's)."""
    return {k: v for k, v in stage_result.items() if k != "seconds" and k in METRICS + LPIPS_METRICS + FID_METRICS}


class CaseRun:
    """One case's walk of the stage graph (:data:`.graph.STAGES`): each stage's result and folder as it ends."""

    def __init__(self, case: Case, root: Path, lpips_path: str | Path | None, fid_path: str | Path | None = None,
                 device: str = "cpu", rerun: tuple[str, ...] = ()):
        self.case, self.root, self.device, self.rerun = case, root, device, tuple(rerun)
        self.lpips = None if lpips_path is None else load_lpips(lpips_path)
        self.lpips_key = None if lpips_path is None else file_sha256(lpips_path)
        self.fid = None if fid_path is None else load_fid_inception(fid_path)
        self.fid_key = None if fid_path is None else file_sha256(fid_path)
        self.config = {k: asdict(case.config(k)) for k in case.settings}
        self.results: dict[str, dict] = {}
        self.folders: dict[str, Path] = {}
        self.timings: dict[str, float] = {}
        self.ran: list[str] = []
        """The stages that ran in this walk (the others reused their folders), in order."""

    def runs_of(self, stage: Stage) -> list[Stage]:
        """The stage itself, or its run for each method that its ``each`` picks (:mod:`.graph`)."""
        if not stage.each:
            return [stage]
        methods = self.case.methods
        if stage.each == "ablation":
            methods = [m for m in methods if m in ABLATIONS]
        elif stage.each == "baseline":
            methods = [m for m in methods if m in BASELINES]
        elif stage.each == "dropped":
            methods = [m for m in methods if RestoreFiles(self.folders[f"restore/{m}"]).object_ply.exists()]
        elif stage.each != "method":
            raise ValueError(f"stage {stage.name}: each = {stage.each!r} picks no methods")
        return [stage.for_method(m) for m in methods]

    def run(self, stage: Stage) -> None:
        """Run one stage, or reuse its folder when its key is unchanged, it is not named by ``--rerun`` and
        none of the stages it runs after ran (a forced rerun keeps their keys, so their followers must be told)."""
        inputs = {"method": stage.method, "lpips": self.lpips_key, "fid": self.fid_key}
        if "segment" in self.results:
            inputs["label"] = self.results["segment"]["label"]
        key = stage.key({name: self.results[name]["key"] for name in stage.after}, self.config, inputs)
        folder = self.root / stage.path
        force = picked(stage, self.rerun) or any(name in self.ran for name in stage.after)
        if force or finished(folder, key) is None:
            self.ran.append(stage.name)
        self.results[stage.name] = cached(folder, key, lambda d: STEPS[stage.step](self, stage, d), self.timings,
                                          stage.name, force)
        self.folders[stage.name] = folder

    def upstream(self, stage: Stage) -> list[Path]:
        """The folders of the stages ``stage`` runs after, in its order."""
        return [self.folders[name] for name in stage.after]

    @functools.cached_property
    def data(self) -> CaseData:
        """The views and ground truth that the stages after segment share, loaded at the first that needs them."""
        segmented = self.folders["segment"]
        return load_case_data(self.folders["scene"], segmented, int(self.results["segment"]["label"]),
                              self.case.config("prepare").test_every, Workspace(segmented).background().tolist(),
                              self.device)

    def report(self) -> dict:
        """``{"metrics": {METHOD: {METRIC: v}}, "reference": {...}, "timings": {...}}``: each method's restore
        time, its evaluation's and its interaction's metrics; the GT object's evaluation as the reference."""
        metrics = {}
        for m in self.case.methods:
            metrics[m] = {**dict.fromkeys(METRICS), "seconds": self.results[f"restore/{m}"]["seconds"]}
            for stage in (f"eval/{m}", f"interaction/{m}"):
                metrics[m].update(_measured(self.results.get(stage, {})))
        return {"metrics": metrics, "reference": _measured(self.results["eval/gt_object"]), "timings": self.timings,
                "ran": self.ran}


def _make_scene(run: CaseRun, stage: Stage, out: Path) -> dict:
    make_scene(out, run.case.config("scene"), overwrite=True)
    return {}


def _prepare(run: CaseRun, stage: Stage, out: Path) -> dict:
    (scene_dir,) = run.upstream(stage)
    r = prepare(scene_dir, out, run.case.config("prepare"), device=run.device)
    return {"heldout_psnr": r.metrics.get("heldout_psnr")}


def _segment(run: CaseRun, stage: Stage, out: Path) -> dict:
    """Segment with the scene's label maps; the object's label is the one its projected masks match best."""
    scene_dir, prepared = run.upstream(stage)
    Workspace(prepared).copy_to(out, ("prepare",))
    segment(out, MaskDir(scene_dir / "masks"), run.case.config("segment"), device=run.device)
    ws = Workspace(out, writable=True)
    cams = ws.cameras()
    projected = [lab > 0 for lab in _labels_for(cams, ws.segment.masks)]
    return {"label": object_label(_labels_for(cams, scene_dir / "masks"), projected)}


def _restore(run: CaseRun, stage: Stage, out: Path) -> dict:
    return restore_method(run.case, stage.method, run.data, out)


def _evaluate(run: CaseRun, stage: Stage, out: Path) -> dict:
    """The scene and object metrics of what the stage it runs after restored."""
    (restored_dir,) = run.upstream(stage)
    r, ev = Restored.load(restored_dir), run.case.config("eval")
    return {**(scene_metrics(r, run.data, ev, run.lpips, run.fid) if r.scene is not None else {}),
            **(object_metrics(r, run.data, ev, run.lpips, run.fid) if r.object is not None else {})}


def _gt_object(run: CaseRun, stage: Stage, out: Path) -> dict:
    return gt_object(run.case, run.data, out)


def _drop(run: CaseRun, stage: Stage, out: Path) -> dict:
    """The object of the first stage it runs after dropped onto the restored scene of the second."""
    object_dir, scene_dir = run.upstream(stage)
    scene = read_ply(RestoreFiles(scene_dir).scene_ply)
    return drop(Restored.load(object_dir), scene, run.data, run.case.config("drop"), out,
                run.case.config("decouple").seed)


def _interaction(run: CaseRun, stage: Stage, out: Path) -> dict:
    """A method's drop against the GT object's."""
    drop_dir, gt_dir = run.upstream(stage)
    return interaction_metrics(drop_dir, gt_dir, run.lpips, run.fid)


STEPS: dict[str, Callable[[CaseRun, Stage, Path], dict]] = {
    "scene": _make_scene, "prepare": _prepare, "segment": _segment, "restore": _restore, "eval": _evaluate,
    "gt_object": _gt_object, "drop": _drop, "interaction": _interaction}
"""What each kind of stage of :data:`.graph.STAGES` runs (its name up to the first ``/``): a function of the
case's run, the stage and its folder, returning the stage's result."""


def run_case(case: Case, out: str | Path, lpips_path: str | Path | None = DEFAULT_WEIGHTS,
             quiet: bool | None = None, fid_path: str | Path | None = None, device: str = "cpu",
             rerun: tuple[str, ...] = ()) -> dict:
    """Every stage of one case, as :data:`.graph.STAGES` declares them; returns :meth:`CaseRun.report`.

    LPIPS is measured with the network in ``lpips_path`` (None: not at all); the evaluations are cached on
    that file's SHA-256, so another network re-evaluates and a moved checkout does not. FID and Motion-FID
    likewise with the Inception weights in ``fid_path`` (None: not at all). ``rerun``: methods, steps or
    stages to run even when their folders are current (:func:`picked`), and everything after them."""
    if quiet is not None:  # worker processes: no interleaved progress bars
        log.set_quiet(quiet)
    configure_runtime()
    run = CaseRun(case, Path(out) / "cases" / case.name, lpips_path, fid_path, device, rerun)
    for stage in STAGES:
        for one in run.runs_of(stage):
            run.run(one)
    return run.report()


# --------------------------------------------------------------------------- the suite


def mean_over_cases(cases: dict) -> dict:
    """Per method and metric, the mean over the cases where it is not null (null where it is null everywhere)."""
    methods = {m for c in cases.values() for m in c}
    out = {}
    for m in sorted(methods, key=lambda x: METHODS.index(x) if x in METHODS else len(METHODS)):
        keys = {k for c in cases.values() for k in c.get(m, {})}
        out[m] = {}
        for k in [k for k in METRICS + LPIPS_METRICS + FID_METRICS if k in keys]:
            vals = [c[m][k] for c in cases.values() if m in c and c[m].get(k) is not None]
            out[m][k] = float(np.mean(vals)) if vals else None
    return out


def _run_case_entry(args) -> tuple[str, dict | None, str | None]:
    """Process-pool/Ray entry: (case name, result or None, error message or None)."""
    case, out, lpips_path, quiet, fid_path, device, rerun = args
    try:
        return case.name, run_case(case, out, lpips_path, quiet, fid_path, device, rerun), None
    except UserError as e:
        return case.name, None, str(e)


def run_suite(suite_path: str | Path, out: str | Path, workers: int = 1, ray_address: str | None = None,
              lpips_weights: str | Path | None = DEFAULT_WEIGHTS, only: list[str] | None = None,
              fid_weights: str | Path | None = None, device: str = "cpu", rerun: tuple[str, ...] = ()) -> dict:
    """Run every case (in parallel processes, or as Ray tasks) and write results.json, the table and plots.

    ``device``: where prepare, segment, our restore, the GT object's fit and the drops run; the baselines and
    the metrics (Open3D, small renders) run on the CPU.

    ``lpips_weights``: the LPIPS network (default: the set-up's AlexNet v0.1); None leaves LPIPS out.
    ``fid_weights``: the user's FID Inception weights (:mod:`.fid`); None leaves FID and Motion-FID out.
    ``rerun``: methods, steps or stages run again in every case although cached, and all after them
    (``--rerun``)."""
    suite = load_suite(suite_path)
    rerun = check_rerun(tuple(rerun), suite.methods)
    lpips = None
    if lpips_weights is not None:
        load_lpips(lpips_weights)  # fail before hours of work
        lpips_weights = str(lpips_weights)
        lpips = {"weights": lpips_weights, "sha256": file_sha256(lpips_weights)}
    fid = None
    if fid_weights is not None:
        load_fid_inception(fid_weights)
        fid_weights = str(fid_weights)
        fid = {"weights": fid_weights, "sha256": file_sha256(fid_weights)}
    cases = suite.cases
    if only:
        unknown = sorted(set(only) - {c.name for c in cases})
        if unknown:
            raise UserError(f"--cases: no case named {', '.join(map(repr, unknown))} in {suite_path}")
        cases = [c for c in cases if c.name in only]
    if workers < 1:
        raise UserError(f"--workers must be at least 1, got {workers}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    jobs = [(c, str(out), lpips_weights, True, fid_weights, device, rerun) for c in cases]
    if ray_address is not None:
        done = _run_ray(jobs, ray_address)
    elif workers == 1 or len(jobs) == 1:
        done = [_run_case_entry((c, str(out), lpips_weights, None, fid_weights, device, rerun)) for c in cases]
    else:
        with ProcessPoolExecutor(min(workers, len(jobs)), mp_context=mp.get_context("spawn")) as pool:
            done = list(pool.map(_run_case_entry, jobs))
    by_case = {n: r for n, r, _ in done if r is not None}
    results = {"suite": suite.name, "cases": {n: r["metrics"] for n, r in by_case.items()},
               "mean": mean_over_cases({n: r["metrics"] for n, r in by_case.items()}),
               "reference": {n: r["reference"] for n, r in by_case.items()},
               "timings": {n: r["timings"] for n, r in by_case.items()},
               "ran": {n: r["ran"] for n, r in by_case.items()},
               "errors": {n: e for n, _, e in done if e is not None},
               "lpips": lpips, "fid": fid, "wall_s": round(time.time() - t0, 1)}
    write_json(out / "results.json", results)
    write_report(results, out)
    return results


def _run_ray(jobs: list, address: str) -> list:
    try:
        import ray
    except ImportError:
        raise UserError("--ray needs the optional 'ray' package (pip install 'decoupled-gaussian[ray]')") from None
    ray.init(address=None if address == "local" else address, ignore_reinit_error=True, log_to_driver=False)
    task = ray.remote(_run_case_entry)
    return ray.get([task.remote(j) for j in jobs])
