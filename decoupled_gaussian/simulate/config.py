"""The JSON simulation config: PhysGaussian / DecoupledGaussian keys plus our extensions.

Users of the peers bring their configs unchanged. Every key is known: an unknown
key or an out-of-range value raises UserError naming the key. Our extensions:

- ``units``: ``"world"`` (g in world units/s², E and stresses in Pa, density in kg/m³, lengths and
  boundary-condition coordinates in world units, forces in kg·world unit/s²) or ``"simulation"``
  (PhysGaussian's box: every quantity as the solver sees it). The default is ``"world"``, except for a
  config carrying official-only keys (``_COMPAT_KEYS``): those were written for the peers' box.
  :mod:`decoupled_gaussian.simulate.units` converts a world config into the box.
- ``metres_per_unit``: metres per world unit (world units only); without it the simulate stage takes
  it from the dataset or estimates it from the object (:func:`decoupled_gaussian.simulate.stage.scale_of`).
- ``look_at`` and ``follow``: the orbit camera's centre, and whether each frame's camera moves along with
  the object (:class:`CameraConfig`).

- ``materials``: a list of material blocks, block k for object k (several
  objects on one grid, each its own material). A block takes the same keys as
  the top level (material, E, nu, density, yield_stress, …) and inherits the
  top-level values it does not set.
- ``melting`` (top level or in a block): ``{start_time, end_time, E_end,
  yield_stress_end}`` ramps stiffness and yield stress between two times.
- ``cfl_safety``: the fraction of the elastic CFL bound Δt may use.
- ``bounding_box`` takes optional ``padding`` (cells) and ``surface`` (slip/sticky);
  ``object_impulse`` takes ``force, num_dt, start_time`` and optional ``object``.

Keys of the official DecoupledGaussian / PhysGaussian configs beyond the above:

- ``rotation_degree`` + ``rotation_axis``: rotations (degrees, about axis 0/1/2, applied in order)
  from world into the frame in which ``g`` and ``sim_area`` are given, as in PhysGaussian.
- ``z_offset``: added to the objects' world z before anything else (official ``load_all_ply``).
- ``particle_filling``: objects that come without interior points are filled by our PhysGaussian-style
  filling (:func:`decoupled_gaussian.simulate.filling.physgaussian_object`) at its own grid settings;
  ``visualize`` decides whether the fill is rendered. The block's other keys are validated and
  reported unused: that fill works on a grid over the object, not over the simulation domain.
- ``mpm_space_viewpoint_center``, ``mpm_space_vertical_upward_axis``, ``show_hint``: camera
  settings of the peers' viewer. Our orbit camera always looks at the object's centre with up = −g,
  so these are accepted, checked, and reported as unused (:attr:`SimConfig.unused_keys`).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from decoupled_gaussian.errors import UserError
from decoupled_gaussian.io.validate import check_keys, number, vector
from decoupled_gaussian.simulate import boundary as bcm
from decoupled_gaussian.simulate.checks import check_padding, check_run_length
from decoupled_gaussian.simulate.materials import Material, Melting
from decoupled_gaussian.simulate.solver import FrameState, MPMSolver, Particles, SolverOptions, simulate


@dataclass(frozen=True)
class CameraConfig:
    """The orbiting camera of PhysGaussian configs (degrees; radius in scene units)."""

    default_camera_index: int = -1
    init_azimuthm: float = 0.0
    init_elevation: float = 0.0
    init_radius: float = 0.0
    move_camera: bool = False
    delta_a: float = 0.0
    delta_e: float = 0.0
    delta_r: float = 0.0
    look_at: tuple[float, float, float] | None = None
    """World point the orbit turns about and looks at (not in PhysGaussian); None: the objects' centre. A fall off a
    table needs the landing spot in view as well as the start."""
    follow: bool = False
    """Pan and tilt each frame's orbit camera about its own centre to keep the object's smoothed centre of mass in
    view (not in PhysGaussian; :class:`~decoupled_gaussian.simulate.video.FrameCameras`): a capture is reconstructed
    only near its photos, so the camera has to stay where they were taken and turn to where the object goes."""


@dataclass(frozen=True)
class SceneTranslation:
    """enforce_scene_translation: the scene's Dirichlet nodes move at `velocity` during the window."""

    velocity: tuple[float, float, float]
    start_time: float = 0.0
    end_time: float = bcm.INF


UNITS = ("world", "simulation")


