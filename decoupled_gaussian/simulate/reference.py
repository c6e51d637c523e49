"""A tiny pure-NumPy MLS-MPM (float64), used only by tests as independent truth for the Warp solver.

Same algorithm as ``solver.py`` (Hu et al. 2018, quadratic B-splines, APIC),
written the plain way: dense grid, SVD for the polar rotation, no fusion, no
sparsity. Fixed-corotated, StVK and neo-Hookean elasticity, gravity, a slip or
sticky bounding box and planar colliders are enough to check the solver.
"""

from __future__ import annotations

import itertools

import numpy as np


def polar_rotation(F: np.ndarray) -> np.ndarray:  # [N,3,3]
    U, _, Vt = np.linalg.svd(F)
    d = np.linalg.det(U @ Vt)
    U[:, :, 2] *= d[:, None]
    return U @ Vt


def kirchhoff(model: str, F: np.ndarray, mu: float, lam: float) -> np.ndarray:
    """τ = P Fᵀ of the elastic models (same formulas as materials.py, independently written)."""
    identity = np.eye(3)
    J = np.linalg.det(F)[:, None, None]
    Ft = np.swapaxes(F, 1, 2)
    if model == "fixed_corotated":
        R = polar_rotation(F)
        P = 2 * mu * (F - R) + lam * (J - 1) * J * np.linalg.inv(Ft)
    elif model == "stvk":
        E = 0.5 * (Ft @ F - identity)
        P = F @ (2 * mu * E + lam * np.trace(E, axis1=1, axis2=2)[:, None, None] * identity)
    elif model == "neo_hookean":
        Finv_t = np.linalg.inv(Ft)
        P = mu * (F - Finv_t) + lam * np.log(J) * Finv_t
    else:
        raise ValueError(model)
    return P @ Ft


def bspline(fx: np.ndarray) -> np.ndarray:  # [N,3] -> [N,3 offsets,3 axes]
    return np.stack([0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1) ** 2, 0.5 * (fx - 0.5) ** 2], axis=1)


def substep(x, v, C, F, vol, density, mu, lam, n_grid, dx, dt, gravity, padding=3, sticky=False,
            model="fixed_corotated", planes=()):
    """One MLS-MPM substep; returns new (x, v, C, F). planes: [(point, normal, 'sticky'|'slip'|'separate')]."""
    mass = vol * density
    grid_mv = np.zeros((n_grid, n_grid, n_grid, 3))
    grid_m = np.zeros((n_grid, n_grid, n_grid))
    xp = x / dx
    base = np.floor(xp - 0.5).astype(int)
    fx = xp - base
    w = bspline(fx)
    tau = kirchhoff(model, F, mu, lam)
    affine = -dt * vol[:, None, None] * 4 / dx**2 * tau + mass[:, None, None] * C
    offsets = list(itertools.product(range(3), repeat=3))
    for o in offsets:
        o = np.array(o)
        dpos = (o - fx) * dx
        weight = w[:, o[0], 0] * w[:, o[1], 1] * w[:, o[2], 2]
        idx = tuple((base + o).T)
        np.add.at(grid_mv, idx, weight[:, None] * (mass[:, None] * v + np.einsum("nij,nj->ni", affine, dpos)))
        np.add.at(grid_m, idx, weight * mass)
    has = grid_m > 0
    gv = np.zeros_like(grid_mv)
    gv[has] = grid_mv[has] / grid_m[has][:, None] + dt * np.asarray(gravity)
    node = np.stack(np.meshgrid(*[np.arange(n_grid)] * 3, indexing="ij"), -1)
    for point, normal, surface in planes:
        nrm = np.asarray(normal, float) / np.linalg.norm(normal)
        behind = ((node * dx - np.asarray(point)) @ nrm) < 0
        if surface == "sticky":
            gv[behind] = 0
        else:  # slip: no normal velocity at all; separate: may leave, may not enter
            vn = gv @ nrm
            fix = behind & ((vn < 0) | (surface == "slip"))
            gv[fix] -= vn[fix][:, None] * nrm
    for a in range(3):
        low = (node[..., a] < padding) & (gv[..., a] < 0)
        high = (node[..., a] >= n_grid - padding) & (gv[..., a] > 0)
        if sticky:
            gv[low | high] = 0
        else:
            gv[..., a][low | high] = 0
    new_v = np.zeros_like(v)
    new_C = np.zeros_like(C)
    for o in offsets:
        o = np.array(o)
        dpos = (o - fx) * dx
        weight = w[:, o[0], 0] * w[:, o[1], 1] * w[:, o[2], 2]
        g = gv[tuple((base + o).T)]
        new_v += weight[:, None] * g
        new_C += 4 / dx**2 * weight[:, None, None] * np.einsum("ni,nj->nij", g, dpos)
    x = x + dt * new_v
    F = (np.eye(3) + dt * new_C) @ F
    return x, new_v, new_C, F
