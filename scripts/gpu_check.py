"""The prepared GPU check of issue 23 (run through scripts/gpu_check.sh): every CUDA figure in one JSON.

Steps, in order, each under its own time limit and all within ``--budget`` seconds (8 minutes by default, on one
GPU; Warp compiles its CUDA kernels in the first step and caches them for the others):

1. ``tests``: the CUDA tests (tests/test_render_cuda.py: Warp-CUDA vs Warp-CPU, gsplat vs ours when gsplat is
   installed, MPM graphs vs CPU, trainer steps; tests/test_devices.py: each stage with device="cuda";
   tests/test_mpm_capture.py);
2. ``bench_render``: benchmarks/bench_render.py at 1M Gaussians, 1920×1080, C = 3, forward and backward;
3. ``bench_mpm``: benchmarks/bench_mpm.py at 1M particles, n_grid 256 (ms per substep, captured graphs);
4. ``demo``: ``dgs demo --device cuda --resolution 256`` (stage times and the vs-ground-truth metrics).

A step that fails is recorded (its exit code and the tail of its output) and the next one still runs; the exit
code is 1 when any step failed. ``--dry-run`` checks the same commands on the CPU in seconds: the test files are
collected, not run; the benchmarks run at tiny sizes; the demo's command line is parsed only. make test runs it
(tests/test_gpu_check.py).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shlex
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TESTS = ["tests/test_render_cuda.py", "tests/test_devices.py", "tests/test_mpm_capture.py"]
RENDER_CELL = "1000000,1920,1080,3"
MPM_SIZE, MPM_GRID = "1000000", "256"
DEMO_RESOLUTION = "256"


def steps(out: Path, dry: bool) -> list[dict]:
    """The commands, as the real run runs them or as the dry run checks them (CPU, tiny, or parse only)."""
    py = sys.executable
    device = "cpu" if dry else "cuda"
    tests = [py, "-m", "pytest", "-q", "-p", "no:cacheprovider", *TESTS, "-k", "cuda or capture",
             f"--junitxml={out / 'tests.xml'}"]
    tests += ["--collect-only"] if dry else ["-rs"]
    render = [py, "benchmarks/bench_render.py", "--device", device, "--cell", "200,48,27,3" if dry else RENDER_CELL,
              "--repeats", "1" if dry else "5", "--out", str(out / "bench_render.json")]
    mpm = [py, "benchmarks/bench_mpm.py", "--device", device, "--sizes", "500" if dry else MPM_SIZE,
           "--grids", "16" if dry else MPM_GRID, "--out", str(out / "bench_mpm.json")]
    demo = ["dgs", "--quiet", "demo", str(out / "demo"), "--device", "cuda", "--resolution", DEMO_RESOLUTION]
    return [
        {"name": "tests", "argv": tests, "limit_s": 150, "collect_only": dry},
        {"name": "bench_render", "argv": render, "limit_s": 90},
        {"name": "bench_mpm", "argv": mpm, "limit_s": 90},
        {"name": "demo", "argv": demo, "limit_s": 300, "parse_only": dry},
    ]


def _parse_only(argv: list[str]) -> tuple[int, str]:
    """``dgs`` arguments checked by its own parser, the device left unchecked (no GPU here)."""
    sys.path.insert(0, str(ROOT))
    from decoupled_gaussian.cli import build_parser

    try:
        args = build_parser().parse_args(argv[1:])
    except SystemExit as e:
        return int(e.code or 0), "argument parsing failed"
    return 0, f"parsed: {args.command} into {args.out}, device {args.device}, resolution {args.resolution}"


def run_step(step: dict, deadline: float) -> dict:
    limit = max(1.0, min(step["limit_s"], deadline - time.time()))
    record = {"command": shlex.join(step["argv"]), "limit_s": round(limit)}
    t0 = time.time()
    if step.get("parse_only"):
        rc, output = _parse_only(step["argv"])
    elif deadline - time.time() < 5:
        rc, output = 124, "skipped: the check's time budget was spent"
    else:
        argv = step["argv"]
        if argv[0] == "dgs":  # the venv's entry point, found beside this interpreter, else on PATH
            local = Path(sys.executable).with_name("dgs")
            argv = [str(local) if local.exists() else "dgs", *argv[1:]]
        try:
            done = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=limit)
            rc, output = done.returncode, done.stdout + done.stderr
        except subprocess.TimeoutExpired as e:
            rc = 124
            output = (e.stdout or b"").decode(errors="replace") + (e.stderr or b"").decode(errors="replace")
    if step.get("collect_only"):  # the dry run's tests: how many the real run would select, and none is no check
        per_file = re.findall(r"^\S+\.py: (\d+)$", output, re.M)  # pytest -qq's form, else its summary line
        found = re.search(r"(\d+)(?:/\d+)? tests? collected", output)
        record["collected"] = sum(map(int, per_file)) if per_file else int(found.group(1)) if found else 0
        if rc == 0 and not record["collected"]:
            rc = 1
    record.update(rc=rc, seconds=round(time.time() - t0, 1))
    if rc != 0:
        record["output_tail"] = output[-3000:]
    return record


def _junit(path: Path) -> dict | None:
    if not path.exists():
        return None
    suite = ET.parse(path).getroot()
    suite = suite.find("testsuite") if suite.tag == "testsuites" else suite
    counts = {k: int(suite.get(k, 0)) for k in ("tests", "failures", "errors", "skipped")}
    counts["failed"] = [f"{c.get('classname')}::{c.get('name')}" for c in suite.iter("testcase")
                        if c.find("failure") is not None or c.find("error") is not None]
    counts["skipped_tests"] = [f"{c.get('classname')}::{c.get('name')}: {c.find('skipped').get('message', '')}"
                               for c in suite.iter("testcase") if c.find("skipped") is not None]
    return counts


def _read(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.exists() else None


def figures(out: Path) -> dict:
    """Every figure the steps wrote, pulled into one place."""
    fig: dict = {"tests": _junit(out / "tests.xml")}
    render = _read(out / "bench_render.json")
    if render and render.get("rows"):
        r = render["rows"][0]
        fig["render"] = {k: r.get(k) for k in ("N", "width", "height", "C", "forward_ms", "forward_backward_ms",
                                               "mean_gaussians_per_pixel")}
    mpm = _read(out / "bench_mpm.json")
    if mpm and mpm.get("results"):
        m = mpm["results"][0]
        fig["mpm"] = {k: m.get(k) for k in ("n_particles", "n_grid", "ms_per_substep_median", "ms_min", "ms_max")}
    report = _read(out / "demo" / "report.json")
    if report:
        fig["demo"] = {"resolution": int(DEMO_RESOLUTION), "stage_s": report.get("stage_s"),
                       "wall_s": report.get("wall_s"), "vs_ground_truth": report.get("vs_ground_truth")}
    return fig


def environment(dry: bool) -> dict:
    env = {"python": platform.python_version(), "machine": platform.machine(), "dry_run": dry}
    try:
        import torch
        import warp

        env.update(torch=torch.__version__, warp=warp.__version__, cuda_available=torch.cuda.is_available())
        if torch.cuda.is_available():
            env.update(gpu=torch.cuda.get_device_name(0), torch_cuda=torch.version.cuda,
                       gpu_memory_gib=round(torch.cuda.get_device_properties(0).total_memory / 2**30, 1))
    except ImportError as e:
        env["import_error"] = str(e)
    try:
        import gsplat

        env["gsplat"] = gsplat.__version__
    except ImportError:
        env["gsplat"] = None
    return env


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "gpu_check", help="folder for the outputs and JSON")
    ap.add_argument("--dry-run", action="store_true", help="check the commands on the CPU in seconds")
    ap.add_argument("--budget", type=float, default=480.0, help="seconds for every step together (default 480)")
    args = ap.parse_args(argv)
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    env = environment(args.dry_run)
    if not args.dry_run and not env.get("cuda_available"):
        print(f"gpu_check: no CUDA device for torch {env.get('torch')} here; on a GPU machine install a CUDA torch "
              "(make setup TORCH_SPEC=\"torch==2.13.0 --index-url https://download.pytorch.org/whl/cu128\"), "
              "or run --dry-run", file=sys.stderr)
        return 2
    os.environ.setdefault("PYTHONPATH", str(ROOT))
    deadline = time.time() + args.budget
    t0 = time.time()
    results = {}
    for step in steps(out, args.dry_run):
        results[step["name"]] = run_step(step, deadline)
        print(f"gpu_check: {step['name']}: rc {results[step['name']]['rc']} in {results[step['name']]['seconds']} s",
              flush=True)
    report = {"check": "issue 23 GPU check", "environment": env, "steps": results, "figures": figures(out),
              "wall_s": round(time.time() - t0, 1), "passed": all(r["rc"] == 0 for r in results.values())}
    path = out / "gpu_check.json"
    path.write_text(json.dumps(report, indent=2))
    print(f"gpu_check: wrote {path}")
    return 0 if report["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
