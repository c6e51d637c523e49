"""Materials for the MLS-MPM solver: typed configs and the constitutive models (paper §3.2, §4.3).

Every model returns the Kirchhoff stress τ = P Fᵀ, which is what MLS-MPM's P2G
needs (Hu et al. 2018, eq. 16–17). Plastic models project the trial deformation
gradient back onto the yield surface in its singular values (return mapping),
then take the elastic stress of the projected F.

Models and their sources:
- fixed corotated (Stomakhin et al. 2012): τ = 2μ(F − R)Fᵀ + λ(J − 1)J I;
- StVK: S = 2μE + λ tr(E) I with E = ½(FᵀF − I), τ = F S Fᵀ;
- neo-Hookean: τ = μ(FFᵀ − I) + λ log(J) I;
- Drucker–Prager sand (Klár et al. 2016, §7.3), von Mises metal/plasticine and
  viscoplastic foam, all on the Hencky (log) strain with τ = U(2μ ε + λ tr ε)Uᵀ;
- snow (Stomakhin et al. 2013): clamped singular values, hardening e^{ξ(1−J_p)}.
Any model can fracture: a damage variable grows with the largest principal
stretch beyond a threshold and scales the stress by (1 − d) (damage-based
softening). Melting ramps E and the yield stress between two times.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import warp as wp

from decoupled_gaussian.errors import UserError

# Model ids used inside the kernels (names, not magic numbers, everywhere in Python).
FIXED_COROTATED = wp.constant(0)
STVK = wp.constant(1)
NEO_HOOKEAN = wp.constant(2)
DRUCKER_PRAGER = wp.constant(3)
VON_MISES = wp.constant(4)
VISCOPLASTIC = wp.constant(5)
SNOW = wp.constant(6)

MODEL_IDS = {
    "fixed_corotated": FIXED_COROTATED,
    "stvk": STVK,
    "neo_hookean": NEO_HOOKEAN,
    "drucker_prager": DRUCKER_PRAGER,
    "von_mises": VON_MISES,
    "viscoplastic": VISCOPLASTIC,
    "snow": SNOW,
}
# The PhysGaussian / DecoupledGaussian material names and the model each means.
MATERIAL_ALIASES = {
    "jelly": "fixed_corotated",
    "elastic": "fixed_corotated",
    "metal": "von_mises",
    "plasticine": "von_mises",
    "sand": "drucker_prager",
    "foam": "viscoplastic",
    "snow": "snow",
}


def lame(E: float, nu: float) -> tuple[float, float]:
    """(μ, λ) from Young's modulus and Poisson's ratio."""
    return E / (2.0 * (1.0 + nu)), E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))


def drucker_prager_alpha(friction_angle_deg: float) -> float:
    """Klár et al. 2016 eq. 27: α = √(2/3) · 2 sin φ / (3 − sin φ)."""
    s = math.sin(math.radians(friction_angle_deg))
    return math.sqrt(2.0 / 3.0) * 2.0 * s / (3.0 - s)


@dataclass(frozen=True)
class Melting:
    """Material change over time: E and the yield stress ramp linearly from start to end."""

    start_time: float
    end_time: float
    E_end: float
    yield_stress_end: float | None = None


@dataclass(frozen=True)
class Material:
    """One material block; each particle points at one of these (several objects, several materials)."""

    model: str = "fixed_corotated"
    """Constitutive model (a key of MODEL_IDS) or a PhysGaussian name (jelly, metal, sand, foam, snow, plasticine)."""
    E: float = 2e6
    """Young's modulus [Pa]."""
    nu: float = 0.4
    """Poisson's ratio, 0 ≤ ν < 0.5."""
    density: float = 200.0
    """Mass density [kg/m³]."""
    yield_stress: float = 1e4
    """von Mises / viscoplastic yield stress [Pa]."""
    hardening: float = 0.0
    """von Mises linear hardening: yield grows by hardening·E per unit accumulated plastic strain."""
    friction_angle: float = 30.0
    """Drucker–Prager friction angle [degrees]."""
    cohesion: float = 0.0
    """Drucker–Prager cohesion: the log strain per axis the grains tolerate in expansion (0 = dry sand)."""
    viscosity: float = 0.0
    """Viscoplastic relaxation time scale η [Pa·s]; 0 is rate-independent von Mises."""
    snow_compression: float = 2.5e-2
    """Snow critical compression θ_c."""
    snow_stretch: float = 7.5e-3
    """Snow critical stretch θ_s."""
    snow_hardening: float = 10.0
    """Snow hardening coefficient ξ."""
    fracture_stretch: float = 0.0
    """Largest principal stretch at which damage starts (0 disables fracture), e.g. 1.2."""
    fracture_softening: float = 0.1
    """Stretch beyond the threshold at which damage reaches 1."""
    melting: Melting | None = None

    def __post_init__(self) -> None:  # a PhysGaussian name stands for our model of it
        object.__setattr__(self, "model", MATERIAL_ALIASES.get(self.model, self.model))

    def validate(self, where: str = "material") -> None:
        """Raise UserError naming the field when a value is out of range."""
        if self.model not in MODEL_IDS:
            names = sorted(set(MODEL_IDS) | set(MATERIAL_ALIASES))
            raise UserError(f"{where}.material: unknown material {self.model!r}; choose one of {', '.join(names)}")
        checks = [
            ("E", self.E > 0, "must be > 0"),
            ("nu", 0.0 <= self.nu < 0.5, "must satisfy 0 <= nu < 0.5"),
            ("density", self.density > 0, "must be > 0"),
            ("yield_stress", self.yield_stress > 0, "must be > 0"),
            ("hardening", self.hardening >= 0, "must be >= 0"),
            ("friction_angle", 0.0 <= self.friction_angle < 90.0, "must be in [0, 90) degrees"),
            ("cohesion", self.cohesion >= 0, "must be >= 0"),
            ("viscosity", self.viscosity >= 0, "must be >= 0"),
            ("fracture_stretch", self.fracture_stretch == 0 or self.fracture_stretch > 1, "must be 0 (off) or > 1"),
            ("fracture_softening", self.fracture_softening > 0, "must be > 0"),
        ]
        for name, ok, msg in checks:
            value = getattr(self, name)
            if not (ok and np.isfinite(value)):
                raise UserError(f"{where}.{name} = {value!r} {msg}")
        if self.melting is not None:
            m = self.melting
            if not (m.end_time > m.start_time >= 0):
                raise UserError(f"{where}.melting: need 0 <= start_time < end_time, got {m.start_time}, {m.end_time}")
            if not m.E_end > 0:
                raise UserError(f"{where}.melting.E_end = {m.E_end!r} must be > 0")
            if m.yield_stress_end is not None and not m.yield_stress_end > 0:
                raise UserError(f"{where}.melting.yield_stress_end = {m.yield_stress_end!r} must be > 0")

    def max_wave_modulus(self) -> float:
        """Largest P-wave modulus λ + 2μ over the run (the elastic CFL bound uses it)."""
        Es = [self.E] + ([self.melting.E_end] if self.melting else [])
        return max(lam + 2.0 * mu for mu, lam in (lame(E, self.nu) for E in Es))

    def to_struct(self) -> "MaterialParams":
        mu, la = lame(self.E, self.nu)
        p = MaterialParams()
        p.model = MODEL_IDS[self.model]
        p.mu0, p.lam0 = mu, la
        p.yield0 = self.yield_stress
        m = self.melting
        if m is None:
            p.mu1, p.lam1, p.yield1, p.t0, p.t1 = mu, la, self.yield_stress, 0.0, 1.0
        else:
            p.mu1, p.lam1 = lame(m.E_end, self.nu)
            p.yield1 = self.yield_stress if m.yield_stress_end is None else m.yield_stress_end
            p.t0, p.t1 = m.start_time, m.end_time
        p.hardening = self.hardening * self.E
        p.alpha = drucker_prager_alpha(self.friction_angle)
        p.cohesion = self.cohesion
        p.viscosity = self.viscosity
        p.theta_c, p.theta_s, p.xi = self.snow_compression, self.snow_stretch, self.snow_hardening
        p.fracture_stretch = self.fracture_stretch
        p.fracture_softening = self.fracture_softening
        return p


