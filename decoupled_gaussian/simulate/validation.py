"""Scenes with an answer known from outside our solver, run through the simulate stage in world units
(issue 20). ``tests/test_units.py`` asserts on them; ``benchmarks/bench_physics_units.py`` tabulates them.

- :func:`free_fall`: a cube in free fall against ½gt²;
- :func:`incline`: a block on a plane inclined at θ with the plane's Coulomb friction μ: it sticks when
  tan θ < μ and slides with a = g(sin θ − μ cos θ) otherwise;
- :func:`elastic_drop`: a stiff jelly cube (pybullet_data's cube mesh, surface Gaussians, interior by our
  PhysGaussian filling) dropped onto a plane, against PyBullet dropping the same cube as a rigid body.

Every scene is metric (1 m per world unit unless asked otherwise) and tilts nothing but gravity, so the
plane is z = 0 and the answers read in world coordinates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from decoupled_gaussian.gaussians import GaussianCloud
from decoupled_gaussian.simulate.config import parse_config
from decoupled_gaussian.simulate.filling import PhysGaussianFill, physgaussian_object
from decoupled_gaussian.simulate.stage import SimInputs, SimObject, run
from decoupled_gaussian.simulate.video import RenderOptions
from decoupled_gaussian.synthetic.assets import pybullet_data_dir, read_obj

G = 9.8
"""m/s², the world-units default and PyBullet's gravity here."""
NO_RENDER = RenderOptions(width=8, height=8)


def gaussians_at(points: torch.Tensor, radius: float) -> GaussianCloud:
    """Opaque grey isotropic Gaussians of ``radius`` at ``points`` [N, 3] (what the solver needs of an object)."""
    n = len(points)
    return GaussianCloud(points.float(), torch.tensor([[1.0, 0.0, 0.0, 0.0]]).expand(n, 4).clone(),
                         torch.full((n, 3), math.log(radius)), torch.full((n,), 4.0), torch.zeros(n, 1, 3))


def lattice_cube(side: float, per_side: int, base_z: float = 0.0) -> torch.Tensor:
    """[per_side³, 3] cell centres of a cube standing on z = base_z, centred on the z axis."""
    h = side / per_side
    a = torch.arange(per_side, dtype=torch.float64) * h + h / 2 - side / 2
    x, y, z = torch.meshgrid(a, a, a + side / 2 + base_z, indexing="ij")
    return torch.stack([x, y, z], -1).reshape(-1, 3).float()


def simulate(cloud: GaussianCloud, cfg: dict, out, interior: torch.Tensor | None = None, up=(0.0, 0.0, 1.0),
             fall_depth: float = 1.0, metres_per_unit: float | None = None, scene: GaussianCloud | None = None) -> dict:
    """The simulate stage on one object (and a scene); its simulation.json metrics."""
    inputs = SimInputs([SimObject(cloud, interior)], scene, np.asarray(up, dtype=np.float64))
    result = run(inputs, parse_config(cfg), out, NO_RENDER, fall_depth=fall_depth, metres_per_unit=metres_per_unit)
    return result.metrics


# --------------------------------------------------------------------------- free fall


def free_fall(side: float, metres_per_unit: float, out, n_grid: int = 16, substeps: int = 250) -> dict:
    """A cube of ``side`` world units falls for half its height under the default 9.8 m/s² (no g key).

    Returns the fall (world units) and ½gt² with g = 9.8 / metres_per_unit.
    """
    g = G / metres_per_unit
    t = math.sqrt(side / g)
    frames = 5
    cfg = {"material": "jelly", "E": 1e3, "nu": 0.3, "density": 1000, "n_grid": n_grid,
           "substep_dt": t / substeps, "frame_dt": t / frames, "frame_num": frames,
           "boundary_conditions": [{"type": "bounding_box"}]}
    m = simulate(gaussians_at(lattice_cube(side, 5), side / 20), cfg, out, metres_per_unit=metres_per_unit)
    com = np.asarray(m["centre_of_mass"])
    return {"side": side, "metres_per_unit": metres_per_unit, "t": t, "fall": float(com[0, 2] - com[-1, 2]),
            "half_g_t2": 0.5 * g * t * t, "scale": m["world_to_sim"]["scale"], "metrics": m}


# --------------------------------------------------------------------------- inclined plane