@dataclass(frozen=True)
class SimConfig:
    """A parsed, validated simulation config, in its own units (``units``)."""

    materials: list[Material]
    options: SolverOptions
    units: str = "world"
    """"world" or "simulation" (module docstring)."""
    units_reason: str = "the default"
    """Why these units: recorded in simulation.json."""
    metres_per_unit: float | None = None
    """Metres per world unit, when the config gives it."""
    gravity_given: bool = False
    """Whether the config gave g (without it, world units get 9.8 m/s² down)."""
    frame_dt: float = 0.04
    frame_num: int = 125
    opacity_threshold: float = 0.02
    sim_area: list[float] | None = None
    """[xmin, xmax, ymin, ymax, zmin, zmax] in world units, or None to derive it from the object."""
    boundary_conditions: list = field(default_factory=list)
    scene_translation: SceneTranslation | None = None
    camera: CameraConfig = field(default_factory=CameraConfig)
    rotation: tuple[tuple[float, ...], ...] | None = None
    """World → config frame (rotation_degree/rotation_axis); g and sim_area are in that frame."""
    z_offset: float = 0.0
    particle_filling: dict | None = None
    unused_keys: list[str] = field(default_factory=list)
    """Peers' keys that were read and validated but change nothing here (see the module docstring)."""

    def to_config_frame(self, points: torch.Tensor) -> torch.Tensor:
        """World points [N, 3] in the frame of g and sim_area."""
        return points if self.rotation is None else points @ torch.tensor(self.rotation, dtype=points.dtype).T

    def world_up(self) -> np.ndarray:
        """−g/|g| in world coordinates (+z when gravity is off: bring-your-own PLYs have no support plane)."""
        g = np.asarray(self.options.gravity, dtype=np.float64)
        up = -g / np.linalg.norm(g) if np.linalg.norm(g) > 0 else np.array([0.0, 0.0, 1.0])
        return up if self.rotation is None else np.asarray(self.rotation).T @ up

    def grid_conditions_with_scene(self, scene_points: torch.Tensor | None) -> list:
        """The boundary conditions plus the scene Dirichlet condition when scene points are given."""
        bcs = list(self.boundary_conditions)
        if scene_points is not None:
            st = self.scene_translation
            extra = {} if st is None else dict(velocity=st.velocity, start_time=st.start_time, end_time=st.end_time)
            bcs.append(bcm.SceneDirichlet(points=scene_points, **extra))
        return bcs


_MATERIAL_KEYS = {
    "material": "model", "E": "E", "nu": "nu", "density": "density", "yield_stress": "yield_stress",
    "hardening": "hardening", "friction_angle": "friction_angle", "cohesion": "cohesion",
    "viscosity": "viscosity", "xi": "snow_hardening", "fracture_stretch": "fracture_stretch",
    "fracture_softening": "fracture_softening", "melting": "melting",
}
_OPTION_KEYS = {"n_grid", "grid_lim", "substep_dt", "g", "grid_v_damping_scale", "rpic_damping", "cfl_safety"}
_FRAME_KEYS = {"frame_dt", "frame_num", "opacity_threshold", "sim_area"}
_CAMERA_KEYS = {f.name for f in dataclasses.fields(CameraConfig)}
_VIEWER_KEYS = {"mpm_space_viewpoint_center": 3, "mpm_space_vertical_upward_axis": 3, "show_hint": None}
_FILLING_KEYS = {"n_grid", "density_threshold", "search_threshold", "search_exclude_direction", "ray_cast_direction",
                 "max_particles_num", "max_partciels_per_cell", "boundary", "smooth", "visualize"}
"""PhysGaussian's particle_filling block, its misspelt key included (configs in the wild use it)."""
_COMPAT_KEYS = {"rotation_degree", "rotation_axis", "z_offset", "particle_filling"} | set(_VIEWER_KEYS)
_TOP_KEYS = (set(_MATERIAL_KEYS) | _OPTION_KEYS | _FRAME_KEYS | _CAMERA_KEYS | _COMPAT_KEYS
             | {"boundary_conditions", "materials", "units", "metres_per_unit"})

_BC_TYPES = {
    "bounding_box": None,
    "cuboid": bcm.Cuboid,
    "particle_impulse": bcm.ParticleImpulse,
    "object_impulse": bcm.ObjectImpulse,
    "enforce_scene_translation": SceneTranslation,
    "enforce_particle_translation": bcm.EnforceParticleTranslation,
    "enforce_particle_velocity_rotation": bcm.EnforceParticleRotation,
    "surface_collider": bcm.PlaneCollider,
    "release_particles_sequentially": bcm.ReleaseParticlesSequentially,
    "tear_object": bcm.TearObject,
}
_BC_KEY_ALIASES = {"object_impulse": {"object": "object_id"}}


