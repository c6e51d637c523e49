"""Issue 5 acceptance on the real fox capture (slow: 10–20 minutes on a 2-core CPU; run with ``-m slow``).

The fox has poses but no points, so the default init triangulates them; the
same run is ``benchmarks/bench_prepare.py --skip-duck --fox --fox-iterations 800
--fox-max-gaussians 50000 --fox-opacity-reset-every 0``, which records the time
and the Gaussian count: 25.6 dB held-out PSNR, 50.0k Gaussians, 9.3 min on the
shared 2-core CPU at load average 3–5 (triangulation of 5.3k points 28 s,
training 8.8 min; the same run with resets took 18.1 min at load 3–13).

Two settings are tuned for this short run through PrepareConfig: the
densification cap (under the default 200k the count was 74k by step 130 and
still rising, at ~1.5 s/step; capped at 50k, 800 steps fit in 20 minutes) and
no opacity reset (compressed to 800 steps the schedule resets every 200 steps,
and the held-out PSNR was 23.5 dB with resets, 25.8 dB without).
"""
import pytest

from decoupled_gaussian import log
from decoupled_gaussian.prepare.config import PrepareConfig
from decoupled_gaussian.prepare.densify import DensifyConfig
from decoupled_gaussian.prepare.stage import prepare

FOX_ITERATIONS = 800
FOX_MAX_GAUSSIANS = 50_000


@pytest.mark.slow
def test_fox_heldout_psnr_from_triangulated_init(fox_dir, tmp_path):
    log.set_quiet(True)
    config = PrepareConfig(iterations=FOX_ITERATIONS,
                           densify=DensifyConfig(max_gaussians=FOX_MAX_GAUSSIANS, reset_every=0))
    res = prepare(fox_dir, tmp_path / "ws", config, downscale=4)
    print("fox metrics:", res.metrics)  # shown with -s
    assert (tmp_path / "ws" / "gaussians" / "triangulated.ply").exists()
    assert res.metrics["init_gaussians"] >= 2000  # triangulated, not the 20k random points
    assert res.metrics["heldout_views"] == 7
    assert res.metrics["heldout_psnr"] >= 23.0