@wp.struct
class MaterialParams:
    """Kernel-side material block; stiffness and yield are ramped from (·0) at t0 to (·1) at t1."""

    model: int
    mu0: float
    lam0: float
    mu1: float
    lam1: float
    yield0: float
    yield1: float
    t0: float
    t1: float
    hardening: float
    alpha: float
    cohesion: float
    viscosity: float
    theta_c: float
    theta_s: float
    xi: float
    fracture_stretch: float
    fracture_softening: float


@wp.func
def ramp(m: MaterialParams, t: float) -> float:
    """Melting schedule weight in [0, 1] at time t."""
    return wp.clamp((t - m.t0) / (m.t1 - m.t0), 0.0, 1.0)


@wp.func
def polar_rotation(A: wp.mat33, q: wp.quat) -> wp.quat:
    """Rotation of A's polar decomposition, warm-started from q (Müller et al. 2016).

    Maximises tr(RᵀA) by axis-angle steps; from last substep's rotation it
    converges in one or two steps, which is far cheaper than an SVD.
    """
    At = wp.transpose(A)
    for _ in range(16):
        Rt = wp.transpose(wp.quat_to_matrix(q))
        omega = wp.cross(Rt[0], At[0]) + wp.cross(Rt[1], At[1]) + wp.cross(Rt[2], At[2])
        omega = omega / (wp.abs(wp.dot(Rt[0], At[0]) + wp.dot(Rt[1], At[1]) + wp.dot(Rt[2], At[2])) + 1.0e-9)
        w = wp.length(omega)
        if w < 1.0e-6:
            break
        q = wp.normalize(wp.quat_from_axis_angle(omega / w, w) * q)
    return q


