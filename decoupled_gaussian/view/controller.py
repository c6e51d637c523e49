"""The browser viewer's logic, free of viser so tests can drive it directly.

A click in the viewer is a ray. We turn the ray into a tiny pinhole camera on
its axis, so the click is that camera's centre pixel, and select the object
with :func:`segment.select.select_object` — the very function ``dgs segment
--click`` ends in (paper §4.2, first paragraph). "Accept" runs the segment
stage itself from the training-view pixel under the clicked surface point,
i.e. ``dgs segment WS --click V:X,Y --tau T``. The impulse arrow maps onto an
``object_impulse`` boundary condition of the simulation config (§4.3), and
"Simulate" runs the simulate stage in a background thread.
"""
from __future__ import annotations

import copy
import dataclasses
import json
import math
import threading
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from .. import log
from ..cameras import Camera, look_at, perpendicular
from ..errors import UserError
from ..gaussians import GaussianCloud
from ..io.atomic import write_json
from ..io.ply import read_ply
from ..render.helpers import camera_tensors
from ..render.rasterize import rasterize
from ..segment.config import SegmentConfig
from ..segment.features import AffinityModel
from ..segment.masks import ClickGrabCut
from ..segment.select import Click, Selection, select_object
from ..segment.stage import segment
from ..sh import sh0_to_rgb
from ..simulate.config import parse_config
from ..simulate.setup import build_particles, derive_sim_space, rotation_between
from ..simulate.stage import scale_of, simulate_stage, staged_files, workspace_inputs
from ..simulate.video import RenderOptions
from ..workspace import Workspace

VIEWS = ("raw", "segmented", "restored scene", "restored object")

MATERIALS = {
    "jelly": {"material": "jelly", "E": 2e5, "nu": 0.3, "density": 200.0},
    "soft jelly": {"material": "jelly", "E": 5e4, "nu": 0.3, "density": 200.0},
    "plasticine": {"material": "plasticine", "E": 2e5, "nu": 0.3, "density": 200.0, "yield_stress": 5e3},
    "sand": {"material": "sand", "E": 2e5, "nu": 0.3, "density": 200.0, "friction_angle": 35.0},
}
"""Material presets whose wave speed stays inside the CFL bound of the default 4e-4 s substep on a 48³ grid."""

DEFAULT_SIM = {"n_grid": 48, "grid_lim": 1.0, "substep_dt": 4e-4, "frame_dt": 0.04, "frame_num": 40,
               "boundary_conditions": [{"type": "bounding_box"}]}
"""The base config when the workspace has no simulate/sim.json."""
_PUSHES = {"object_impulse", "particle_impulse", "enforce_particle_translation"}
"""Boundary conditions of a base config that push the object: the arrow replaces them."""


# --------------------------------------------------------------------------- geometry


@dataclass
class Splats:
    """What viser's ``add_gaussian_splats`` takes, as numpy arrays."""

    centers: np.ndarray  # [N, 3]
    covariances: np.ndarray  # [N, 3, 3]
    rgbs: np.ndarray  # [N, 3] in [0, 1]
    opacities: np.ndarray  # [N, 1]


def splats(cloud: GaussianCloud, tint: torch.Tensor | None = None, color=(1.0, 0.15, 0.1)) -> Splats:
    """View-independent (SH band 0) colours, half-way blended to ``color`` where ``tint`` ([N] bool) is set."""
    rgb = sh0_to_rgb(cloud.sh[:, 0, :]).clamp(0, 1)
    if tint is not None:
        rgb = torch.where(tint[:, None], 0.5 * rgb + 0.5 * torch.tensor(color), rgb)
    with torch.no_grad():
        return Splats(cloud.means.cpu().numpy().astype(np.float32), cloud.covariances.cpu().numpy().astype(np.float32),
                      rgb.cpu().numpy(), cloud.opacities.cpu().numpy()[:, None])


def ray_camera(origin, direction, size: int = 16, fov_deg: float = 2.0) -> tuple[Camera, Click]:
    """A ``size``² pinhole camera on the ray's axis and the click at its centre pixel (whose centre is the axis)."""
    o, d = np.asarray(origin, dtype=np.float64), np.asarray(direction, dtype=np.float64)
    if not (np.isfinite(o).all() and np.isfinite(d).all() and np.linalg.norm(d) > 0):
        raise UserError(f"click ray: origin {o.tolist()} / direction {d.tolist()} must be finite, direction non-zero")
    d = d / np.linalg.norm(d)
    f = 0.5 * size / math.tan(math.radians(fov_deg) / 2)
    c = size // 2 + 0.5
    cam = Camera("click-ray", f, f, c, c, size, size, look_at(o, o + d, perpendicular(d)))
    return cam, Click(0, c, c)


