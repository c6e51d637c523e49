"""A config in world units turned into the solver's box units (issue 20).

The solver works in the box [0, grid_lim]³ that :class:`~decoupled_gaussian.simulate.setup.SimSpace`
maps the scene into: x_box = s·R(x − o) + offset, with s box units per world unit. Time is the
same in both. A config in ``"units": "world"`` gives g in world units/s², E and yield stresses in Pa,
density in kg/m³, lengths in world units, velocities in world units/s and forces in kg·world unit/s²
(newtons when a world unit is a metre), with ``metres_per_unit`` metres per world unit.

With L = metres_per_unit / s metres per box unit, lengths, velocities and accelerations scale by s;
Cauchy's momentum equation ρ a = ∇·σ + ρ g keeps its form in box coordinates when the density is
taken as ρ L² and every stress (E, yield stresses, viscosity, melting targets) is left as it is:
ρL² · a/L = L ∇·σ + ρL² · g/L. So only densities change, and the elastic time-step bound
Δx_box·√(ρL²/M) equals the metric Δx·√(ρ/M). The box mass of a body is its mass in kg over L
(ρL² · V/L³), so a force F changes a box velocity by (s/L)·R·F·Δt over that box mass, as F·Δt
changes the world momentum of the kilogram mass. Outputs go back through ``SimSpace.to_world``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from decoupled_gaussian.simulate import boundary as bcm
from decoupled_gaussian.simulate.config import SceneTranslation, SimConfig
from decoupled_gaussian.simulate.setup import SimSpace

STANDARD_GRAVITY = 9.8
"""m/s², down: the gravity of a world-units config that gives no g."""


@dataclass(frozen=True)
class BoxUnits:
    """The world→box conversion of one run: its SimSpace and the metres per world unit."""

    space: SimSpace
    metres_per_unit: float

    @property
    def scale(self) -> float:
        """Box units per world unit (s)."""
        return float(self.space.scale)

    @property
    def metres_per_box_unit(self) -> float:
        """L = metres_per_unit / s."""
        return self.metres_per_unit / self.scale

    def _R(self) -> np.ndarray:
        return self.space.R.double().numpy()

    def position(self, p) -> tuple[float, ...]:
        """A world point → box point."""
        R, o, off = self._R(), self.space.origin.double().numpy(), self.space.offset.double().numpy()
        return tuple(float(v) for v in self.scale * R @ (np.asarray(p, np.float64) - o) + off)

    def direction(self, d) -> tuple[float, ...]:
        """A world direction → box direction (same length)."""
        return tuple(float(v) for v in self._R() @ np.asarray(d, np.float64))

    def vector(self, v) -> tuple[float, ...]:
        """A velocity (world units/s) or acceleration → box units."""
        return tuple(float(x) for x in self.scale * self._R() @ np.asarray(v, np.float64))

    def lengths(self, lengths) -> tuple[float, ...]:
        """Lengths (half extents, radii) → box units; also speeds along a given axis."""
        return tuple(self.scale * float(x) for x in lengths)

    def force(self, f) -> tuple[float, ...]:
        """A force (kg·world unit/s²) → the box force that gives the same velocity change (module docstring)."""
        k = self.scale / self.metres_per_box_unit
        return tuple(float(x) for x in k * self._R() @ np.asarray(f, np.float64))

    def density(self, rho: float) -> float:
        """kg/m³ → the box density ρL² under which stresses stay in Pa."""
        return rho * self.metres_per_box_unit ** 2

    def box_axes(self) -> bcm.Axes:
        """The box edges of a world-axis-aligned box, as rows in the grid (Rᵀ: box x = R·world x)."""
        return tuple(tuple(float(v) for v in row) for row in self._R().T)

    def along(self, position: float, normal) -> float:
        """A signed distance along ``normal`` from the world origin → along R·normal from the box origin."""
        n = np.asarray(normal, np.float64) / np.linalg.norm(normal)
        o, off = self.space.origin.double().numpy(), self.space.offset.double().numpy()
        return float(self.scale * (position - n @ o) + off @ (self._R() @ n))


_FIELD_KINDS = {
    "point": "position", "normal": "direction", "velocity": "vector", "force": "force", "size": "lengths",
    "half_height_and_radius": "lengths",
}
"""How each boundary-condition field converts; scalar lengths and speeds are listed in _SCALAR_LENGTHS."""
_SCALAR_LENGTHS = ("width", "translation_scale")
_BOXES = (bcm.Cuboid, bcm.ParticleImpulse, bcm.EnforceParticleTranslation)


def condition_in_box(bc, units: BoxUnits):
    """One boundary condition with its coordinates, velocities and forces in the box."""
    if isinstance(bc, bcm.BoundingBox):  # its padding is in cells already
        return bc
    changes = {name: getattr(units, kind)(getattr(bc, name)) for name, kind in _FIELD_KINDS.items()
               if hasattr(bc, name)}
    changes.update({name: units.scale * getattr(bc, name) for name in _SCALAR_LENGTHS if hasattr(bc, name)})
    if isinstance(bc, _BOXES):
        changes["axes"] = units.box_axes()
    if isinstance(bc, bcm.ReleaseParticlesSequentially):
        changes.update(start_position=units.along(bc.start_position, bc.normal),
                       end_position=units.along(bc.end_position, bc.normal))
    return dataclasses.replace(bc, **changes)


def gravity_magnitude(cfg: SimConfig, metres_per_unit: float | None) -> float:
    """|g| in the config's units: the config's g, or 9.8 m/s² in world units when it gives none."""
    if cfg.gravity_given or cfg.units == "simulation":
        return float(np.linalg.norm(cfg.options.gravity))
    return STANDARD_GRAVITY / metres_per_unit


def config_in_box(cfg: SimConfig, units: BoxUnits | None) -> SimConfig:
    """``cfg`` as the solver runs it: gravity along −z (the box's up is +z) and, for a world-units config
    (``units`` given), every quantity in box units. A simulation-units config keeps its values."""
    g = gravity_magnitude(cfg, None if units is None else units.metres_per_unit)
    options = dataclasses.replace(cfg.options, gravity=(0.0, 0.0, -g * (1.0 if units is None else units.scale)))
    if units is None:
        return dataclasses.replace(cfg, options=options)
    st = cfg.scene_translation
    return dataclasses.replace(
        cfg, options=options, units="simulation",
        materials=[dataclasses.replace(m, density=units.density(m.density)) for m in cfg.materials],
        boundary_conditions=[condition_in_box(bc, units) for bc in cfg.boundary_conditions],
        scene_translation=None if st is None else SceneTranslation(units.vector(st.velocity), st.start_time,
                                                                    st.end_time))
