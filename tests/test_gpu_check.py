"""scripts/gpu_check.sh --dry-run (issue 23): the GPU check's commands and flags, run on the CPU in seconds."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "scripts"))

import gpu_check  # noqa: E402


def _flags(argv: list[str]) -> list[str]:
    return [a.split("=")[0] for a in argv if a.startswith("--") and a not in ("--collect-only",)]


def test_the_dry_run_checks_the_commands_the_gpu_run_runs(tmp_path):
    real, dry = gpu_check.steps(tmp_path, False), gpu_check.steps(tmp_path, True)
    assert [s["name"] for s in real] == ["tests", "bench_render", "bench_mpm", "demo"]
    assert sum(s["limit_s"] for s in real) <= 8 * 60 + 150  # each capped; --budget holds the whole to 8 minutes
    for r, d in zip(real, dry):
        assert _flags(r["argv"]) == _flags(d["argv"]), r["name"]  # the dry run passes every flag the real one does
    render, mpm, demo = (" ".join(s["argv"]) for s in real[1:])
    assert "--device cuda" in render and "--cell 1000000,1920,1080,3" in render
    assert "--device cuda" in mpm and "--sizes 1000000" in mpm and "--grids 256" in mpm
    assert demo.endswith("demo " + str(tmp_path / "demo") + " --device cuda --resolution 256")

    done = subprocess.run(["sh", str(ROOT / "scripts" / "gpu_check.sh"), "--dry-run", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    report = json.loads((tmp_path / "gpu_check.json").read_text())
    assert report["passed"] and report["environment"]["dry_run"]
    assert all(step["rc"] == 0 for step in report["steps"].values())
    assert report["steps"]["tests"]["collected"] >= 10  # the CUDA tests the GPU run selects exist
    assert report["figures"]["render"]["forward_backward_ms"] > 0
    assert report["figures"]["mpm"]["ms_per_substep_median"] > 0 and report["figures"]["mpm"]["n_grid"] == 16


def test_without_cuda_the_real_run_says_so_in_one_line(tmp_path, capsys):
    import pytest
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA: the real run would start")
    assert gpu_check.main(["--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "no CUDA device" in err and len(err.splitlines()) == 1