def centre_depth(cloud: GaussianCloud, cam: Camera) -> float | None:
    """α-normalised camera depth at ``cam``'s principal pixel, or None where the accumulated opacity is < 0.5."""
    viewmat, K, w, h = camera_tensors(cam, cloud.device)
    with torch.no_grad():
        z = cloud.means @ viewmat[:3, :3].T[:, 2:3] + viewmat[2, 3]
        image, alpha, _ = rasterize(cloud.means, cloud.quats, cloud.scales, cloud.opacities, z, viewmat, K, w, h)
    x, y = int(cam.cx), int(cam.cy)
    a = float(alpha[y, x, 0])
    return float(image[y, x, 0]) / a if a >= 0.5 else None


def training_click(cloud: GaussianCloud, cameras: list[Camera], point: np.ndarray, direction: np.ndarray,
                   tolerance: float) -> Click:
    """The pixel of ``point`` in the training view closest to ``direction`` that sees it unoccluded.

    Visibility: the surface depth along the ray from the camera centre to the
    point agrees with the point's distance within ``tolerance`` (relative).
    """
    d = direction / np.linalg.norm(direction)
    order = sorted(range(len(cameras)), key=lambda i: -float(d @ _unit(point - cameras[i].center)))
    for i in order:
        cam = cameras[i]
        uv, z = cam.project(point[None])
        if not (z[0] > 0 and 0 <= uv[0, 0] < cam.width and 0 <= uv[0, 1] < cam.height):
            continue
        dist = float(np.linalg.norm(point - cam.center))
        seen = centre_depth(cloud, ray_camera(cam.center, point - cam.center)[0])
        if seen is not None and abs(seen - dist) <= tolerance * dist:
            return Click(i, float(uv[0, 0]), float(uv[0, 1]))
    raise UserError(f"the clicked point {np.round(point, 3).tolist()} is not visible in any training view")


def _unit(v: np.ndarray) -> np.ndarray:
    return v / max(float(np.linalg.norm(v)), 1e-12)


# --------------------------------------------------------------------------- impulse → config


@dataclass
class Impulse:
    """The arrow gizmo and the impulse fields of the page."""

    direction: tuple[float, float, float] = (1.0, 0.0, 0.0)
    """World direction of the arrow (anchor at the object → tip)."""
    length: float = 1.0
    """Arrow length relative to its initial length: scales the force."""
    magnitude: float = 100.0
    """Force at the initial arrow length, in the config's units (as ``object_impulse``: kg·world unit/s² in
    world units, the grid's box in simulation units)."""
    start_time: float = 0.0
    duration: float = 0.04
    """Seconds the force acts; rounded to whole substeps."""
    material: str = "jelly"