def _material(where: str, block: dict) -> Material:
    kw = {}
    for key, name in _MATERIAL_KEYS.items():
        if key not in block:
            continue
        value = block[key]
        if key == "material":
            if not isinstance(value, str):
                raise UserError(f"{where}.material = {value!r} must be a string")
            kw[name] = value
        elif key == "melting":
            check_keys(f"{where}.melting", value, {f.name for f in dataclasses.fields(Melting)})
            for req in ("start_time", "end_time", "E_end"):
                if req not in value:
                    raise UserError(f"{where}.melting: missing key {req!r}")
            kw[name] = Melting(**{k: number(f"{where}.melting.{k}", v) for k, v in value.items()})
        else:
            kw[name] = number(f"{where}.{key}", value)
    m = Material(**kw)
    m.validate(where)
    return m


def _boundary_condition(where: str, d: dict):
    if not isinstance(d, dict) or "type" not in d:
        raise UserError(f"{where}: needs a 'type' key")
    kind = d["type"]
    if kind not in _BC_TYPES:
        raise UserError(f"{where}.type: unknown boundary condition {kind!r}; choose one of {', '.join(_BC_TYPES)}")
    body = {k: v for k, v in d.items() if k != "type"}
    if kind == "bounding_box":
        check_keys(where, body, {"padding", "surface"})
        surface = body.get("surface", "slip")
        if surface not in ("slip", "sticky"):
            raise UserError(f"{where}.surface = {surface!r} must be 'slip' or 'sticky'")
        return bcm.BoundingBox(padding=number(f"{where}.padding", body.get("padding", 3), integer=True, positive=True),
                               sticky=surface == "sticky")
    cls = _BC_TYPES[kind]
    aliases = _BC_KEY_ALIASES.get(kind, {})
    body = {aliases.get(k, k): v for k, v in body.items()}
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name not in ("points", "axes", "source")}
    inverse = {v: k for k, v in aliases.items()}
    for k in body:
        if k not in fields:
            raise UserError(f"{where}: unknown key {inverse.get(k, k)!r} for type {kind!r}")
    kw = {}
    for name, f in fields.items():
        if name not in body:
            if f.default is dataclasses.MISSING:
                raise UserError(f"{where}: missing key {inverse.get(name, name)!r} for type {kind!r}")
            continue
        value, w = body[name], f"{where}.{inverse.get(name, name)}"
        if name == "surface":
            if value not in bcm.SURFACES:
                raise UserError(f"{w} = {value!r} must be one of {', '.join(bcm.SURFACES)}")
            kw[name] = value
        elif name == "half_height_and_radius":
            kw[name] = vector(w, value, 2)
        elif name in ("point", "normal", "size", "velocity", "force"):
            kw[name] = vector(w, value, 3)
        elif name in ("num_dt", "num_layers", "object_id"):
            kw[name] = number(w, value, integer=True, positive=name != "object_id")
        else:
            kw[name] = number(w, value, nonneg=name in ("start_time", "end_time", "width", "friction"))
    if "normal" in kw and math.hypot(*kw["normal"]) == 0:
        raise UserError(f"{where}.normal must be non-zero")
    if "size" in kw and min(kw["size"]) < 0:
        raise UserError(f"{where}.size must be >= 0")
    if "start_time" in kw and "end_time" in kw and kw["end_time"] < kw["start_time"]:
        raise UserError(f"{where}.end_time must be >= start_time")
    if kind == "release_particles_sequentially" and kw["end_position"] == kw["start_position"]:
        raise UserError(f"{where}.end_position must differ from start_position")
    if kind == "tear_object" and not kw["width"] > 0:
        raise UserError(f"{where}.width must be > 0")
    if cls in bcm.REGION_TYPES:  # as written, for the messages of the solver's checks
        size = body.get("size", body.get("half_height_and_radius"))
        kw["source"] = f"{where} ({kind} at point {body['point']}, size {size})"
    return cls(**kw)