@wp.func
def fixed_corotated_kirchhoff(F: wp.mat33, R: wp.mat33, mu: float, lam: float) -> wp.mat33:
    J = wp.determinant(F)
    return 2.0 * mu * (F - R) * wp.transpose(F) + wp.identity(n=3, dtype=float) * (lam * (J - 1.0) * J)


@wp.func
def stvk_kirchhoff(F: wp.mat33, mu: float, lam: float) -> wp.mat33:
    identity = wp.identity(n=3, dtype=float)
    E = 0.5 * (wp.transpose(F) * F - identity)
    S = 2.0 * mu * E + identity * (lam * wp.trace(E))
    return F * S * wp.transpose(F)


@wp.func
def neo_hookean_kirchhoff(F: wp.mat33, mu: float, lam: float) -> wp.mat33:
    identity = wp.identity(n=3, dtype=float)
    J = wp.max(wp.determinant(F), 1.0e-6)
    return mu * (F * wp.transpose(F) - identity) + identity * (lam * wp.log(J))


@wp.func
def hencky_kirchhoff(U: wp.mat33, sig: wp.vec3, mu: float, lam: float) -> wp.mat33:
    eps = wp.vec3(wp.log(sig[0]), wp.log(sig[1]), wp.log(sig[2]))
    tr = eps[0] + eps[1] + eps[2]
    d = 2.0 * mu * eps + wp.vec3(lam * tr)
    return U * wp.diag(d) * wp.transpose(U)


@wp.func
def drucker_prager_return(sig: wp.vec3, mu: float, lam: float, alpha: float, cohesion: float) -> wp.vec3:
    """Klár et al. 2016 Algorithm 2 (project the Hencky strain onto the DP cone)."""
    eps = wp.vec3(wp.log(wp.max(sig[0], 1e-6)), wp.log(wp.max(sig[1], 1e-6)), wp.log(wp.max(sig[2], 1e-6)))
    tr = eps[0] + eps[1] + eps[2]
    if tr - cohesion * 3.0 >= 0.0:
        # Expansion: the grains separate, no elastic stress is stored (tip of the cone).
        c = wp.exp(cohesion)
        return wp.vec3(c, c, c)
    dev = eps - wp.vec3(tr / 3.0)
    dev_norm = wp.length(dev)
    if dev_norm < 1.0e-10:
        return sig
    dgamma = dev_norm + (3.0 * lam + 2.0 * mu) / (2.0 * mu) * (tr - cohesion * 3.0) * alpha
    if dgamma <= 0.0:
        return sig
    eps = eps - (dgamma / dev_norm) * dev
    return wp.vec3(wp.exp(eps[0]), wp.exp(eps[1]), wp.exp(eps[2]))


