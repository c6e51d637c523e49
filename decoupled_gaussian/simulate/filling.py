"""PhysGaussian's internal filling (Xie et al. 2024, "Internal Filling"): particles inside a captured surface.

The simulate stage uses it for the official config's ``particle_filling`` key, and the decoupling
benchmark's PhysGaussian baseline is exactly this filling on the raw segmented object
(:mod:`decoupled_gaussian.bench.baselines`, which also builds GIC's field on the same :class:`Grid`).

A :class:`BaselineObject`'s ``cloud`` holds every Gaussian that renders (and simulates); ``interior`` holds
simulation-only points, like restore's ``object_interior.npy``. ``cloud`` never carries restore's
``interior`` flag (an input with it is refused), so nothing is simulated twice. Gaussians the filling
adds to ``cloud`` are marked ``extras["filled"] = 1`` (0 for the input's Gaussians), so metrics of the
captured surface can leave them out.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np
import torch
from scipy.spatial import cKDTree

from ..errors import UserError
from ..gaussians import GaussianCloud

FILLED = "filled"
"""Extra channel of a baseline's cloud: 1 for Gaussians the baseline added, 0 for the input's."""


@dataclass
class BaselineObject:
    cloud: GaussianCloud  # [N] Gaussians to render (and simulate); added ones have extras["filled"] = 1
    interior: torch.Tensor  # [M, 3] simulation-only particle positions (may be [0, 3])
    seconds: float


# --------------------------------------------------------------------------- opacity field on a grid


@dataclass
class Grid:
    """Cubic cells over a box: cell (i, j, k) has centre origin + (i + ½, j + ½, k + ½)·cell."""

    origin: torch.Tensor  # [3]
    cell: float
    dims: tuple[int, int, int]

    def centres(self, index: torch.Tensor) -> torch.Tensor:  # [M, 3] integer cell indices -> [M, 3] world
        return self.origin + (index.to(self.origin) + 0.5) * self.cell

    def refined(self) -> "Grid":
        """The same box with cells halved (each cell splits into 2×2×2)."""
        return Grid(self.origin, self.cell / 2, tuple(2 * d for d in self.dims))


def box_grid(points: torch.Tensor, resolution: int, pad_cells: int = 2) -> Grid:
    """``resolution`` cells along the longest side of the points' box, ``pad_cells`` more on every side."""
    if len(points) == 0:
        raise UserError("object cloud is empty: nothing to fill (check the segment stage's object.ply)")
    if resolution < 4:
        raise UserError(f"fill resolution must be at least 4, got {resolution}")
    lo, hi = points.min(0).values.double(), points.max(0).values.double()
    cell = max(float((hi - lo).max()), 1e-6) / resolution
    dims = tuple(int(math.ceil(float(s) / cell - 1e-9)) + 2 * pad_cells for s in hi - lo)
    dims = tuple(max(d, 1 + 2 * pad_cells) for d in dims)
    centre = (lo + hi) / 2
    origin = centre - torch.tensor(dims, dtype=torch.float64) * cell / 2
    return Grid(origin.float().to(points.device), cell, dims)


