"""benchmarks/bench_scaling.py: its power-law fit against exact power laws, and its quick run end to end."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCHMARKS))
bench_scaling = pytest.importorskip("bench_scaling")

CACHES = [{"level": 2, "type": "Unified", "size": "512K", "bytes": 512 * 1024},
          {"level": 3, "type": "Unified", "size": "32768K", "bytes": 32 * 1024 * 1024}]


def test_the_fit_recovers_an_exact_power_law_and_finds_where_the_exponent_changes():
    xs = [1e4, 3e4, 1e5, 3e5, 1e6]
    exact = bench_scaling.fit(xs, [2.5e-3 * x ** 0.8 for x in xs], CACHES, [int(40 * x) for x in xs])
    assert exact["b"] == pytest.approx(0.8, abs=1e-3) and exact["a"] == pytest.approx(2.5e-3, rel=1e-6)
    assert exact["r2"] == pytest.approx(1.0) and all(s["slope"] == pytest.approx(0.8) for s in exact["local_slopes"])
    # linear up to 1e5, then the exponent jumps to 2 (as when a working set leaves the cache)
    bent = [x if x <= 1e5 else 1e5 * (x / 1e5) ** 2 for x in xs]
    out = bench_scaling.fit(xs, bent, CACHES, [int(40 * x) for x in xs])
    assert out["bend"]["at"] == 1e5 and out["bend"]["working_set_bytes"] == 4_000_000
    assert (out["bend"]["slope_before"], out["bend"]["slope_after"]) == (pytest.approx(1.0), pytest.approx(2.0))
    assert out["fits_in"] == ["L2", "L3", "L3", "L3", "memory"] and out["bend"]["caches_crossed"] == []
    np.testing.assert_allclose([s["slope"] for s in out["local_slopes"]], [1, 1, 2, 2], atol=1e-3)


def test_the_quick_run_writes_every_series(tmp_path):
    out, plot = tmp_path / "scaling.json", tmp_path / "scaling.png"
    subprocess.run([sys.executable, str(BENCHMARKS / "bench_scaling.py"), "--quick", "--repeats", "1",
                    "--series", "raster_n,mpm_grid", "--out", str(out), "--plot", str(plot)],
                   check=True, capture_output=True, timeout=600)
    data = json.loads(out.read_text())
    assert [s["series"] for s in data["series"]] == ["raster_n", "mpm_grid"]
    assert all(len(s["ms"]) == len(s["sizes"]) == 3 and min(s["ms"]) > 0 for s in data["series"])
    assert plot.stat().st_size > 1000


def test_points_that_got_fewer_cores_than_their_threads_are_named():
    points = [{"x": 10, "ms": 10.0, "cpu_ms": 19.0, "parallel": True},   # both cores
              {"x": 20, "ms": 10.0, "cpu_ms": 10.2, "parallel": True},   # one core's worth: starved
              {"x": 30, "ms": 10.0, "cpu_ms": 10.0, "parallel": False}]  # never split: nothing to say
    assert bench_scaling.starved_points(points, threads=2) == [20]
    assert bench_scaling.starved_points(points, threads=1) == []
