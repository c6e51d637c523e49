"""Adam step time: torch's default on CPU (a loop over the tensors), foreach, and the fused one runtime.adam picks.

The parameters are shaped like the carving's G_O (opacity logit, SH DC, 15 higher SH bands × RGB per
Gaussian) at the counts of the duck/table acceptance (280k) and the demo (32k), with random gradients.
Each cell is the median of 20 steps after 3 warm-ups, in the same process, so the ratio is what to read
on a shared machine. Writes JSON (default benchmarks/results/bench_adam.json).

    python benchmarks/bench_adam.py [--out PATH] [--threads N]
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import torch

from decoupled_gaussian.runtime import adam


def step_seconds(n: int, kind: str, steps: int = 20) -> float:
    g = torch.Generator().manual_seed(0)
    params = [torch.nn.Parameter(torch.randn(shape, generator=g)) for shape in ((n,), (n, 1, 3), (n, 15, 3))]
    groups = [{"params": [p], "lr": 1e-3} for p in params]
    opt = (adam(groups, eps=1e-15) if kind == "fused" else
           torch.optim.Adam(groups, eps=1e-15, foreach=True if kind == "foreach" else None))
    for p in params:
        p.grad = torch.randn(p.shape, generator=g)
    times = []
    for i in range(steps + 3):
        t = time.perf_counter()
        opt.step()
        if i >= 3:
            times.append(time.perf_counter() - t)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/bench_adam.json"))
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (the CLI's default is 1)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rows = []
    for n in (32_000, 280_000):
        s = {kind: step_seconds(n, kind) for kind in ("default", "foreach", "fused")}
        rows.append({"gaussians": n, **{f"{k}_s": v for k, v in s.items()}, "speedup": s["default"] / s["fused"]})
        print(f"{n:>8} Gaussians: " + ", ".join(f"{k} {v * 1e3:.1f} ms" for k, v in s.items())
              + f"; fused is {s['default'] / s['fused']:.1f}x the default")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"benchmark": "Adam step: default, foreach, fused", "machine": platform.platform(),
                                    "torch": torch.__version__, "threads": args.threads, "rows": rows},
                                   indent=2) + "\n")


if __name__ == "__main__":
    main()
