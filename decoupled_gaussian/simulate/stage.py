"""The simulate stage: restored object(s) in the restored scene → frames, MP4 and per-frame PLYs (paper §4.3).

Three ways in, one run:

- a workspace: the restore stage's object, its dense interior points and the
  restored scene, with gravity from the segment stage's support plane;
- bring-your-own PLYs (``--object`` repeatable, ``--scene``), e.g. the
  official DecoupledGaussian releases; gravity is the config's ``g``;
- cross-scene insertion (``--into``): the object(s) moved into another scene,
  resting on that scene's support plane found by RANSAC (the paper's
  TRUCK-in-BICYCLE case).

Every object joins one grid (so objects collide), a config in world units is
converted into the grid's box (:mod:`~decoupled_gaussian.simulate.units`) with a
known number of metres per world unit (:func:`scale_of`), the scene's Gaussians become
Dirichlet nodes, and the object Gaussians follow their particles (centre,
Σ = FΣ₀Fᵀ, SH rotated by F's polar rotation). Outputs, in the input's world
frame, are a :class:`~decoupled_gaussian.workspace.SimulateFiles` folder: the
video, a contact sheet, frame PLYs (INRIA layout, frame 0 = initial state) and
a JSON summary.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from decoupled_gaussian import log
from decoupled_gaussian.cameras import Camera
from decoupled_gaussian.errors import UserError
from decoupled_gaussian.gaussians import GaussianCloud
from decoupled_gaussian.io.atomic import StagedOutputs, write_json
from decoupled_gaussian.io.images import write_contact_sheet
from decoupled_gaussian.io.ply import read_ply, write_ply
from decoupled_gaussian.simulate.boundary import BoundingBox
from decoupled_gaussian.simulate.checks import check_memory, check_time_step
from decoupled_gaussian.simulate.config import SimConfig, simulate_config
from decoupled_gaussian.simulate.kinematics import deformed_cloud
from decoupled_gaussian.simulate.setup import (
    SimSpace,
    build_particles,
    derive_sim_space,
    has_extent,
    rotation_between,
)
from decoupled_gaussian.simulate.solver import FrameState, Particles, default_p2g_parts
from decoupled_gaussian.simulate.units import BoxUnits, config_in_box, gravity_magnitude
from decoupled_gaussian.simulate.video import (
    FrameCameras,
    RenderOptions,
    VideoWriter,
    orbit_cameras,
    render_frame,
    sheet_indices,
)
from decoupled_gaussian.support import SupportSearch, fit_support_plane
from decoupled_gaussian.workspace import SimulateFiles, Workspace, read_interior, require_file, stage_entry

ASSUMED_OBJECT_HEIGHT_M = 0.3
"""Metres an object of unknown scale is taken to stand, along up (see :func:`scale_of`).

A capture's world unit is arbitrary (COLMAP's is the first camera baseline). The objects these
pipelines decouple are tabletop things shot from arm's length (the paper's bonsai, vase, toy truck,
LEGO, figure): 0.1-0.5 m tall. 0.3 m lies in the middle, so the guess is off by at most a factor of
about 2, which changes fall times by at most about 1.4x; the message says how to set it.
"""

SIMULATION_STAGE = "simulation"
"""The name of the hidden folder a run writes in: OUT/.simulation.partial (:func:`staged_outputs`)."""

SCENE_CONTACT_DROP = 1.5
"""Scene points are lowered by this many cells (along gravity) before they mark Dirichlet nodes.

A particle at height x (in cells) feels a node at height k once x < k + 1.5 (its quadratic
B-spline stencil reaches 1.5 cells). Nodes marked at the surface itself would hold an object
1–1.5 cells above the real surface and glue a resting object's bottom layer to it; lowered
by 1.5 cells, contact starts at the surface and a resting object can still be lifted off.
"""


@dataclass
class SimObject:
    """One object to simulate, in world coordinates."""

    cloud: GaussianCloud  # rendered Gaussians
    interior: torch.Tensor | None = None  # [M, 3] dense interior points: simulated, not rendered
    name: str = "object"


@dataclass
class SimInputs:
    """Everything a run needs besides the config, in the input's world frame."""

    objects: list[SimObject]
    scene: GaussianCloud | None
    up: np.ndarray  # [3] unit; gravity acts along −up
    cameras: list[Camera] = field(default_factory=list)
    plane: tuple[np.ndarray, float] | None = None  # support plane nᵀx + d = 0, n = up side, when known
    metres_per_unit: float | None = None
    """The scale the input declares (a synthetic scene's dataset is in metres), when it declares one."""


@dataclass
class Placement:
    """Where an inserted object goes in the target scene (world units of the target)."""

    position: tuple[float, float, float]
    """Target of the object's base point (centre of its footprint, at its lowest point along up)."""
    yaw_deg: float = 0.0
    """Turn about the target's up direction."""
    scale: float = 1.0
    rest_on_plane: bool = True
    """Move the base along the plane normal onto the target's support plane (else keep the given height)."""


@dataclass
class SimulateResult:
    out_dir: Path
    video: Path
    contact_sheet: Path
    frame_plys: list[Path]
    n_frames: int
    metrics: dict