@wp.func
def von_mises_return(sig: wp.vec3, mu: float, yield_stress: float, relax: float) -> wp.vec3:
    """Radial return on the deviatoric Hencky strain; relax < 1 gives viscoplastic (partial) return."""
    eps = wp.vec3(wp.log(wp.max(sig[0], 1e-6)), wp.log(wp.max(sig[1], 1e-6)), wp.log(wp.max(sig[2], 1e-6)))
    tr = eps[0] + eps[1] + eps[2]
    dev = eps - wp.vec3(tr / 3.0)
    dev_norm = wp.length(dev)
    excess = dev_norm - yield_stress / (2.0 * mu)
    if excess <= 0.0:
        return sig
    eps = eps - (relax * excess / dev_norm) * dev
    return wp.vec3(wp.exp(eps[0]), wp.exp(eps[1]), wp.exp(eps[2]))


@wp.struct
class ParticleUpdate:
    """What the fused F/plasticity/stress update returns for one particle."""

    F: wp.mat33
    tau: wp.mat33
    q: wp.quat
    plastic: float
    damage: float


@wp.func
def update_material(m: MaterialParams, F_trial: wp.mat33, q: wp.quat, plastic: float, damage: float,
                    t: float, dt: float) -> ParticleUpdate:
    """Return mapping of F_trial and the Kirchhoff stress of the result, for any model.

    ``plastic`` is the model's internal variable: accumulated plastic strain
    (von Mises hardening) or log J_p (snow). Fracture damage only grows.
    """
    s = ramp(m, t)
    mu = m.mu0 + s * (m.mu1 - m.mu0)
    lam = m.lam0 + s * (m.lam1 - m.lam0)
    ystress = m.yield0 + s * (m.yield1 - m.yield0)
    out = ParticleUpdate()
    out.q = q
    out.plastic = plastic
    F = F_trial
    tau = wp.mat33()
    sig_max = float(0.0)
    if m.model == FIXED_COROTATED:
        out.q = polar_rotation(F, q)
        tau = fixed_corotated_kirchhoff(F, wp.quat_to_matrix(out.q), mu, lam)
    elif m.model == STVK:
        tau = stvk_kirchhoff(F, mu, lam)
    elif m.model == NEO_HOOKEAN:
        tau = neo_hookean_kirchhoff(F, mu, lam)
    else:
        U = wp.mat33()
        sig = wp.vec3()
        V = wp.mat33()
        wp.svd3(F, U, sig, V)
        if m.model == DRUCKER_PRAGER:
            sig = drucker_prager_return(sig, mu, lam, m.alpha, m.cohesion)
        elif m.model == SNOW:
            sig_old = sig
            sig = wp.vec3(wp.clamp(sig[0], 1.0 - m.theta_c, 1.0 + m.theta_s),
                          wp.clamp(sig[1], 1.0 - m.theta_c, 1.0 + m.theta_s),
                          wp.clamp(sig[2], 1.0 - m.theta_c, 1.0 + m.theta_s))
            out.plastic = plastic + wp.log((sig_old[0] * sig_old[1] * sig_old[2]) / (sig[0] * sig[1] * sig[2]))
        else:
            y = ystress + m.hardening * plastic
            relax = float(1.0)
            if m.model == VISCOPLASTIC:
                relax = 1.0 / (1.0 + m.viscosity / (2.0 * mu * dt))
            sig_new = von_mises_return(sig, mu, y, relax)
            d = wp.vec3(wp.log(sig[0] / sig_new[0]), wp.log(sig[1] / sig_new[1]), wp.log(sig[2] / sig_new[2]))
            out.plastic = plastic + wp.length(d)
            sig = sig_new
        F = U * wp.diag(sig) * wp.transpose(V)
        sig_max = wp.max(sig[0], wp.max(sig[1], sig[2]))
        if m.model == SNOW:
            h = wp.exp(m.xi * (1.0 - wp.exp(out.plastic)))
            tau = fixed_corotated_kirchhoff(F, U * wp.transpose(V), mu * h, lam * h)
        else:
            tau = hencky_kirchhoff(U, sig, mu, lam)
    out.damage = damage
    if m.fracture_stretch > 0.0:
        if sig_max == 0.0:
            U2 = wp.mat33()
            sig2 = wp.vec3()
            V2 = wp.mat33()
            wp.svd3(F, U2, sig2, V2)
            sig_max = wp.max(sig2[0], wp.max(sig2[1], sig2[2]))
        grow = wp.clamp((sig_max - m.fracture_stretch) / m.fracture_softening, 0.0, 1.0)
        out.damage = wp.max(damage, grow)
    out.F = F
    out.tau = tau * (1.0 - out.damage)
    return out