@dataclass(frozen=True)
class Incline:
    """A 0.1 m block on the plane z = 0 with gravity tilted by θ (the same as the plane tilted)."""

    theta_deg: float
    mu: float
    side: float = 0.1
    n_grid: int = 32
    per_side: int = 8
    duration: float = 0.3
    frames: int = 12
    substep_dt: float = 1e-4
    E: float = 1e6
    """Stiff: a softer block (1e5 Pa) slips 3 cm while it settles onto the plane's nodes before it sticks."""

    def expected_acceleration(self) -> float:
        """g(sin θ − μ cos θ) down the slope when it slides; 0 when tan θ <= μ."""
        th = math.radians(self.theta_deg)
        return max(0.0, G * (math.sin(th) - self.mu * math.cos(th)))


def incline(case: Incline, out) -> dict:
    """Slide (or stick) the block; the acceleration down the slope from a quadratic fit of its centre of mass.

    The fit leaves out the first 1/4 of the run: the block settles onto the plane's nodes then.
    """
    th = math.radians(case.theta_deg)
    g = [G * math.sin(th), 0.0, -G * math.cos(th)]
    s = case.side
    slide = 0.5 * G * math.sin(th) * case.duration ** 2 + s  # room for a frictionless slide
    cfg = {"material": "jelly", "E": case.E, "nu": 0.3, "density": 1000, "n_grid": case.n_grid,
           "substep_dt": case.substep_dt, "frame_dt": case.duration / case.frames, "frame_num": case.frames,
           "g": g, "metres_per_unit": 1.0, "rpic_damping": 0.5,
           "sim_area": [-s, s + slide, -s, s, -s, 2 * s],
           "boundary_conditions": [{"type": "bounding_box"},
                                   {"type": "surface_collider", "point": [0, 0, 0], "normal": [0, 0, 1],
                                    "surface": "separate", "friction": case.mu}]}
    cloud = gaussians_at(lattice_cube(s, case.per_side), s / case.per_side / 2)
    m = simulate(cloud, cfg, out, up=[-v for v in g])
    com = np.asarray(m["centre_of_mass"])
    t = np.arange(len(com)) * case.duration / case.frames
    late = t >= case.duration / 4
    a = 2.0 * np.polyfit(t[late], com[late, 0], 2)[0]
    return {"theta_deg": case.theta_deg, "mu": case.mu, "tan_theta": math.tan(th),
            "acceleration": float(a), "expected": case.expected_acceleration(),
            "moved": float(com[-1, 0] - com[0, 0]), "frictionless_moved": 0.5 * G * math.sin(th) * case.duration ** 2,
            "metrics": m}


# --------------------------------------------------------------------------- elastic drop vs PyBullet


@dataclass(frozen=True)
class Drop:
    """pybullet_data's cube scaled to ``side`` m, its bottom ``height`` m above the plane z = 0."""

    side: float = 0.1
    height: float = 0.2
    duration: float = 0.5
    frame_dt: float = 0.002
    n_grid: int = 48
    substep_dt: float = 2e-4
    E: float = 1e6
    density: float = 1000.0
    surface_spacing: float = 0.01
    """Metres between the cube's surface Gaussians."""
    fill_resolution: int = 16
    """PhysGaussian filling cells along the cube's side: about two interior points per simulation cell."""
    rpic_damping: float = 0.5
    floor: str = "scene"
    """"scene": the plane as scene Gaussians (the stage's Dirichlet contact, as on a restored table);
    "collider": a sticky surface_collider (PhysGaussian's; it acts from up to 1.5 cells above the plane)."""

    def analytic_contact_time(self) -> float:
        return math.sqrt(2 * self.height / G)


def cube_mesh(side: float) -> tuple[np.ndarray, np.ndarray]:
    """pybullet_data's cube.obj (unit cube about the origin) scaled to ``side``: vertices [8, 3], faces [12, 3]."""
    v, f = read_obj(pybullet_data_dir() / "cube.obj")
    return v * side, f


def surface_points(vertices: np.ndarray, faces: np.ndarray, spacing: float, seed: int = 0) -> np.ndarray:
    """Points on the triangles, uniform by area, about one per spacing² (a capture's surface Gaussians)."""
    rng = np.random.default_rng(seed)
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    n = max(int(area.sum() / spacing ** 2), len(faces))
    pick = rng.choice(len(faces), n, p=area / area.sum())
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
    t = tri[pick]
    return (1 - r1)[:, None] * t[:, 0] + (r1 * (1 - r2))[:, None] * t[:, 1] + (r1 * r2)[:, None] * t[:, 2]