# --------------------------------------------------------------------------- inputs


def workspace_inputs(workspace: str | Path) -> SimInputs:
    """The restored object, its interior, the restored scene, gravity and cameras of a workspace."""
    ws = Workspace(workspace)
    restored = ws.restore.read()
    normal, offset, gravity = ws.segment.support()
    dataset, _ = ws.dataset()
    return SimInputs([SimObject(restored.object, restored.interior, "object")], restored.scene, -gravity,
                     ws.cameras(), plane=(normal, offset), metres_per_unit=declared_metres_per_unit(dataset.meta))


def declared_metres_per_unit(meta: dict) -> float | None:
    """The dataset's own scale: the synthetic scenes (:mod:`decoupled_gaussian.synthetic`) are in metres and say so
    in their dataset.json's ``meta.benchmark_scene.units``; a capture declares nothing."""
    scene = meta.get("benchmark_scene")
    return 1.0 if isinstance(scene, dict) and scene.get("units") == "metres" else None


def ply_inputs(object_paths: list[Path], scene_path: Path | None, up: np.ndarray,
               interior_paths: list[Path] = ()) -> SimInputs:
    """Bring-your-own PLYs: objects (with optional interior .npy files, one per object) and a scene."""
    if not object_paths:
        raise UserError("--object: give at least one object PLY")
    if interior_paths and len(interior_paths) != len(object_paths):
        raise UserError(f"--interior: {len(interior_paths)} files for {len(object_paths)} --object PLYs; "
                        "give one per object")
    objects = []
    for i, p in enumerate(object_paths):
        interior = read_interior(require_file(Path(interior_paths[i]), "--interior")) if interior_paths else None
        objects.append(SimObject(read_ply(require_file(Path(p), "--object")), interior, Path(p).stem))
    scene = read_ply(require_file(Path(scene_path), "--scene")) if scene_path is not None else None
    return SimInputs(objects, scene, np.asarray(up, dtype=np.float64))


# --------------------------------------------------------------------------- insertion


def _object_points(objects: list[SimObject]) -> torch.Tensor:  # [N, 3] every Gaussian centre and interior point
    return torch.cat([o.cloud.means.detach().float().cpu() for o in objects]
                     + [o.interior.float().cpu() for o in objects if o.interior is not None])


def base_point(points: np.ndarray, up: np.ndarray) -> np.ndarray:
    """The centroid moved down along up to the lowest point: where the object touches a floor below it.

    The centroid (not a bounding box) keeps it independent of the yaw.
    """
    c = points.mean(0)
    return c + (float((points @ up).min()) - float(c @ up)) * up


def placement_transform(points: np.ndarray, src_up: np.ndarray, plane: tuple[np.ndarray, float],
                        placement: Placement) -> tuple[np.ndarray, np.ndarray, float]:
    """(R, t, s) with x ↦ s R x + t: source up onto the plane normal, yaw about it, base onto the pose."""
    n, d = plane
    if not placement.scale > 0 or not math.isfinite(placement.scale):
        raise UserError(f"--object-scale = {placement.scale} must be > 0")
    R_up = rotation_between(torch.tensor(src_up), torch.tensor(n)).numpy()
    a = math.radians(placement.yaw_deg)
    K = np.array([[0, -n[2], n[1]], [n[2], 0, -n[0]], [-n[1], n[0], 0]])
    R = (np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K) @ R_up
    s = placement.scale
    base = base_point(s * points @ R.T, n)
    target = np.asarray(placement.position, dtype=np.float64)
    height = float(target @ n + d)
    if placement.rest_on_plane:
        target = target - height * n
    elif height < 0:
        raise UserError(f"--object-pose {tuple(placement.position)} is {-height:.3g} below the target's support plane; "
                        "raise its height or let it rest on the plane")
    return R, target - base, s


def insert_objects(objects: list[SimObject], src_up: np.ndarray, plane: tuple[np.ndarray, float],
                   placement: Placement) -> list[SimObject]:
    """The objects moved as one rigid group (their relative layout kept); SH rotate with them."""
    pts = _object_points(objects).double().numpy()
    R, t, s = placement_transform(pts, src_up, plane, placement)
    Rt, tt = torch.tensor(R, dtype=torch.float32), torch.tensor(t, dtype=torch.float32)
    out = []
    for o in objects:
        interior = (None if o.interior is None
                    else (s * o.interior.double() @ torch.tensor(R).T + torch.tensor(t)).float())
        out.append(SimObject(o.cloud.transform(Rt, tt, s), interior, o.name))
    return out


def fill_objects(objects: list[SimObject], render_fill: bool) -> list[SimObject]:
    """Config key particle_filling: objects without interior points get PhysGaussian-style filling."""
    from .filling import PhysGaussianFill, physgaussian_object

    out = []
    for o in objects:
        if o.interior is not None and len(o.interior):
            log.info(f"particle_filling: {o.name!r} already has {len(o.interior)} interior points; not refilled")
            out.append(o)
            continue
        filled = physgaussian_object(o.cloud, PhysGaussianFill(render_fill=render_fill))
        added = len(filled.interior) if not render_fill else len(filled.cloud) - len(o.cloud)
        log.info(f"particle_filling: {added} interior particles added to {o.name!r}")
        out.append(SimObject(filled.cloud, filled.interior if len(filled.interior) else None, o.name))
    return out


