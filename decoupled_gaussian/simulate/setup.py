"""Automatic set-up of the simulation space (paper §4.3): gravity alignment and the sim area.

The solver works in a normalised box [0, grid_lim]³ with gravity along −z. The
support plane's normal (segment stage, RANSAC) gives "up"; the rotation taking
it to +z is applied to means and covariances, and to SH through Wigner-D
(``decoupled_gaussian.sh.rotate_sh``). The sim area is the object's bounding
box in that frame, grown by a margin and extended downwards by the space the
object can fall into, scaled to fit inside the grid's walls. Every output is
mapped back to the world frame by the inverse transform.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from decoupled_gaussian.errors import UserError
from decoupled_gaussian.gaussians import GaussianCloud
from decoupled_gaussian.simulate.solver import Particles, estimate_particle_volumes


def rotation_between(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:  # [3], [3] -> [3, 3]
    """The smallest rotation taking unit direction a to b (Rodrigues), float64."""
    a = torch.nn.functional.normalize(a.double(), dim=0)
    b = torch.nn.functional.normalize(b.double(), dim=0)
    v, c = torch.linalg.cross(a, b), torch.dot(a, b)
    if c < -1 + 1e-12:  # opposite: half turn about any axis perpendicular to a
        axis = torch.linalg.cross(a, torch.eye(3, dtype=a.dtype)[int(torch.argmin(a.abs()))])
        axis = torch.nn.functional.normalize(axis, dim=0)
        return 2 * torch.outer(axis, axis) - torch.eye(3, dtype=a.dtype)
    K = torch.tensor([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]], dtype=a.dtype)
    return torch.eye(3, dtype=a.dtype) + K + K @ K / (1 + c)


@dataclass
class SimSpace:
    """x_sim = scale · R (x_world − origin) + offset; R takes the world's up direction to +z."""

    R: torch.Tensor  # [3, 3]
    origin: torch.Tensor  # [3] world point
    scale: float
    offset: torch.Tensor  # [3] where origin lands in simulation space

    def to_sim(self, x: torch.Tensor) -> torch.Tensor:  # [N, 3]
        R, o, off = (t.to(x) for t in (self.R, self.origin, self.offset))
        return self.scale * (x - o) @ R.T + off

    def to_world(self, x: torch.Tensor) -> torch.Tensor:  # [N, 3]
        R, o, off = (t.to(x) for t in (self.R, self.origin, self.offset))
        return (x - off) @ R / self.scale + o

    def cloud_to_sim(self, cloud: GaussianCloud) -> GaussianCloud:
        R, o, off = self.R.to(cloud.means), self.origin.to(cloud.means), self.offset.to(cloud.means)
        return cloud.transform(R, off - self.scale * (R @ o), self.scale)

    def cloud_to_world(self, cloud: GaussianCloud) -> GaussianCloud:
        R, o, off = self.R.to(cloud.means), self.origin.to(cloud.means), self.offset.to(cloud.means)
        return cloud.transform(R.T, o - (R.T @ off) / self.scale, 1.0 / self.scale)


def has_extent(points: torch.Tensor) -> bool:  # [N, 3]
    """Whether the points span more than float32 rounding (a 1-Gaussian object does not): sizes derived from
    their extent (the simulation area, the orbit's distance) need it."""
    p = points.double()
    return float((p.max(0).values - p.min(0).values).max()) > 1e-6 * max(1.0, float(p.abs().max()))


def derive_sim_space(object_points: torch.Tensor, up: torch.Tensor, grid_lim: float, n_grid: int,
                     padding: int = 3, margin: float = 0.25, fall_depth: float = 1.0) -> SimSpace:
    """Fit the object, grown by `margin` (fraction of its size) and `fall_depth` (object heights below it), in the grid.

    object_points: [N, 3] world positions (Gaussians and interior points); up: [3] support normal.
    """
    if object_points.shape[0] == 0:
        raise UserError("simulate: the object has no points to build the simulation area from")
    if not torch.isfinite(up).all() or up.norm() == 0:
        raise UserError("simulate: the support plane normal (up direction) must be a finite non-zero vector")
    R = rotation_between(up, torch.tensor([0.0, 0.0, 1.0]))
    p = object_points.double() @ R.T
    lo, hi = p.min(0).values, p.max(0).values
    if not has_extent(object_points):
        raise UserError(f"simulate: the object has no extent (its {len(p)} point(s) lie at one point), so no "
                        "simulation area can be sized from it; give the config a sim_area")
    size = (hi - lo).clamp_min(1e-9)
    grow = margin * size.max()
    area_lo = lo - grow
    area_hi = hi + grow
    area_lo[2] = lo[2] - fall_depth * size[2] - grow
    dx = grid_lim / n_grid
    room = grid_lim - 2 * (padding + 1) * dx
    scale = float(room / (area_hi - area_lo).max())
    centre = 0.5 * (area_lo + area_hi)
    offset = torch.full((3,), grid_lim / 2, dtype=torch.float64)
    offset[2] = (padding + 1) * dx + scale * (centre[2] - area_lo[2])
    origin = R.T @ centre
    return SimSpace(R=R.float(), origin=origin.float(), scale=scale, offset=offset.float())


def build_particles(gaussians_sim: torch.Tensor, interior_sim: torch.Tensor | None, dx: float,
                    material: torch.Tensor | None = None, object_id: torch.Tensor | None = None) -> Particles:
    """Particles = the object's Gaussian centres first, then its dense interior points (§4.2.1, §4.3).

    Interior points simulate but do not render: the caller renders the first
    len(gaussians_sim) particles. Volumes split each occupied cell among its particles.
    """
    x = gaussians_sim if interior_sim is None else torch.cat([gaussians_sim, interior_sim.to(gaussians_sim)])
    return Particles(x=x, vol=estimate_particle_volumes(x, dx), material=material, object_id=object_id)