def opacity_field(cloud: GaussianCloud, grid: Grid, sigmas: float = 3.0, min_scale_cells: float = 0.5,
                  budget: int = 4_000_000) -> torch.Tensor:
    """PhysGaussian's opacity field d(x) = Σ_p σ_p exp(−½ (x − x_p)ᵀ Σ_p⁻¹ (x − x_p)) at cell centres.

    Each Σ_p is widened by (min_scale_cells·cell)²·I first: PhysGaussian trains with an anisotropy
    regulariser, our prepare stage flattens Gaussians to discs thinner than a cell, and a disc that
    thin would fall between cell centres. Kernels are cut at ``sigmas`` standard deviations.
    Evaluated in chunks of at most ``budget`` Gaussian–cell pairs (memory bound). Gaussians centred
    outside the grid are left out (the grids here are built around the means). Returns ``grid.dims``.
    """
    means = cloud.means.detach().float()
    cov = cloud.covariances.detach().float() + (min_scale_cells * grid.cell) ** 2 * torch.eye(3, device=means.device)
    inv = torch.linalg.inv(cov)
    opac = cloud.opacities.detach().float()
    dims = torch.tensor(grid.dims, device=means.device)
    base = torch.floor((means - grid.origin) / grid.cell).long()
    ok = ((base >= 0) & (base < dims)).all(-1)
    reach = torch.ceil(sigmas * torch.diagonal(cov, dim1=-2, dim2=-1).sqrt().max(-1).values / grid.cell).long()
    reach = reach.clamp(1, int(dims.max()))
    # a margin of the widest reach around the grid: no bounds checks, the margin is cut off at the end
    pad = int(reach[ok].max()) if ok.any() else 0
    padded = [d + 2 * pad for d in grid.dims]
    strides = torch.tensor([padded[1] * padded[2], padded[2], 1], device=means.device)
    flat_base = ((base + pad) * strides).sum(-1)
    to_base = grid.centres(base) - means  # [N, 3] from each mean to the centre of its cell
    field = torch.zeros(padded[0] * padded[1] * padded[2], device=means.device)
    for r in torch.unique(reach[ok]).tolist():
        sel = torch.nonzero((reach == r) & ok)[:, 0]
        span = torch.arange(-r, r + 1, device=means.device)
        offsets = torch.stack(torch.meshgrid(span, span, span, indexing="ij"), -1).reshape(-1, 3)
        flat_offsets = (offsets * strides).sum(-1)
        step = max(1, budget // len(offsets))
        for chunk in sel.split(step):
            d = to_base[chunk, None, :] + offsets.float() * grid.cell  # [n, K, 3] cell centre − mean
            q = (torch.bmm(d, inv[chunk]) * d).sum(-1)  # [n, K] squared Mahalanobis distance
            keep = q <= sigmas**2
            field.index_add_(0, (flat_base[chunk, None] + flat_offsets)[keep],
                             (opac[chunk, None] * torch.exp(-0.5 * q))[keep])
    x, y, z = grid.dims
    return field.reshape(padded)[pad:pad + x, pad:pad + y, pad:pad + z].contiguous()


def seen_along_all_axes(field: torch.Tensor, threshold: float) -> torch.Tensor:
    """Cells whose rays along ±x, ±y, ±z each accumulate at least ``threshold`` opacity (the cell excluded)."""
    hit = torch.ones_like(field, dtype=torch.bool)
    for axis in range(3):
        forward = field.cumsum(axis) - field  # cells before this one along the axis
        backward = field.flip(axis).cumsum(axis).flip(axis) - field  # cells after it
        hit &= (forward >= threshold) & (backward >= threshold)
    return hit


def nearest_copies(source: GaussianCloud, points: torch.Tensor) -> GaussianCloud:
    """Gaussians at ``points`` with every attribute (SH, opacity, scale, rotation, extras) of the nearest
    Gaussian of ``source``."""
    _, j = cKDTree(source.means.detach().cpu().numpy()).query(points.detach().cpu().numpy())
    copy = source.detach().subset(torch.as_tensor(np.atleast_1d(j), device=source.device).long())
    return replace(copy, means=points.to(copy.means))


def flagged(cloud: GaussianCloud, value: float) -> GaussianCloud:
    return replace(cloud, extras={**cloud.extras, FILLED: torch.full((len(cloud),), value, device=cloud.device)})


def with_added(obj: GaussianCloud, added: GaussianCloud) -> GaussianCloud:
    """``obj`` then ``added``, flagged 0 and 1 in ``extras['filled']``."""
    return GaussianCloud.concat([flagged(obj.detach(), 0.0), flagged(added, 1.0)])


def no_points(device: torch.device) -> torch.Tensor:
    return torch.zeros((0, 3), device=device)


def check_fill_input(cloud: GaussianCloud, what: str, name: str = "object") -> None:
    """The segmented input, not a restored one: restore's interior flag would be taken for surface."""
    if len(cloud) == 0:
        raise UserError(f"{what}: the {name} cloud is empty (check the segment stage's {name}.ply)")
    if "interior" in cloud.extras:
        raise UserError(f"{what}: the {name} cloud carries restore's 'interior' flag; baselines take the segment "
                        f"stage's {name}.ply")


def check_field_settings(what: str, threshold: float, sigmas: float) -> None:
    if not threshold > 0 or not sigmas > 0:
        raise UserError(f"{what}: threshold and sigmas must be positive, got {threshold} and {sigmas}")


@dataclass(frozen=True)
class PhysGaussianFill:
    """PhysGaussian's internal filling (Xie et al. 2024, "Internal Filling")."""

    resolution: int = 64
    """Grid cells along the longest side of the object's bounding box."""
    threshold: float = 0.5
    """σ_th: a cell at or above this opacity is surface; a ray meets the surface once it has accumulated this much."""
    sigmas: float = 3.0
    """Kernels are splatted out to this many standard deviations."""
    min_scale_cells: float = 0.5
    """Each kernel is widened by this many cells (isotropically) so discs thinner than a cell register."""
    render_fill: bool = True
    """True (PhysGaussian): fill particles join the rendered cloud with their nearest Gaussian's appearance;
    False: they are simulation-only points in ``BaselineObject.interior``."""


def physgaussian_object(obj: GaussianCloud, config: PhysGaussianFill = PhysGaussianFill()) -> BaselineObject:
    """The raw object Gaussians plus interior particles at the cells every axis ray sees enclosed.

    An empty cell (opacity < σ_th) is interior when the rays along all six axis directions meet
    the surface. An open shell is not filled, and the missing bottom of a captured object stays
    missing (no scene or surface restoration).
    """
    check_fill_input(obj, "PhysGaussian fill")
    check_field_settings("PhysGaussian fill", config.threshold, config.sigmas)
    t0 = time.perf_counter()
    grid = box_grid(obj.means.detach(), config.resolution)
    field = opacity_field(obj, grid, config.sigmas, config.min_scale_cells)
    inside = (field < config.threshold) & seen_along_all_axes(field, config.threshold)
    points = grid.centres(torch.nonzero(inside))
    if config.render_fill and len(points):
        cloud, interior = with_added(obj, nearest_copies(obj, points)), no_points(obj.device)
    else:
        cloud, interior = flagged(obj.detach(), 0.0), points
    return BaselineObject(cloud, interior, time.perf_counter() - t0)