def offset_objects(objects: list[SimObject], offset: tuple[float, float, float]) -> list[SimObject]:
    """The objects (and their interior points) translated in world coordinates (config key z_offset)."""
    t = torch.tensor(offset, dtype=torch.float32)
    return [SimObject(dataclasses.replace(o.cloud, means=o.cloud.means + t.to(o.cloud.means)),
                      None if o.interior is None else o.interior + t, o.name)
            for o in objects]


def target_scene(into: Path, near: np.ndarray, up_guess: np.ndarray, seed: int = 0
                 ) -> tuple[GaussianCloud, tuple[np.ndarray, float], list[Camera], float | None]:
    """The scene to insert into, its support plane, cameras and declared metres per unit: a workspace
    (support.json, its dataset's scale) or a PLY (RANSAC, no scale).

    Either way the scene must hold Gaussians under the placed object (:func:`scene_beneath`). For a PLY the plane
    is fit by RANSAC among the scene Gaussians around `near` (the placed object's points, first moved along
    `up_guess` to the height of the scene beneath them, so a pose in the air still finds the surface under it);
    its normal is oriented to the `up_guess` side.
    """
    into = Path(into)
    cfg = SupportSearch(seed=seed)  # the segment stage's defaults
    if into.is_dir():
        inputs = workspace_inputs(into)
        scene_beneath(inputs.scene, near, inputs.plane[0], into, cfg)
        return inputs.scene, inputs.plane, inputs.cameras, inputs.metres_per_unit
    scene = read_ply(require_file(into, "--into: a workspace folder or a scene PLY"))
    pts = scene.means.detach().double().cpu().numpy()
    solid = scene.opacities.detach().cpu().numpy() >= cfg.min_plane_opacity
    extent = float(np.linalg.norm(pts.max(0) - pts.min(0)))
    beneath = scene_beneath(scene, near, up_guess, into, cfg)
    near = near + (float(np.median(pts[beneath] @ up_guess)) - float((near @ up_guess).min())) * up_guess
    above = near.mean(0) + extent * up_guess  # a viewpoint on the 'up' side orients the normal
    plane = fit_support_plane(pts[solid], near, above[None], extent, cfg)
    return scene, (plane.normal, plane.offset), [], None


def scene_beneath(scene: GaussianCloud, near: np.ndarray, up: np.ndarray, into: Path, cfg: SupportSearch
                  ) -> np.ndarray:
    """[M] bool: the scene's solid Gaussians under the placed object's points `near` [N, 3] along `up`, within
    ``cfg.footprint_scale`` times its radius of its centre; a UserError naming --object-pose when there are none
    (the object would be simulated away from the scene, touching nothing of it)."""
    pts = scene.means.detach().double().cpu().numpy()
    solid = scene.opacities.detach().cpu().numpy() >= cfg.min_plane_opacity
    centre = near.mean(0)
    radius = max(float(np.linalg.norm(near - centre, axis=1).max()), 1e-9)
    flat = pts - np.outer(pts @ up - centre @ up, up)  # scene points moved to the object's height
    beneath = solid & (np.linalg.norm(flat - centre, axis=1) <= cfg.footprint_scale * radius)
    if not beneath.any():
        raise UserError(f"--object-pose: no scene Gaussians of {into} lie under the object (within "
                        f"{cfg.footprint_scale}x its radius along the up direction)")
    return beneath


# --------------------------------------------------------------------------- the run


def _sim_area_space(cfg: SimConfig, pts: torch.Tensor, up: np.ndarray, padding: int, fall_depth: float) -> SimSpace:
    """The world→grid map: the config's sim_area fitted into the grid, or the derived area (§4.3)."""
    o = cfg.options
    up_t = torch.tensor(up, dtype=torch.float32)
    if cfg.sim_area is None:
        return derive_sim_space(pts, up_t, o.grid_lim, o.n_grid, padding=padding, fall_depth=fall_depth)
    outside = ~in_sim_area(cfg, pts)
    if outside.any():
        bmin = ", ".join(f"{v:.3g}" for v in pts.min(0).values.tolist())
        bmax = ", ".join(f"{v:.3g}" for v in pts.max(0).values.tolist())
        raise UserError(f"sim_area = {cfg.sim_area} does not contain the object: {int(outside.sum())} of {len(pts)} "
                        f"points lie outside (object bbox [{bmin}] to [{bmax}]); enlarge sim_area or remove it")
    lo, hi = torch.tensor(cfg.sim_area[0::2]), torch.tensor(cfg.sim_area[1::2])
    corners = torch.stack(torch.meshgrid(*[torch.stack([lo[i], hi[i]]) for i in range(3)], indexing="ij"), -1)
    corners = corners.reshape(-1, 3).double()
    if cfg.rotation is not None:  # the box is axis-aligned in the config frame; its world corners
        corners = corners @ torch.tensor(cfg.rotation, dtype=torch.float64)
    return derive_sim_space(corners.float(), up_t, o.grid_lim, o.n_grid, padding=padding, margin=0.0,
                            fall_depth=0.0)