def parse_config(d: dict, where: str = "config") -> SimConfig:
    """Validate a config dict (already loaded from JSON) into a SimConfig."""
    check_keys(where, d, _TOP_KEYS)
    base = {k: d[k] for k in _MATERIAL_KEYS if k in d}
    if "materials" in d:
        blocks = d["materials"]
        if not isinstance(blocks, list) or not blocks:
            raise UserError(f"{where}.materials must be a non-empty list of material blocks")
        materials = []
        for i, b in enumerate(blocks):
            check_keys(f"{where}.materials[{i}]", b, set(_MATERIAL_KEYS))
            materials.append(_material(f"{where}.materials[{i}]", {**base, **b}))
    else:
        materials = [_material(where, base)]
    opt = {}
    if "n_grid" in d:
        opt["n_grid"] = number(f"{where}.n_grid", d["n_grid"], integer=True, positive=True)
        if opt["n_grid"] < 8:
            raise UserError(f"{where}.n_grid = {opt['n_grid']} must be >= 8")
    if "grid_lim" in d:
        opt["grid_lim"] = number(f"{where}.grid_lim", d["grid_lim"], positive=True)
    if "substep_dt" in d:
        opt["dt"] = number(f"{where}.substep_dt", d["substep_dt"], positive=True)
    if "g" in d:
        opt["gravity"] = vector(f"{where}.g", d["g"], 3)
    if "grid_v_damping_scale" in d:
        opt["grid_v_damping_scale"] = number(f"{where}.grid_v_damping_scale", d["grid_v_damping_scale"],
                                              positive=True)
    if "rpic_damping" in d:
        opt["rpic_damping"] = number(f"{where}.rpic_damping", d["rpic_damping"], nonneg=True)
        if opt["rpic_damping"] > 1:
            raise UserError(f"{where}.rpic_damping = {opt['rpic_damping']} must be in [0, 1]")
    if "cfl_safety" in d:
        opt["cfl_safety"] = number(f"{where}.cfl_safety", d["cfl_safety"], positive=True)
    options = SolverOptions(**opt)
    kw = {}
    if "frame_dt" in d:
        kw["frame_dt"] = number(f"{where}.frame_dt", d["frame_dt"], positive=True)
    if "frame_num" in d:
        kw["frame_num"] = number(f"{where}.frame_num", d["frame_num"], integer=True, positive=True)
    frame_dt = kw.get("frame_dt", SimConfig.frame_dt)
    steps = frame_dt / options.dt
    if abs(steps - round(steps)) > 1e-6 * steps or round(steps) < 1:
        raise UserError(f"{where}.frame_dt = {frame_dt} must be a whole multiple of substep_dt = {options.dt}")
    check_run_length(kw.get("frame_num", SimConfig.frame_num), frame_dt, options.dt, where)
    if "opacity_threshold" in d:
        kw["opacity_threshold"] = number(f"{where}.opacity_threshold", d["opacity_threshold"], nonneg=True)
    if d.get("sim_area") is not None:
        area = list(vector(f"{where}.sim_area", d["sim_area"], 6))
        if not all(area[2 * i] < area[2 * i + 1] for i in range(3)):
            raise UserError(f"{where}.sim_area = {area} must be [xmin, xmax, ymin, ymax, zmin, zmax] with min < max")
        kw["sim_area"] = area
    camera = {}
    for key in _CAMERA_KEYS & set(d):
        value = d[key]
        if key == "move_camera":
            if not isinstance(value, bool) and value not in (0, 1):
                raise UserError(f"{where}.move_camera = {value!r} must be true or false")
            camera[key] = bool(value)
        elif key == "follow":
            if not isinstance(value, bool):
                raise UserError(f"{where}.follow = {value!r} must be true or false")
            camera[key] = value
        elif key == "look_at":
            camera[key] = None if value is None else vector(f"{where}.look_at", value, 3)
        else:
            camera[key] = number(f"{where}.{key}", value, integer=key == "default_camera_index")
    kw.update(_compat_keys(where, d))
    kw.update(_unit_keys(where, d))
    bcs = d.get("boundary_conditions", [])
    if not isinstance(bcs, list):
        raise UserError(f"{where}.boundary_conditions must be a list")
    grid_conditions = []
    duration = kw.get("frame_num", SimConfig.frame_num) * frame_dt
    for i, b in enumerate(bcs):
        bc = _boundary_condition(f"{where}.boundary_conditions[{i}]", b)
        start = getattr(bc, "start_time", 0.0)
        if start >= duration:
            raise UserError(f"{where}.boundary_conditions[{i}].start_time = {start:g} s: the run ends at t = "
                            f"{duration:g} s (frame_num x frame_dt), so it never acts")
        if isinstance(bc, bcm.BoundingBox):
            check_padding(bc.padding, options.n_grid, f"{where}.boundary_conditions[{i}]")
        if isinstance(bc, SceneTranslation):
            kw["scene_translation"] = bc
        else:
            grid_conditions.append(bc)
    return SimConfig(materials=materials, options=options, boundary_conditions=grid_conditions,
                     camera=CameraConfig(**camera), gravity_given="g" in d, **kw)


