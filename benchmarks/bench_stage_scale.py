"""Time and peak memory of segment, decouple and simulate on a scene of 200k–1M Gaussians (issue 18), as JSON.

A user importing a PLY trained elsewhere (``dgs import-ply``) brings scenes of
this size. The scenes here are made from a finished ``dgs run`` workspace: its
trained Gaussians resampled to each count (each copy jittered within its own
splat, scales shrunk by the cube root of the growth so the scene looks the
same), then the later stages run as the CLI runs them, each in its own process
under ``/usr/bin/time`` for its peak resident memory, with the source run's
click masks (``--masks``) and simulation config so only the size changes.

    .venv/bin/python benchmarks/bench_stage_scale.py out/run_bonsai [--sizes 200000,1000000]
        [--quality draft|default|high]
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import torch

from decoupled_gaussian.gaussians import GaussianCloud
from decoupled_gaussian.io.ply import read_ply, write_ply


def resampled(cloud: GaussianCloud, n: int, seed: int = 0) -> GaussianCloud:
    """``n`` Gaussians drawn from ``cloud``: jittered by half their own scale, scales shrunk by (n/N)^(1/3)."""
    g = torch.Generator().manual_seed(seed)
    idx = torch.randint(0, len(cloud), (n,), generator=g)
    shrink = max(n / len(cloud), 1.0) ** (1 / 3)
    sub = cloud.subset(idx)
    jitter = 0.5 * torch.randn((n, 3), generator=g) * sub.scales.min(-1, keepdim=True).values
    return GaussianCloud(sub.means + jitter, sub.quats, sub.log_scales - float(torch.log(torch.tensor(shrink))),
                         sub.opacity_logits, sub.sh)


def timed(cmd: list[str], log_path: Path) -> dict:
    """Run ``cmd`` under /usr/bin/time; wall seconds and peak RSS (MB), or the failure's last line."""
    with open(log_path, "w") as log:
        r = subprocess.run(["/usr/bin/time", "-f", "TIME %e %M", *cmd], stdout=log, stderr=subprocess.STDOUT)
    lines = log_path.read_text().splitlines()
    stats = next((line.split() for line in reversed(lines) if line.startswith("TIME ")), None)
    row = {"returncode": r.returncode}
    if stats:
        row.update(wall_s=float(stats[1]), peak_rss_mb=int(stats[2]) / 1024)
    if r.returncode:
        row["error"] = next((line for line in reversed(lines) if line.startswith("error")), lines[-1] if lines else "")
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path, help="a finished dgs run OUT folder (its workspace/ is the source)")
    ap.add_argument("--sizes", default="200000,1000000")
    ap.add_argument("--work", type=Path, default=Path("out/bench_stage_scale"))
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/bench_stage_scale.json"))
    ap.add_argument("--stages", default="segment,decouple,simulate")
    ap.add_argument("--quality", default="default", choices=("draft", "default", "high"),
                    help="the segment and decouple stages' preset (sized by the capture, as dgs run sizes them)")
    args = ap.parse_args()
    src = args.run / "workspace"
    dgs = [sys.executable, "-m", "decoupled_gaussian.cli", "--quiet"]
    cloud = read_ply(src / "gaussians" / "scene.ply")
    results = {"source": str(src), "quality": args.quality, "source_gaussians": len(cloud),
               "load_average_start": os.getloadavg(), "rows": []}
    for n in (int(v) for v in args.sizes.split(",")):
        ws = args.work / f"ws_{n}"
        shutil.rmtree(ws, ignore_errors=True)
        (ws / "gaussians").mkdir(parents=True)
        for name in ("workspace.json", "report.json"):
            shutil.copy(src / name, ws / name)
        write_ply(ws / "gaussians" / "scene.ply", resampled(cloud, n))
        masks = ["--quality", args.quality, "--masks", str(src / "segment" / "click_masks")]
        commands = {
            "segment": [*dgs, "segment", str(ws), *masks],
            "decouple": [*dgs, "decouple", str(ws), *masks],
            "simulate": [*dgs, "simulate", str(ws), "--config", str(src / "simulate" / "sim.json")],
        }
        for stage in args.stages.split(","):
            row = {"gaussians": n, "stage": stage, **timed(commands[stage], ws / f"{stage}.log")}
            print(json.dumps(row), flush=True)
            results["rows"].append(row)
            if row["returncode"]:
                break
    results["load_average_end"] = os.getloadavg()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