def in_sim_area(cfg: SimConfig, world: torch.Tensor) -> torch.Tensor:
    """[N] bool: which world points lie in the config's sim_area (given in the rotated config frame)."""
    lo, hi = torch.tensor(cfg.sim_area[0::2]), torch.tensor(cfg.sim_area[1::2])
    p = cfg.to_config_frame(world.double()).float()
    return ((p >= lo) & (p <= hi)).all(dim=1)


SPARSE_NODE_SHARE = 0.1
"""A node that fewer scene points mark than this share of what marks a typical scene point's node (the median over
the points, not over the nodes: most of a room's nodes hold a few far, big Gaussians) is no boundary."""


def scene_dirichlet_points(scene_sim: torch.Tensor, object_sim: torch.Tensor, dx: float,
                           off_support: torch.Tensor | None = None) -> tuple[torch.Tensor, int, int]:
    """Scene points that mark Dirichlet nodes, how many were dropped because the object owns their node, and how
    many because too few mark theirs.

    Points are lowered by SCENE_CONTACT_DROP cells (simulation z is up). The object owns the nodes its
    particles are nearest to at t = 0 and their horizontal neighbours: scene Gaussians there are
    segmentation leftovers inside or around the restored object (a restore that left a shell of object
    Gaussians in the scene would otherwise pin the object in place). Nodes below the object are never
    owned, so the surface it rests on stays a boundary. That holds for the support only: a scene point away from
    it (``off_support [K]``, given when the support plane is known) is the object's too when it lies, where it
    is and not lowered, in a node of the object's or next to one in any direction. Lowered, such a leftover
    under the object marked the node below the object's: the fox's head, on a wall, sat on 36 faint dark
    Gaussians that lay up to 0.24 units (half a cell) under its snout.

    A reconstructed surface crowds the nodes it crosses (the fox's wall at 64³: 13 or more Gaussians in the
    node of 99 % of its points; a scene point's node holds 205 in the median); a node that only a few mark
    (under :data:`SPARSE_NODE_SHARE` of that median) holds floaters or leftovers of the object beyond the
    nodes it owns. Sticky, they stopped the fox's head in mid-air: 17 leftover fur Gaussians 1.4–2.4 units in
    front of the wall, in nodes of 1–6, held it where the kick off the wall had carried it.
    """
    lowered = scene_sim - torch.tensor([0.0, 0.0, SCENE_CONTACT_DROP * dx])
    obj = torch.round(object_sim.to(lowered) / dx).long()
    pts = torch.round(lowered / dx).long()
    at = torch.round(scene_sim / dx).long()  # the nodes the points lie in, not lowered
    every = torch.cat([obj, pts, at])
    lo = every.min(0).values - 1
    obj, pts, at = obj - lo, pts - lo, at - lo
    occupied = torch.zeros((every.max(0).values - lo + 2).tolist())
    occupied[obj[:, 0], obj[:, 1], obj[:, 2]] = 1.0
    owned = torch.nn.functional.max_pool3d(occupied[None, None], (3, 3, 1), stride=1, padding=(1, 1, 0))[0, 0] > 0
    inside = owned[pts[:, 0], pts[:, 1], pts[:, 2]]
    if off_support is not None and off_support.any():
        near = torch.nn.functional.max_pool3d(occupied[None, None], 3, stride=1, padding=1)[0, 0] > 0
        inside |= off_support.to(inside.device) & near[at[:, 0], at[:, 1], at[:, 2]]
    kept = pts[~inside]
    if not len(kept):
        return lowered[~inside], int(inside.sum()), 0
    _, node, count = torch.unique(kept, dim=0, return_inverse=True, return_counts=True)
    marked = count[node]  # per kept point: how many kept points mark its node
    sparse = marked < max(1, int(SPARSE_NODE_SHARE * float(marked.float().median())))
    return lowered[~inside][~sparse], int(inside.sum()), int(sparse.sum())


def _frame_cloud(cloud0_sim: GaussianCloud, solver, space: SimSpace) -> GaussianCloud:
    """The rendered Gaussians at the solver's current state, in world coordinates."""
    n = len(cloud0_sim)
    x = solver.in_input_order(solver.x)[:n]
    F = solver.in_input_order(solver.F)[:n]
    return space.cloud_to_world(deformed_cloud(cloud0_sim, x.to(cloud0_sim.means), F.to(cloud0_sim.means)))


@dataclass
class ObjectParticles:
    """Every object's rendered Gaussians and interior points, as one set of particles (object id = list index)."""

    names: list[str]
    cloud: GaussianCloud  # the Gaussians above the opacity threshold, without extras, on the CPU
    interior: torch.Tensor | None  # [M, 3] simulated, not rendered
    object_id: torch.Tensor  # [N + M] int32, the Gaussians' first

    @property
    def points(self) -> torch.Tensor:  # [N + M, 3]
        return self.cloud.means if self.interior is None else torch.cat([self.cloud.means, self.interior])