def _unit_keys(where: str, d: dict) -> dict:
    """units (with the reason for it) and metres_per_unit as SimConfig fields (module docstring)."""
    official = sorted(_COMPAT_KEYS & set(d))
    if "units" in d:
        units, why = d["units"], "the config's units key"
        if units not in UNITS:
            raise UserError(f"{where}.units = {units!r} must be 'world' or 'simulation'")
    elif official:
        units = "simulation"
        why = (f"the config carries the official-only keys {', '.join(official)}: its g, E, density and boundary "
               "conditions are read in PhysGaussian's simulation box, as the peers read them")
    else:
        units, why = "world", "the default"
    kw = {"units": units, "units_reason": why}
    if "metres_per_unit" in d:
        if units != "world":
            raise UserError(f"{where}.metres_per_unit applies to \"units\": \"world\"; this config is in simulation "
                            f"units ({why})")
        kw["metres_per_unit"] = number(f"{where}.metres_per_unit", d["metres_per_unit"], positive=True)
    return kw


def axis_rotation(axis: int, degrees: float) -> torch.Tensor:
    """The right-handed rotation [3, 3] (float64) by `degrees` about coordinate axis 0, 1 or 2."""
    a = math.radians(degrees)
    c, s = math.cos(a), math.sin(a)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = torch.eye(3, dtype=torch.float64)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def _compat_keys(where: str, d: dict) -> dict:
    """The official configs' extra keys (module docstring) as SimConfig fields: rotation, z_offset, filling, and
    the viewer settings, which are checked and listed in ``unused_keys``."""
    kw = {}
    if "rotation_degree" in d or "rotation_axis" in d:
        degrees, axes = d.get("rotation_degree", []), d.get("rotation_axis", [])
        if not isinstance(degrees, list) or not isinstance(axes, list) or len(degrees) != len(axes):
            raise UserError(f"{where}.rotation_degree and rotation_axis must be lists of the same length")
        R = torch.eye(3, dtype=torch.float64)
        for i, (deg, ax) in enumerate(zip(degrees, axes)):
            ax = number(f"{where}.rotation_axis[{i}]", ax, integer=True)
            if ax not in (0, 1, 2):
                raise UserError(f"{where}.rotation_axis[{i}] = {ax} must be 0, 1 or 2")
            R = axis_rotation(ax, number(f"{where}.rotation_degree[{i}]", deg)) @ R
        if not torch.allclose(R, torch.eye(3, dtype=torch.float64)):
            kw["rotation"] = tuple(tuple(row) for row in R.tolist())
    if "z_offset" in d:
        kw["z_offset"] = number(f"{where}.z_offset", d["z_offset"])
    unused = []
    if d.get("particle_filling") is not None:
        block = d["particle_filling"]
        check_keys(f"{where}.particle_filling", block, _FILLING_KEYS)
        kw["particle_filling"] = dict(block)
        unused += [f"particle_filling.{k}" for k in block if k != "visualize"]
    for key, n in _VIEWER_KEYS.items():
        if key not in d:
            continue
        if n is None:
            if not isinstance(d[key], bool) and d[key] not in (0, 1):
                raise UserError(f"{where}.{key} = {d[key]!r} must be true or false")
        else:
            vector(f"{where}.{key}", d[key], n)
        unused.append(key)
    return {**kw, "unused_keys": unused}


def load_config(path: str | Path) -> SimConfig:
    """Read and validate a JSON config file; errors name the file and the key."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"--config: file not found: {path}")
    try:
        d = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise UserError(f"{path}: not valid JSON ({e.msg} at line {e.lineno})") from None
    return parse_config(d, where=str(path))


def simulate_config(particles: Particles, cfg: SimConfig, scene_points: torch.Tensor | None = None,
                    on_frame: Callable[[FrameState], None] | None = None, device: str = "cpu") -> MPMSolver:
    """Run a parsed config on particles in simulation space; scene points (sim space) become Dirichlet nodes.

    With several material blocks and no per-particle material ids, object k takes block k.
    """
    if particles.material is None and len(cfg.materials) > 1:
        if particles.object_id is None:
            raise UserError("materials: several material blocks need particles with object ids (one block per object)")
        n_obj = int(particles.object_id.max()) + 1
        if n_obj > len(cfg.materials):
            raise UserError(f"materials: {len(cfg.materials)} blocks for {n_obj} objects; give one block per object")
        particles = dataclasses.replace(particles, material=particles.object_id)
    return simulate(particles, cfg.materials, cfg.grid_conditions_with_scene(scene_points), cfg.options,
                    cfg.frame_dt, cfg.frame_num, on_frame=on_frame, device=device)
