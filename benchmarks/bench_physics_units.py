"""Physics in world units against independent truth (issue 20): three tables, written as JSON.

1. Free fall (no g key: 9.8 m/s²) of cubes of 0.1, 0.5 and 2 world units at 1 and 0.1 m per unit,
   against ½gt² (the fall lasts until half the cube's height: the grid's scale spans 20x);
2. pybullet_data's 0.1 m cube dropped from 0.2 m onto a plane: our stiff jelly (E = 1 MPa, scene
   Gaussians as the floor) against PyBullet's rigid body: first contact, rest height of the centre of
   mass, lowest particle (tunnelling);
3. a 0.1 m block on a plane inclined at θ with the plane's friction μ against g(sin θ − μ cos θ).

    .venv/bin/python benchmarks/bench_physics_units.py [--out benchmarks/results/bench_physics_units.json]
        [--grids 48 64]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import tempfile
import time
from pathlib import Path

from decoupled_gaussian.simulate import validation


def _without_metrics(r: dict) -> dict:
    return {k: v for k, v in r.items() if k != "metrics"}


def free_fall_table() -> list[dict]:
    rows = []
    for metres in (1.0, 0.1):
        for side in (0.1, 0.5, 2.0):
            with tempfile.TemporaryDirectory() as d:
                r = _without_metrics(validation.free_fall(side, metres, Path(d)))
            r["error"] = r["fall"] / r["half_g_t2"] - 1
            rows.append(r)
    return rows


def drop_table(grids: list[int]) -> list[dict]:
    rows = []
    for n in grids:
        # finer grids: a substep within the elastic bound of their cell, about two fill points per cell
        case = validation.Drop(n_grid=n, duration=1.2, substep_dt=2e-4 if n <= 48 else 1e-4,
                               fill_resolution=max(16, n // 3))
        t = time.time()
        with tempfile.TemporaryDirectory() as d:
            r = validation.elastic_drop(case, Path(d))
        mpm, bullet = _without_metrics(r["mpm"]), r["pybullet"]
        rows.append({"n_grid": n, "case": dataclasses.asdict(case), "analytic_contact_time": r["analytic_contact_time"],
                     "pybullet": bullet, "mpm": mpm, "seconds": time.time() - t,
                     "contact_error": mpm["contact_time"] / bullet["contact_time"] - 1,
                     "rest_error_of_side": (mpm["rest_height"] - bullet["rest_height"]) / case.side})
    return rows


def incline_table() -> list[dict]:
    rows = []
    for theta, mu in ((20.0, 0.5), (30.0, 0.5), (30.0, 0.3), (40.0, 0.3), (30.0, 0.0)):
        with tempfile.TemporaryDirectory() as d:
            rows.append(_without_metrics(validation.incline(validation.Incline(theta, mu), Path(d))))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/bench_physics_units.json"))
    ap.add_argument("--grids", type=int, nargs="+", default=[32, 48, 64], help="n_grid of the elastic drop")
    args = ap.parse_args()
    fall, drop, slope = free_fall_table(), drop_table(args.grids), incline_table()

    print("\nfree fall (no g key) vs 1/2 g t^2")
    print("| side (units) | m/unit | t (s) | fall (units) | 1/2 g t^2 | error |\n|---|---|---|---|---|---|")
    for r in fall:
        print(f"| {r['side']:g} | {r['metres_per_unit']:g} | {r['t']:.4f} | {r['fall']:.5g} | {r['half_g_t2']:.5g} "
              f"| {100 * r['error']:+.2f} % |")
    print("\nstiff elastic drop (0.1 m cube from 0.2 m) vs PyBullet rigid body; analytic contact "
          f"{drop[0]['analytic_contact_time']:.4f} s")
    print("| n_grid | cell (mm) | contact ours / PyBullet (s) | error | rest COM ours / PyBullet (m) "
          "| error (of side) | lowest particle (mm) | s |\n|---|---|---|---|---|---|---|---|")
    for r in drop:
        m, b = r["mpm"], r["pybullet"]
        print(f"| {r['n_grid']} | {1000 * m['cell_m']:.1f} | {m['contact_time']:.3f} / {b['contact_time']:.3f} "
              f"| {100 * r['contact_error']:+.1f} % | {m['rest_height']:.4f} / {b['rest_height']:.4f} "
              f"| {100 * r['rest_error_of_side']:+.1f} % | {1000 * m['lowest_particle']:+.1f} | {r['seconds']:.0f} |")
    print("\nblock on an incline with boundary friction mu vs g (sin - mu cos)")
    print("| theta | mu | tan theta | a ours (m/s^2) | a expected | moved (m) | frictionless (m) |\n"
          "|---|---|---|---|---|---|---|")
    for r in slope:
        print(f"| {r['theta_deg']:g} | {r['mu']:g} | {r['tan_theta']:.3f} | {r['acceleration']:.3f} "
              f"| {r['expected']:.3f} | {r['moved']:.4f} | {r['frictionless_moved']:.4f} |")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"platform": platform.platform(), "free_fall": fall, "elastic_drop": drop,
                                    "incline": slope}, indent=1, default=str))
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
