"""Boundary conditions for the MLS-MPM solver (paper §4.3, PhysGaussian's list).

Each condition is a typed dataclass with a time window and lives in simulation
space (the grid spans [0, grid_lim]³); a config in world units is converted into
it by :mod:`decoupled_gaussian.simulate.units`. Grid conditions act on node velocities
in the grid update; particle conditions act on particles before P2G. They are
converted once to the kernel structs below, so the kernels only see arrays.

Boxes (cuboid, particle impulse, enforced translation) carry ``axes``: the rows are
the box's edge directions in simulation space. A box given axis-aligned in world
units is a turned box in the grid whenever the world's up is not +z.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import warp as wp

INF = 1.0e30

# Grid condition kinds.
GRID_PLANE = wp.constant(0)
GRID_CUBOID = wp.constant(1)
# Particle condition kinds.
P_IMPULSE = wp.constant(0)
P_OBJECT_IMPULSE = wp.constant(1)
P_TRANSLATE = wp.constant(2)
P_ROTATE = wp.constant(3)
P_TEAR = wp.constant(4)

# Planar collider surfaces.
STICKY = wp.constant(0)
SLIP = wp.constant(1)
SEPARATE = wp.constant(2)

SURFACES = {"sticky": STICKY, "slip": SLIP, "separate": SEPARATE}

Axes = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]
"""A box's edge directions as the rows of a rotation (None on a box: the grid's axes)."""


@dataclass
class BoundingBox:
    """Walls `padding` cells inside the grid; sticky zeroes the node velocity, slip only its inward part."""

    padding: int = 3
    sticky: bool = False


@dataclass
class SceneDirichlet:
    """Grid nodes holding restored scene Gaussians get velocity 0 (sticky contact with the real surface, §4.3).

    ``velocity`` moves the scene during [start_time, end_time) (enforce_scene_translation).
    """

    points: torch.Tensor  # [M, 3] scene Gaussian centres in simulation space
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    start_time: float = 0.0
    end_time: float = INF


@dataclass
class PlaneCollider:
    """Half space behind the plane through `point` with outward `normal` (surface_collider).

    sticky: nodes behind it stop; slip: their normal velocity is removed; separate:
    only velocity into the plane is removed. Friction (Coulomb) slows the tangential part.
    """

    point: tuple[float, float, float]
    normal: tuple[float, float, float]
    surface: str = "sticky"
    friction: float = 0.0
    start_time: float = 0.0
    end_time: float = INF


@dataclass
class Cuboid:
    """Grid nodes inside the box (centre `point`, half extents `size`) take `velocity` (PhysGaussian cuboid)."""

    point: tuple[float, float, float]
    size: tuple[float, float, float]
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    start_time: float = 0.0
    end_time: float = INF
    axes: Axes | None = None
    source: str = ""
    """The condition as the user wrote it, for messages (:func:`describe`)."""


@dataclass
class ParticleImpulse:
    """Force on each particle in the box (centre `point`, half extents `size`) for `num_dt` substeps:
    Δv = f Δt / m_p."""

    force: tuple[float, float, float]
    point: tuple[float, float, float]
    size: tuple[float, float, float]
    num_dt: int = 1
    start_time: float = 0.0
    axes: Axes | None = None
    source: str = ""


@dataclass
class ObjectImpulse:
    """Total force on an object (all objects when object_id is -1) for `num_dt` substeps, spread by mass.

    The object's momentum changes by force · num_dt · Δt.
    """

    force: tuple[float, float, float]
    num_dt: int = 1
    start_time: float = 0.0
    object_id: int = -1


@dataclass
class EnforceParticleTranslation:
    """Particles in the box move at `velocity` during the window."""

    point: tuple[float, float, float]
    size: tuple[float, float, float]
    velocity: tuple[float, float, float]
    start_time: float = 0.0
    end_time: float = INF
    axes: Axes | None = None
    source: str = ""


@dataclass
class EnforceParticleRotation:
    """Particles in a cylinder (axis `normal` through `point`) spin about it and translate along it."""

    point: tuple[float, float, float]
    normal: tuple[float, float, float]
    half_height_and_radius: tuple[float, float]
    rotation_scale: float
    translation_scale: float = 0.0
    start_time: float = 0.0
    end_time: float = INF
    source: str = ""


@dataclass
class ReleaseParticlesSequentially:
    """Particles are held still, then released layer by layer along `normal` from start to end position."""

    normal: tuple[float, float, float]
    start_position: float
    end_position: float
    num_layers: int
    start_time: float
    end_time: float

    def hold_until(self, x: torch.Tensor) -> torch.Tensor:  # [N] release time per particle
        n = torch.tensor(self.normal, dtype=x.dtype, device=x.device)
        s = (x @ (n / n.norm()) - self.start_position) / (self.end_position - self.start_position)
        layer = torch.clamp(torch.floor(s * self.num_layers), 0, self.num_layers - 1)
        return self.start_time + (layer + 1) / self.num_layers * (self.end_time - self.start_time)


@dataclass
class TearObject:
    """Sever the material at `start_time`: particles within width/2 of the plane are fully damaged (stress-free)."""

    point: tuple[float, float, float]
    normal: tuple[float, float, float]
    width: float
    start_time: float = 0.0


GRID_TYPES = (BoundingBox, SceneDirichlet, PlaneCollider, Cuboid)
REGION_TYPES = (Cuboid, ParticleImpulse, EnforceParticleTranslation, EnforceParticleRotation)
"""Conditions that act only inside their box (or cylinder): where it misses the grid they never act."""


def describe(bc) -> str:
    """A region condition as the user wrote it (``source``: the config's path and values), or its type and box in
    simulation units when it was built in code."""
    if bc.source:
        return bc.source
    size = bc.half_height_and_radius if isinstance(bc, EnforceParticleRotation) else bc.size
    return f"{type(bc).__name__} at point {list(bc.point)}, size {list(size)} (simulation units)"


def region_bounds(bc) -> tuple[np.ndarray, np.ndarray]:  # [3], [3]
    """Axis-aligned bounds in simulation space of a region condition: its box turned by its axes (a box's half
    extent along grid axis j is sum_i |axes[i][j]| size[i]), or a cylinder's centre ± its half height + radius."""
    c = np.asarray(bc.point, dtype=np.float64)
    if isinstance(bc, EnforceParticleRotation):
        reach = np.full(3, float(sum(bc.half_height_and_radius)))
    else:
        axes = np.eye(3) if bc.axes is None else np.asarray(bc.axes, dtype=np.float64)
        reach = np.abs(axes).T @ np.asarray(bc.size, dtype=np.float64)
    return c - reach, c + reach


def in_box_torch(x: torch.Tensor, bc) -> torch.Tensor:  # [N, 3] -> [N] bool
    """Which points lie in a box condition's box (the kernels' :func:`in_box`)."""
    axes = torch.eye(3) if bc.axes is None else torch.tensor(bc.axes)
    d = (x.double() - torch.tensor(bc.point, dtype=torch.float64, device=x.device)) @ axes.double().to(x.device).T
    return (d.abs() <= torch.tensor(bc.size, dtype=torch.float64, device=x.device)).all(dim=1)
PARTICLE_TYPES = (ParticleImpulse, ObjectImpulse, EnforceParticleTranslation, EnforceParticleRotation, TearObject)


@wp.struct
class GridCondition:
    """A planar collider or a cuboid velocity box, active for t0 <= t < t1."""

    kind: int
    t0: float
    t1: float
    point: wp.vec3
    normal: wp.vec3
    half: wp.vec3
    axes: wp.mat33
    velocity: wp.vec3
    surface: int
    friction: float


@wp.struct
class ParticleCondition:
    """An impulse, enforced velocity or tear acting on particles, active for t0 <= t < t1."""

    kind: int
    t0: float
    t1: float
    point: wp.vec3
    half: wp.vec3
    axes: wp.mat33
    axis: wp.vec3
    vector: wp.vec3
    rotation_scale: float
    translation_scale: float
    inv_total_mass: float
    object_id: int


def _unit(v) -> wp.vec3:
    a = np.asarray(v, dtype=np.float64)
    return wp.vec3(*(a / np.linalg.norm(a)))


def _axes(bc) -> wp.mat33:
    """A condition's box axes for the kernels (the identity for boxes along the grid and for other kinds)."""
    axes = getattr(bc, "axes", None)
    return wp.mat33(*np.eye(3).ravel()) if axes is None else wp.mat33(*np.asarray(axes, dtype=np.float64).ravel())


def grid_condition_structs(bcs: list, dt: float) -> list[GridCondition]:
    out = []
    for bc in bcs:
        g = GridCondition()
        g.axes = _axes(bc)
        if isinstance(bc, PlaneCollider):
            g.kind, g.point, g.normal = GRID_PLANE, wp.vec3(*bc.point), _unit(bc.normal)
            g.surface, g.friction = SURFACES[bc.surface], bc.friction
        elif isinstance(bc, Cuboid):
            g.kind, g.point, g.half = GRID_CUBOID, wp.vec3(*bc.point), wp.vec3(*bc.size)
            g.velocity = wp.vec3(*bc.velocity)
        else:
            continue
        g.t0, g.t1 = bc.start_time - 0.5 * dt, bc.end_time - 0.5 * dt
        out.append(g)
    return out


def particle_condition_structs(bcs: list, dt: float, object_mass: dict[int, float]) -> list[ParticleCondition]:
    """Kernel structs; windows are shifted by half a substep so `num_dt` counts substeps exactly."""
    out = []
    for bc in bcs:
        p = ParticleCondition()
        p.object_id = -1
        p.half = wp.vec3(INF, INF, INF)
        p.axes = _axes(bc)
        if isinstance(bc, (ParticleImpulse, ObjectImpulse)):
            p.vector = wp.vec3(*bc.force)
            end = bc.start_time + bc.num_dt * dt
            if isinstance(bc, ParticleImpulse):
                p.kind, p.point, p.half = P_IMPULSE, wp.vec3(*bc.point), wp.vec3(*bc.size)
            else:
                p.kind, p.object_id = P_OBJECT_IMPULSE, bc.object_id
                p.inv_total_mass = 1.0 / object_mass[bc.object_id]
        elif isinstance(bc, EnforceParticleTranslation):
            p.kind, p.point, p.half = P_TRANSLATE, wp.vec3(*bc.point), wp.vec3(*bc.size)
            p.vector = wp.vec3(*bc.velocity)
            end = bc.end_time
        elif isinstance(bc, EnforceParticleRotation):
            p.kind, p.point, p.axis = P_ROTATE, wp.vec3(*bc.point), _unit(bc.normal)
            h, r = bc.half_height_and_radius
            p.half = wp.vec3(h, r, 0.0)
            p.rotation_scale, p.translation_scale = bc.rotation_scale, bc.translation_scale
            end = bc.end_time
        elif isinstance(bc, TearObject):
            p.kind, p.point, p.axis = P_TEAR, wp.vec3(*bc.point), _unit(bc.normal)
            p.half = wp.vec3(0.5 * bc.width, 0.0, 0.0)
            end = bc.start_time + dt
        else:
            continue
        p.t0, p.t1 = bc.start_time - 0.5 * dt, end - 0.5 * dt
        out.append(p)
    return out


@wp.func
def in_box(x: wp.vec3, c: wp.vec3, half: wp.vec3, axes: wp.mat33) -> bool:
    d = axes * (x - c)
    return wp.abs(d[0]) <= half[0] and wp.abs(d[1]) <= half[1] and wp.abs(d[2]) <= half[2]


@wp.func
def apply_grid_condition(g: GridCondition, xn: wp.vec3, v: wp.vec3) -> wp.vec3:
    if g.kind == GRID_PLANE:
        if wp.dot(xn - g.point, g.normal) < 0.0:
            if g.surface == STICKY:
                return wp.vec3(0.0)
            vn = wp.dot(v, g.normal)
            if vn < 0.0 or g.surface == SLIP:
                vt = v - vn * g.normal
                lt = wp.length(vt)
                if g.friction > 0.0 and lt > 0.0:
                    vt = vt * wp.max(0.0, 1.0 + g.friction * wp.min(vn, 0.0) / lt)
                return vt
    else:
        if in_box(xn, g.point, g.half, g.axes):
            return g.velocity
    return v


@wp.kernel
def apply_particle_conditions(
    offset: int,  # the first particle of this launch (WarpLauncher.split)
    conds: wp.array(dtype=ParticleCondition),
    times: wp.array(dtype=float),  # the solver's device clock: times[0] is the substep's t
    dt: float,
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    mass: wp.array(dtype=float),
    obj: wp.array(dtype=wp.int32),
    damage: wp.array(dtype=float),
):
    p = wp.tid() + offset
    t = times[0]
    xp = x[p]
    vp = v[p]
    for c in range(conds.shape[0]):
        k = conds[c]
        if t < k.t0 or t >= k.t1:
            continue
        if k.kind == P_IMPULSE:
            if in_box(xp, k.point, k.half, k.axes):
                vp = vp + k.vector * (dt / mass[p])
        elif k.kind == P_OBJECT_IMPULSE:
            if k.object_id < 0 or obj[p] == k.object_id:
                vp = vp + k.vector * (dt * k.inv_total_mass)
        elif k.kind == P_TRANSLATE:
            if in_box(xp, k.point, k.half, k.axes):
                vp = k.vector
        elif k.kind == P_ROTATE:
            r = xp - k.point
            along = wp.dot(r, k.axis)
            radial = r - along * k.axis
            if wp.abs(along) <= k.half[0] and wp.length(radial) <= k.half[1]:
                vp = k.rotation_scale * wp.cross(k.axis, radial) + k.translation_scale * k.axis
        else:
            if wp.abs(wp.dot(xp - k.point, k.axis)) <= k.half[0]:
                damage[p] = 1.0
    v[p] = vp