def impulse_config(base: dict, impulse: Impulse, up: np.ndarray) -> dict:
    """``base`` with the material preset and one ``object_impulse`` in place of its pushes.

    A world-units config takes the arrow's world direction as it is. In simulation units the simulator's
    space is the world rotated so ``up`` is +z, scaled and shifted (``simulate.setup.derive_sim_space``):
    a world direction maps to ``rotation_between(up, z) @ d``; the scale is in the force's units.
    """
    if impulse.material not in MATERIALS:
        raise UserError(f"material {impulse.material!r}: choose one of {', '.join(MATERIALS)}")
    d = np.asarray(impulse.direction, dtype=np.float64)
    if not (np.isfinite(d).all() and np.linalg.norm(d) > 0):
        raise UserError("impulse: the arrow has no direction (its tip is on its anchor)")
    for name in ("length", "magnitude", "duration"):
        value = getattr(impulse, name)
        if not (math.isfinite(value) and value > 0):
            raise UserError(f"impulse {name} = {value} must be > 0")
    if not (math.isfinite(impulse.start_time) and impulse.start_time >= 0):
        raise UserError(f"impulse start time = {impulse.start_time} must be >= 0")
    cfg = copy.deepcopy(base)
    for key in ("material", "E", "nu", "density", "yield_stress", "friction_angle", "materials"):
        cfg.pop(key, None)
    cfg.update(MATERIALS[impulse.material])
    dt = float(cfg.get("substep_dt", 1e-4))
    d = d / np.linalg.norm(d)
    if parse_config(cfg).units == "simulation":
        R = rotation_between(torch.tensor(up, dtype=torch.float64), torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
        d = (R.double() @ torch.tensor(d)).numpy()
    force = impulse.magnitude * impulse.length * d
    bcs = [bc for bc in cfg.get("boundary_conditions", []) if bc.get("type") not in _PUSHES]
    bcs.append({"type": "object_impulse", "force": [float(v) for v in force],
                "num_dt": max(1, round(impulse.duration / dt)), "start_time": float(impulse.start_time)})
    cfg["boundary_conditions"] = bcs
    return cfg


# --------------------------------------------------------------------------- background jobs


@dataclass
class Job:
    """A stage running in a background thread; ``error`` holds a readable message instead of killing the server.

    The page polls ``state`` and ``progress``; nothing here blocks on the thread."""

    name: str
    progress_of: Callable[[], float] = lambda: 0.0
    state: str = "idle"  # idle | running | done | failed
    error: str | None = None
    result: object = None
    thread: threading.Thread | None = field(default=None, repr=False)

    def start(self, run: Callable[[], object], on_done: Callable[[object], None] | None = None) -> "Job":
        def body():
            try:
                self.result = run()
                if on_done is not None:
                    on_done(self.result)
                self.state = "done"
            except UserError as e:
                self.error, self.state = str(e), "failed"
            except Exception as e:  # a bug: keep the traceback in the log, the page shows one line
                log.warn(traceback.format_exc())
                self.error, self.state = f"{self.name} failed: {type(e).__name__}: {e}", "failed"

        self.state = "running"
        self.thread = threading.Thread(target=body, name=f"dgs-view-{self.name}", daemon=True)
        self.thread.start()
        return self

    @property
    def progress(self) -> float:
        return 1.0 if self.state == "done" else min(max(float(self.progress_of()), 0.0), 1.0)


# --------------------------------------------------------------------------- the controller


@dataclass
class ClickResult:
    point: np.ndarray | None  # [3] world surface point under the click
    click: Click | None  # the training-view pixel that Accept segments from
    selection: Selection | None  # on the current features; None before the workspace is segmented


class ViewerController:
    """Workspace state and the page's actions; every method is safe to call from viser's callback threads."""

    def __init__(self, workspace: str | Path, device: str = "cpu", seed: int = 0, fall_depth: float = 1.0):
        if not Path(workspace).is_dir():
            raise UserError(f"{workspace}: no such workspace folder")
        self.ws = Workspace(workspace, writable=True)
        scene_ply = self.ws.prepare.scene_ply
        if not scene_ply.is_file():
            raise UserError(f"{scene_ply}: not found; run dgs prepare on this workspace first")
        self.device, self.seed, self.fall_depth = device, seed, fall_depth
        self.cameras = self.ws.cameras()
        self.raw = read_ply(scene_ply).to(device)
        self.lock = threading.RLock()
        self.segment_config = self._segment_config()
        # the arrow starts pointing left in view 0 and half as much up: a sideways push alone is held by the
        # sticky support (the scene is a Dirichlet boundary), a lift gets the object off it
        left = -self.cameras[0].world_to_camera[0, :3]
        up = self.up
        self.impulse = Impulse(direction=tuple(float(v) for v in _unit(_unit(left - (left @ up) * up) + 0.5 * up)))
        self.last_click: tuple | None = None  # (ray camera, ray Click, ClickResult)
        self.selection = None
        self.jobs: dict[str, Job] = {}
        self.reload()

    # ---- workspace files
    def _segment_config(self):
        """The workspace's last segment config (report.json), so Accept replays its settings; else the defaults."""
        runs = [s for s in self.ws.read_report().get("stages", []) if s.get("stage") == "segment"]
        return SegmentConfig.from_json(runs[-1]["config"]) if runs else SegmentConfig(seed=self.seed)

    def reload(self) -> None:
        """(Re)read the segment and restore outputs that exist."""
        with self.lock:
            feats, head = self.ws.segment.features_ply, self.ws.segment.head
            self.model = self.features_cloud = None
            if feats.is_file() and head.is_file():
                self.features_cloud = read_ply(feats).to(self.device)
                f = self.features_cloud.extras.get("affinity")
                if f is None:
                    raise UserError(f"{feats}: has no affinity_* fields; rerun dgs segment")
                self.model = AffinityModel.from_head_json(f, json.loads(head.read_text()))
            obj = self.ws.segment.object_ply
            self.segment_object = read_ply(obj) if obj.is_file() else None
            self.restored = {}
            for name, p in (("scene", self.ws.restore.scene_ply), ("object", self.ws.restore.object_ply)):
                if p.is_file():
                    cloud = read_ply(p)
                    cloud.extras.pop("interior", None)  # G_O's interior Gaussians render too (simulate.stage)
                    self.restored[name] = cloud

    @property
    def up(self) -> np.ndarray:
        """World up: against the segment stage's gravity, else the training cameras' mean −y axis."""
        if self.ws.segment.support_json.is_file():
            return -self.ws.segment.support().gravity
        return _unit(-np.mean([c.world_to_camera[1, :3] for c in self.cameras], axis=0))

    def view_cloud(self, view: str) -> tuple[GaussianCloud, torch.Tensor | None]:
        """The Gaussians of a page view and the mask to tint (segmented view), or UserError naming the missing stage."""
        with self.lock:
            if view == "raw":
                return self.raw, None
            if view == "segmented":
                if self.features_cloud is None:
                    raise UserError("segmented view: no segment/features.ply yet; click the object and Accept")
                mask = self.selection.mask if self.selection is not None else self._saved_object_mask()
                return self.features_cloud, mask
            if view in ("restored scene", "restored object"):
                key = view.split()[1]
                if key not in self.restored:
                    raise UserError(f"{view} view: no restore/{key}.ply yet; run dgs decouple on this workspace")
                return self.restored[key], None
            raise UserError(f"view {view!r}: choose one of {', '.join(VIEWS)}")

    def _saved_object_mask(self) -> torch.Tensor | None:
        """The accepted selection as a mask on features.ply: its Gaussians whose centres are in object.ply."""
        if self.segment_object is None:
            return None
        obj = {tuple(p) for p in self.segment_object.means.cpu().numpy().tolist()}
        return torch.tensor([tuple(p) in obj for p in self.features_cloud.means.cpu().numpy().tolist()])

    def object_centre(self) -> np.ndarray | None:
        """Where the impulse arrow is anchored: the current selection, else the restored or segmented object."""
        with self.lock:
            if self.selection is not None:
                return self.features_cloud.means[self.selection.mask].mean(0).cpu().double().numpy()
            for cloud in (self.restored.get("object"), self.segment_object):
                if cloud is not None:
                    return cloud.means.mean(0).cpu().double().numpy()
            return None

    def camera_view(self, i: int) -> dict:
        """Training camera ``i`` as a viewer pose: position, look-at point, up (−y) and vertical fov (radians)."""
        cam = self.cameras[i]
        return {"position": cam.center, "look_at": cam.center + cam.forward, "up": -cam.world_to_camera[1, :3],
                "fov": float(2 * np.arctan(cam.height / (2 * cam.fy)))}

    def initial_view(self, i: int = 0, back_off: float = 2.0, lift: float = 0.4) -> dict:
        """The page's first view: looking at the object from ``back_off`` times camera ``i``'s distance, raised by
        ``lift`` times that distance along up, so camera ``i``'s own frustum is not in front of the object."""
        pose = self.camera_view(i)
        target = self.object_centre()
        if target is not None:
            offset = pose["position"] - target
            pose["position"] = target + back_off * offset + lift * np.linalg.norm(offset) * self.up
            pose["look_at"] = target
        return pose

    # ---- click → selection
    def click(self, origin, direction) -> ClickResult:
        """A click ray from the page: the surface point, its training-view pixel and the live selection."""
        cam, ray_click = ray_camera(origin, direction)
        with self.lock:
            cloud = self.features_cloud if self.features_cloud is not None else self.raw
            depth = centre_depth(cloud, cam)
            if depth is None:
                raise UserError("the click hits no surface; click on the object")
            point = cam.center + depth * cam.forward
            tclick = training_click(cloud, self.cameras, point, cam.forward, self.segment_config.lift_depth_tolerance)
            sel = self._select(cam, ray_click) if self.model is not None else None
            self.selection = sel
            result = ClickResult(point, tclick, sel)
            self.last_click = (cam, ray_click, result)
            return result

    def _select(self, cam: Camera, ray_click: Click) -> Selection:
        """``dgs segment --click``'s own selection, with the click as the ray camera's centre pixel."""
        return select_object(self.features_cloud, self.model, [cam], [ray_click], self.segment_config)

    def set_tau(self, tau: float) -> Selection | None:
        """The similarity slider: same click, new τ; returns the new selection (None before any click)."""
        config = dataclasses.replace(self.segment_config, tau=float(tau))
        config.validate()
        with self.lock:
            self.segment_config = config
            if self.last_click is None or self.model is None:
                return None
            cam, ray_click, result = self.last_click
            self.selection = result.selection = self._select(cam, ray_click)
            return self.selection

    def segment_command(self) -> str:
        """The CLI line Accept is equivalent to."""
        if self.last_click is None:
            raise UserError("click the object first")
        c = self.last_click[2].click
        return f"dgs segment {self.ws.root} --click {c.view}:{c.x:.1f},{c.y:.1f} --tau {self.segment_config.tau:g}"

    def accept(self) -> Job:
        """Run the segment stage from the clicked training-view pixel (``dgs segment --click``) in the background."""
        if self.last_click is None:
            raise UserError("click the object first")
        self._check_idle()
        c, config = self.last_click[2].click, self.segment_config

        def run():  # reads and writes files only: clicks keep working on the old features meanwhile
            return segment(self.ws.root, ClickGrabCut([c], out_dir=self.ws.segment.click_masks),
                           config, clicks=[c], device=self.device, cameras=self.cameras)

        def done(_):
            with self.lock:
                self.selection, self.last_click = None, None
                self.reload()

        job = self.jobs["segment"] = Job("segment")
        return job.start(run, done)

    def _check_idle(self) -> None:
        busy = [j.name for j in self.jobs.values() if j.state == "running"]
        if busy:
            raise UserError(f"{busy[0]} is still running; wait for it to finish")

    # ---- impulse → simulate
    def base_config(self) -> dict:
        """The workspace's simulate/sim.json (e.g. the demo's, with its colliders), else a default grid."""
        path = self.ws.simulate.config
        return json.loads(path.read_text()) if path.is_file() else copy.deepcopy(DEFAULT_SIM)

    def suggested_magnitude(self, duration: float, speed: float = 2.0) -> float:
        """A force that changes the restored object's speed by about ``speed`` units/s (world units in a world-units
        config, the grid's in simulation units) in ``duration``.

        Mass = density · Σ particle volumes, with the particles, the world→grid map and the metres per world
        unit built by the simulate stage's own functions (the derived sim area, as without a ``sim_area`` key);
        in world units the volume is in m³ and the mass in kg. The default without restore outputs.
        """
        cfg = self.sim_config()
        if "object" not in self.restored or not duration > 0:
            return Impulse.magnitude
        inputs = workspace_inputs(self.ws.root)
        obj = inputs.objects[0]
        pts = obj.cloud.means if obj.interior is None else torch.cat([obj.cloud.means, obj.interior])
        grid_lim, n_grid = float(cfg.get("grid_lim", 1.0)), int(cfg.get("n_grid", 64))
        space = derive_sim_space(pts.float(), torch.tensor(self.up, dtype=torch.float32), grid_lim, n_grid,
                                 fall_depth=self.fall_depth)
        volume = float(build_particles(space.to_sim(pts.float()), None, grid_lim / n_grid).vol.sum())
        parsed = parse_config(cfg)
        if parsed.units == "world":  # box volume → m³
            metres, _ = scale_of(inputs, pts, self.up, parsed.metres_per_unit, "the config's metres_per_unit")
            volume *= (metres / space.scale) ** 3
        return float(cfg["density"]) * volume * speed / duration

    def sim_config(self) -> dict:
        return impulse_config(self.base_config(), self.impulse, self.up)

    def save_config(self) -> tuple[Path, str]:
        """Write view/sim.json and return it with the command line that reproduces the run."""
        cfg = self.sim_config()
        path = self.ws.view.config
        parse_config(cfg, str(path))
        write_json(path, cfg)
        out = self.ws.view.simulate.dir
        return path, (f"dgs simulate {self.ws.root} --config {path} --out {out} --ply-every 1 "
                      f"--fall-depth {self.fall_depth:g} --seed {self.seed}")

    def simulate(self, render_size: int = 160) -> Job:
        """The simulate stage on the restored object with the arrow's impulse, writing a frame PLY per frame."""
        self._check_idle()
        for key in ("scene", "object"):
            if key not in self.restored:
                raise UserError(f"simulate: no restore/{key}.ply yet; run dgs decouple on this workspace")
        path, _ = self.save_config()
        cfg_json = json.loads(path.read_text())
        cfg = parse_config(cfg_json, str(path))
        out = self.ws.view.simulate
        running = staged_files(out.dir)  # the run's frames appear in out.dir when it completes
        total = cfg.frame_num + 1

        def run():
            return simulate_stage(cfg, out=out.dir, workspace=self.ws.root,
                                  render=RenderOptions(width=render_size, height=render_size, ply_every=1),
                                  device=self.device, fall_depth=self.fall_depth, seed=self.seed, config_json=cfg_json)

        job = self.jobs["simulate"] = Job("simulate", lambda: len(running.frame_plys()) / total)
        return job.start(run)

    def frames(self) -> list[GaussianCloud]:
        """The last run's object per frame (world frame), in order."""
        return [read_ply(p) for p in self.ws.view.simulate.frame_plys()]