def pybullet_drop(case: Drop, time_step: float = 1e-3) -> dict:
    """PyBullet's rigid cube.urdf (scaled) dropped onto plane.urdf: first contact time, and the centre's
    height at rest and at its lowest. Contact is the first step with a contact point at distance <= 0."""
    import pybullet as p

    client = p.connect(p.DIRECT)
    try:
        p.setGravity(0, 0, -G, physicsClientId=client)
        p.setTimeStep(time_step, physicsClientId=client)
        data = pybullet_data_dir()
        plane = p.loadURDF(str(data / "plane.urdf"), physicsClientId=client)
        cube = p.loadURDF(str(data / "cube.urdf"), [0, 0, case.height + case.side / 2], globalScaling=case.side,
                          physicsClientId=client)
        contact, z = None, []
        for step in range(int(round(case.duration / time_step))):
            p.stepSimulation(physicsClientId=client)
            z.append(p.getBasePositionAndOrientation(cube, physicsClientId=client)[0][2])
            touching = [c for c in p.getContactPoints(cube, plane, physicsClientId=client) if c[8] <= 0]
            if contact is None and touching:
                contact = (step + 1) * time_step
    finally:
        p.disconnect(client)
    return {"contact_time": contact, "rest_height": z[-1], "lowest_height": min(z)}


def mpm_drop(case: Drop, out) -> dict:
    """Our simulate stage on the same cube as a stiff jelly onto a planar collider at z = 0.

    First contact: the first frame whose centre of mass has fallen short of free fall (½gt² from rest,
    on the discrete substeps) by more than 1 % of a cell; the plane's nodes act through the B-spline
    stencil, so contact starts up to 1.5 cells early. Tunnelling: the lowest particle goes below
    the plane by more than a cell.
    """
    verts, faces = cube_mesh(case.side)
    pts = torch.from_numpy(surface_points(verts, faces, case.surface_spacing)).float()
    pts[:, 2] += case.height + case.side / 2
    cloud = gaussians_at(pts, case.surface_spacing / 2)
    filled = physgaussian_object(cloud, PhysGaussianFill(resolution=case.fill_resolution, render_fill=False))
    frames = int(round(case.duration / case.frame_dt))
    cfg = {"material": "jelly", "E": case.E, "nu": 0.3, "density": case.density, "n_grid": case.n_grid,
           "substep_dt": case.substep_dt, "frame_dt": case.frame_dt, "frame_num": frames, "g": [0, 0, -G],
           "metres_per_unit": 1.0, "rpic_damping": case.rpic_damping,
           "boundary_conditions": [{"type": "bounding_box"}]}
    scene = None
    if case.floor == "scene":  # a sheet of Gaussians on z = 0, denser than the grid's nodes
        a = torch.arange(-2 * case.side, 2 * case.side + 1e-9, case.surface_spacing / 2)
        x, y = torch.meshgrid(a, a, indexing="ij")
        scene = gaussians_at(torch.stack([x, y, torch.zeros_like(x)], -1).reshape(-1, 3), case.surface_spacing / 2)
    else:
        cfg["boundary_conditions"].append({"type": "surface_collider", "point": [0, 0, 0], "normal": [0, 0, 1],
                                           "surface": "sticky"})
    fall_depth = (case.height + 0.5 * case.side) / case.side
    m = simulate(filled.cloud, cfg, out, interior=filled.interior, fall_depth=fall_depth, scene=scene)
    com = np.asarray(m["centre_of_mass"])[:, 2]
    n = np.arange(len(com)) * round(case.frame_dt / case.substep_dt)
    free = com[0] - G * case.substep_dt ** 2 * n * (n + 1) / 2
    cell = m["units"]["cell_size_m"]
    short = np.nonzero(com - free > 0.01 * cell)[0]
    contact = float(short[0] * case.frame_dt) if len(short) else None
    return {"contact_time": contact, "rest_height": float(com[-1]), "lowest_height": float(com.min()),
            "lowest_particle": m["lowest_particle_along_up"], "cell_m": cell, "particles": m["particles"], "metrics": m}


def elastic_drop(case: Drop, out) -> dict:
    """Both drops and the analytic contact time; heights are of the centre of mass above the plane."""
    return {"case": case, "pybullet": pybullet_drop(case), "mpm": mpm_drop(case, out),
            "analytic_contact_time": case.analytic_contact_time(), "rest_height_truth": case.side / 2}