@dataclass
class SceneBoundary:
    """The scene: rendered behind the objects, and its points that mark Dirichlet nodes (none without a scene)."""

    cloud: GaussianCloud | None  # without extras, on the CPU
    points: torch.Tensor | None  # [K, 3] in simulation coordinates
    inside_object: int = 0  # scene points dropped because the object owns their node
    sparse: int = 0  # scene points dropped because too few mark their node (floaters)


def gather_objects(objects: list[SimObject], opacity_threshold: float) -> ObjectParticles:
    """The objects' Gaussians above ``opacity_threshold`` and their interior points, concatenated."""
    names, clouds, interiors, ids_g, ids_i = [], [], [], [], []
    for k, o in enumerate(objects):
        keep = o.cloud.opacities.detach() > opacity_threshold
        if not keep.any():
            raise UserError(f"opacity_threshold = {opacity_threshold}: object {o.name!r} has no Gaussian above it")
        c = o.cloud.subset(keep).without_extras().detach().to("cpu")
        clouds.append(c)
        ids_g.append(torch.full((len(c),), k, dtype=torch.int32))
        if o.interior is not None and len(o.interior):
            interiors.append(o.interior.float().cpu())
            ids_i.append(torch.full((len(o.interior),), k, dtype=torch.int32))
        names.append(o.name)
    return ObjectParticles(names, GaussianCloud.concat(clouds), torch.cat(interiors) if interiors else None,
                           torch.cat(ids_g + ids_i))


def _grid_padding(cfg: SimConfig) -> int:
    """Cells of room between the derived simulation area and the grid's walls: the bounding box's, at least 2;
    without walls 3, or the 2 that an 8- or 9-cell grid leaves (see checks.check_padding)."""
    bbox = next((bc for bc in cfg.boundary_conditions if isinstance(bc, BoundingBox)), None)
    return max(bbox.padding if bbox else min(3, cfg.options.n_grid // 2 - 2), 2)


def scale_of(inputs: SimInputs, points: torch.Tensor, up: np.ndarray, metres_per_unit: float | None = None,
             source: str = "--metres-per-unit") -> tuple[float, str]:
    """Metres per world unit and where the value came from: the given one (``source``), the dataset's, or the
    assumption that the object (``points``) stands ASSUMED_OBJECT_HEIGHT_M tall along up (then one line says so)."""
    if metres_per_unit is not None:
        if not (metres_per_unit > 0 and math.isfinite(metres_per_unit)):
            raise UserError(f"{source} = {metres_per_unit} must be > 0")
        return float(metres_per_unit), source
    if inputs.metres_per_unit is not None:
        return inputs.metres_per_unit, "the dataset (a metric synthetic scene)"
    heights = points.double().numpy() @ up
    height = float(heights.max() - heights.min())
    if not height > 0:
        raise UserError("simulate: the object has no height along up to estimate its scale from; "
                        "set --metres-per-unit")
    log.info(f"assuming the object is {ASSUMED_OBJECT_HEIGHT_M} m tall ({height:.3g} world units); "
             "set --metres-per-unit to change")
    return ASSUMED_OBJECT_HEIGHT_M / height, f"assumed: the object is {ASSUMED_OBJECT_HEIGHT_M} m tall"


def check_metres_per_unit_flag(cfg: SimConfig, metres_per_unit: float | None) -> None:
    """--metres-per-unit means nothing to a config in simulation units: refuse it (before a long dgs run)."""
    if metres_per_unit is not None and cfg.units == "simulation":
        raise UserError(f"--metres-per-unit applies to \"units\": \"world\"; this config is in simulation units "
                        f"({cfg.units_reason})")


def box_config(cfg: SimConfig, inputs: SimInputs, points: torch.Tensor, up: np.ndarray, space: SimSpace,
               metres_per_unit: float | None = None) -> tuple[SimConfig, dict]:
    """The config in the grid's box units, and the record of the units for simulation.json.

    A world-units config's substep is checked against the elastic bound in metres first, so a refusal
    names the real cell size and density.
    """
    record = {"units": cfg.units, "why": cfg.units_reason}
    check_metres_per_unit_flag(cfg, metres_per_unit)
    if cfg.units == "simulation":
        return config_in_box(cfg, None), {**record, "metres_per_unit": None}
    given = ((metres_per_unit, "--metres-per-unit") if metres_per_unit is not None
             else (cfg.metres_per_unit, "the config's metres_per_unit"))
    m, source = scale_of(inputs, points, up, *given)
    units = BoxUnits(space, m)
    dx_m = cfg.options.dx * units.metres_per_box_unit
    check_time_step(cfg.options.dt, cfg.materials, dx_m, torch.zeros(1, 3), cfg.options.cfl_safety)
    record.update(metres_per_unit=m, metres_per_unit_source=source, metres_per_box_unit=units.metres_per_box_unit,
                  cell_size_m=dx_m, gravity_world_units_per_s2=gravity_magnitude(cfg, m))
    return config_in_box(cfg, units), record


SUPPORT_REACH_CELLS = 2.0
"""Scene points farther than this many cells off the support plane are not the surface the object rests on
(:func:`scene_dirichlet_points`): beyond the 1.5 cells a particle's stencil reaches, with half a node to spare."""


def scene_boundary(scene: GaussianCloud | None, space: SimSpace, cfg: SimConfig, object_sim: torch.Tensor,
                   plane: tuple[np.ndarray, float] | None = None) -> SceneBoundary:
    """The scene's visible Gaussians inside the grid (and the sim_area) as Dirichlet points (§4.3); ``plane``
    (nᵀx + d = 0, world) is the support, when known."""
    if scene is None:
        return SceneBoundary(None, None)
    scene = scene.without_extras().detach().to("cpu")
    visible = scene.means[scene.opacities > cfg.opacity_threshold]
    s = space.to_sim(visible)
    inside = ((s >= 0) & (s <= cfg.options.grid_lim)).all(dim=1)
    if cfg.sim_area is not None:
        inside &= in_sim_area(cfg, visible)
    off_support = None
    if plane is not None:
        n, d = plane
        cells = torch.abs(visible[inside].double() @ torch.as_tensor(n, dtype=torch.float64) + d) * space.scale
        off_support = cells / cfg.options.dx > SUPPORT_REACH_CELLS
    return SceneBoundary(scene, *scene_dirichlet_points(s[inside], object_sim, cfg.options.dx, off_support))


def frame_cameras(inputs: SimInputs, cfg: SimConfig, objects: ObjectParticles, up: np.ndarray, n_frames: int,
                  render: RenderOptions) -> FrameCameras:
    """One camera per frame on the config's orbit around its ``look_at`` point (default: the objects' centre), at
    the reference camera's distance from it (the input's camera ``default_camera_index``), or three object sizes
    away without cameras; with the config's ``follow`` each pans and tilts about its centre (levelled on ``up``)
    to keep the object in view as the frames are rendered (:class:`~decoupled_gaussian.simulate.video.FrameCameras`)."""
    centre = (objects.cloud.means.mean(0).double().numpy() if cfg.camera.look_at is None
              else np.asarray(cfg.camera.look_at, dtype=np.float64))
    reference = None
    if inputs.cameras:
        idx = cfg.camera.default_camera_index
        if idx >= len(inputs.cameras):
            raise UserError(f"default_camera_index = {idx} but there are {len(inputs.cameras)} cameras")
        reference = inputs.cameras[max(idx, 0)]
    pts = objects.points
    if reference is None and cfg.camera.init_radius == 0 and not has_extent(pts):
        raise UserError(f"simulate: the object has no extent (its {len(pts)} point(s) lie at one point) for the orbit "
                        "camera's distance (3 object sizes without cameras); set init_radius in the config")
    radius = (np.linalg.norm(reference.center - centre) if reference is not None
              else 3.0 * float((pts.max(0).values - pts.min(0).values).norm()))
    return FrameCameras(orbit_cameras(cfg.camera, n_frames, centre, up, radius, reference, render),
                        cfg.camera.follow, cfg.frame_dt, up)


class FrameRecorder:
    """The run's ``on_frame``: each frame rendered into the video, kept for the contact sheet when picked and
    written as a PLY every ``ply_every`` frames; with the centre of mass and the seconds spent simulating
    (between frames) and rendering. Each frame's camera comes from ``cameras`` given that frame's centre of mass
    (the follow camera needs it), so the video and the contact sheet show the same images."""

    def __init__(self, files: SimulateFiles, video: VideoWriter, bar: log.Bar, cloud0_sim: GaussianCloud,
                 space: SimSpace, scene: GaussianCloud | None, cameras: FrameCameras, render: RenderOptions,
                 device: str, up: np.ndarray):
        self.files, self.video, self.bar = files, video, bar
        self.cloud0_sim, self.space, self.scene, self.cameras = cloud0_sim, space, scene, cameras
        self.render, self.device, self.up = render, device, torch.from_numpy(up)
        self.background = tuple(float(c) for c in render.background)
        self.picks = set(sheet_indices(len(cameras), render.contact_frames))
        self.sheet: dict[int, np.ndarray] = {}
        self.plys: list[Path] = []
        self.com: list[torch.Tensor] = []
        self.lowest = math.inf
        """The lowest any particle came along ``up`` (world units): a tunnelling check."""
        self.simulate_s = self.render_s = 0.0
        self.mass: torch.Tensor | None = None
        """The particles' masses in the solver's units, in input order."""
        self._last = time.time()

    def __call__(self, state: FrameState) -> None:
        t = time.time()
        self.simulate_s += t - self._last
        solver = state.solver
        world = _frame_cloud(self.cloud0_sim, solver, self.space)
        if self.mass is None:
            self.mass = solver.in_input_order(solver.mass).double().cpu()
        x_all = self.space.to_world(solver.in_input_order(solver.x).double().cpu())
        self.com.append((self.mass[:, None] * x_all).sum(0) / self.mass.sum())
        self.lowest = min(self.lowest, float((x_all @ self.up).min()))
        full = world if self.scene is None else GaussianCloud.concat([self.scene, world])
        camera = self.cameras.camera(state.index, self.com[-1].numpy())
        img = render_frame(full.to(self.device) if self.device != "cpu" else full, camera, self.background)
        self.video.append(img)
        if state.index in self.picks:
            self.sheet[state.index] = img
        if self.render.ply_every and state.index % self.render.ply_every == 0:
            self.plys.append(self.files.frame_ply(state.index))
            write_ply(self.plys[-1], world)
        self.bar.update(info=f"t = {state.time:.3f} s")
        self._last = time.time()
        self.render_s += self._last - t

    def write_contact_sheet(self) -> None:
        keys = sorted(self.sheet)
        write_contact_sheet(self.files.contact_sheet, [self.sheet[k] for k in keys], [f"frame {k}" for k in keys])


def run(inputs: SimInputs, cfg: SimConfig, out_dir: str | Path, render: RenderOptions | None = None,
        device: str = "cpu", fall_depth: float = 1.0, metres_per_unit: float | None = None,
        record_config: dict | None = None) -> SimulateResult:
    """Simulate the inputs with a parsed config and write the video, the contact sheet and frame PLYs.

    ``metres_per_unit`` (``--metres-per-unit``) overrides the config's and the dataset's scale. With
    ``record_config`` (the config as given, for a workspace's report) the run's record.json is one of the outputs.

    The outputs appear together when the run completes (:func:`staged_outputs`): they are written in a hidden
    folder inside ``out_dir`` and then replace the previous run's, simulation.json last, so a simulation.json
    always describes the frames, video and contact sheet beside it, and a run killed midway leaves the previous
    outputs whole (or, killed while they are swapped, no simulation.json: no complete run). Only those five
    entries are replaced, never the whole folder: ``out_dir`` may be a folder of the user's (``--out .``) or
    WORKSPACE/simulate, which also keeps the sim.json ``dgs run`` and the viewer start from. frames/ is
    simulate's own: it is replaced whole, so no frame of a longer previous run stays.
    """
    render = render or RenderOptions()
    render.validate()
    if not fall_depth >= 0:
        raise UserError(f"--fall-depth = {fall_depth} must be >= 0")
    t0 = time.time()
    out_dir = Path(out_dir)
    published = SimulateFiles(out_dir)
    up = np.asarray(inputs.up, dtype=np.float64)
    up = up / np.linalg.norm(up)
    objects = gather_objects(inputs.objects, cfg.opacity_threshold)
    check_memory(cfg.options.n_grid, len(objects.points), inputs.scene is not None, device,  # before any grid
                 default_p2g_parts(device, len(objects.points)))
    space = _sim_area_space(cfg, objects.points, up, _grid_padding(cfg), fall_depth)
    cfg, units = box_config(cfg, inputs, objects.points, up, space, metres_per_unit)
    cloud0_sim = space.cloud_to_sim(objects.cloud)
    particles = build_particles(cloud0_sim.means, None if objects.interior is None else space.to_sim(objects.interior),
                                cfg.options.dx, object_id=objects.object_id)
    scene = scene_boundary(inputs.scene, space, cfg, particles.x, inputs.plane)
    n_frames = cfg.frame_num + 1
    cameras = frame_cameras(inputs, cfg, objects, up, n_frames, render)
    setup_s = time.time() - t0

    staged = staged_outputs(out_dir)
    files = SimulateFiles(staged.path)
    with VideoWriter(files.video, fps=1.0 / cfg.frame_dt) as video, log.Bar(n_frames, "simulate") as bar:
        recorder = FrameRecorder(files, video, bar, cloud0_sim, space, scene.cloud, cameras, render, device, up)
        simulate_config(particles, cfg, scene_points=scene.points, on_frame=recorder, device=device)
    recorder.write_contact_sheet()

    metrics = _run_metrics(cfg, objects, particles, scene, space, torch.stack(recorder.com).numpy(), up, inputs.plane)
    if units["metres_per_unit"] is not None:  # box mass = kg / L (units module)
        units["object_mass_kg"] = float(recorder.mass.sum()) * units["metres_per_box_unit"]
    metrics["units"] = units
    metrics["lowest_particle_along_up"] = recorder.lowest
    metrics["camera"] = cameras.record()
    timings = {"setup_s": setup_s, "simulate_s": recorder.simulate_s, "render_s": recorder.render_s,
               "total_s": time.time() - t0}
    if record_config is not None:
        write_json(files.record, stage_entry("simulate", record_config, timings, metrics))
    write_json(files.summary, {"metrics": metrics, "timings": timings,
                               "outputs": {"video": files.video.name, "contact_sheet": files.contact_sheet.name,
                                           "frames": [p.name for p in recorder.plys]}})
    staged.publish()
    return SimulateResult(out_dir, published.video, published.contact_sheet,
                          [published.frames / p.name for p in recorder.plys], n_frames, {**metrics, "timings": timings})


def staged_outputs(out_dir: str | Path) -> StagedOutputs:
    """A run's outputs in ``out_dir``, staged (:meth:`run`'s docstring); simulation.json, the last, marks a
    complete set."""
    names = SimulateFiles(Path(out_dir))
    return StagedOutputs(out_dir, tuple(p.name for p in (names.frames, names.contact_sheet, names.video,
                                                         names.record, names.summary)), SIMULATION_STAGE)


def staged_files(out_dir: str | Path) -> SimulateFiles:
    """Where a running simulation into ``out_dir`` writes until it completes (a progress bar counts its frames)."""
    return SimulateFiles(StagedOutputs.staging(out_dir, SIMULATION_STAGE))


def _run_metrics(cfg: SimConfig, objects: ObjectParticles, particles: Particles, scene: SceneBoundary,
                 space: SimSpace, com: np.ndarray, up: np.ndarray, plane: tuple[np.ndarray, float] | None) -> dict:
    """The run's sizes, its world→grid map and the centre of mass ``com`` [frames, 3] at its ends."""
    o = cfg.options
    metrics = {
        "frames": cfg.frame_num + 1, "frame_dt": cfg.frame_dt, "substep_dt": o.dt, "n_grid": o.n_grid,
        "objects": objects.names, "particles": int(particles.x.shape[0]), "rendered_gaussians": len(objects.cloud),
        "interior_points": 0 if objects.interior is None else int(objects.interior.shape[0]),
        "scene_dirichlet_points": 0 if scene.points is None else int(scene.points.shape[0]),
        "scene_points_inside_object": scene.inside_object,
        "scene_points_sparse": scene.sparse,
        "world_to_sim": {"R": space.R.tolist(), "origin": space.origin.tolist(), "scale": space.scale,
                         "offset": space.offset.tolist()},
        "centre_of_mass_start": com[0].tolist(), "centre_of_mass_end": com[-1].tolist(),
        "centre_of_mass": com.tolist(),
        "centre_of_mass_drop_along_gravity": float((com[0] - com[-1]) @ up),
        "centre_of_mass_velocity_end": ((com[-1] - com[-2]) / cfg.frame_dt).tolist() if len(com) > 1 else None,
    }
    if plane is not None:
        n, d = plane
        metrics["centre_of_mass_height_above_support"] = [float(com[0] @ n + d), float(com[-1] @ n + d)]
    return metrics


def simulate_stage(cfg: SimConfig, out: str | Path | None = None, workspace: str | Path | None = None,
                   objects: list[Path] = (), scene: Path | None = None, interiors: list[Path] = (),
                   into: Path | None = None, placement: Placement | None = None,
                   render: RenderOptions | None = None, device: str = "cpu", fall_depth: float = 1.0,
                   seed: int = 0, config_json: dict | None = None,
                   metres_per_unit: float | None = None) -> SimulateResult:
    """The whole stage as the CLI sees it: pick the inputs, insert if asked, run, report.

    Outputs go to ``out``, or to WORKSPACE/simulate when a workspace is given without ``out``.
    """
    torch.manual_seed(seed)
    if (workspace is None) == (not objects):
        raise UserError("give either a WORKSPACE or --object PLYs (not both)")
    if workspace is not None and (scene is not None or interiors):
        raise UserError("--scene and --interior go with --object PLYs, not with a WORKSPACE")
    if workspace is not None:
        inputs = workspace_inputs(workspace)
    else:
        inputs = ply_inputs(list(objects), scene, cfg.world_up(), list(interiors))
    if cfg.unused_keys:
        log.warn(f"config keys not used here: {', '.join(cfg.unused_keys)} (the orbit camera looks at the object's "
                 "centre with up = -g; particle filling uses its own grid over the object)")
    if cfg.particle_filling is not None:
        filled = fill_objects(inputs.objects, bool(cfg.particle_filling.get("visualize")))
        inputs = dataclasses.replace(inputs, objects=filled)
    if cfg.z_offset:
        inputs = dataclasses.replace(inputs, objects=offset_objects(inputs.objects, (0.0, 0.0, cfg.z_offset)))
    if into is not None:
        if placement is None:
            raise UserError("--into needs --object-pose x,y,z[,yaw_deg]")
        up_guess = cfg.world_up()
        src = _object_points(inputs.objects).double().numpy()
        # Neighbourhood for the target's RANSAC: the objects placed at the pose with the guessed up.
        R, t, s = placement_transform(src, inputs.up, (up_guess, -float(np.asarray(placement.position) @ up_guess)),
                                      dataclasses.replace(placement, rest_on_plane=True))
        tscene, plane, cams, target_metres = target_scene(Path(into), s * src @ R.T + t, up_guess, seed)
        placed = insert_objects(inputs.objects, inputs.up, plane, placement)
        inputs = SimInputs(placed, tscene, plane[0], cams, plane, target_metres)
    elif placement is not None:
        raise UserError("--object-pose and --object-scale go with --into")
    if out is None:
        if workspace is None:
            raise UserError("--out DIR is needed without a WORKSPACE")
        out = Workspace(workspace, writable=True).simulate.dir
    result = run(inputs, cfg, out, render, device, fall_depth, metres_per_unit,
                 None if workspace is None else config_json or {})
    if workspace is not None:
        Workspace(workspace).report_published(SimulateFiles(result.out_dir).record)
    return result
