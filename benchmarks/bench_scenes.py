"""Benchmark scene generation time (issue 4), written as JSON.

Target from the issue: a scene at 64x64 is made in under 30 s. Cases: the duck on
each support at 64x64 with 8 training and 4 novel views (the test size), and the
default CLI scene (48 views, 16 novel, 128x128). Median of ``--repeats`` runs.

    .venv/bin/python benchmarks/bench_scenes.py [--out benchmarks/results/bench_scenes.json] [--repeats 3]
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import tempfile
import time
from pathlib import Path

from decoupled_gaussian.synthetic.config import SceneConfig
from decoupled_gaussian.synthetic.scene import make_scene

CASES = [
    ("duck-plane-64", SceneConfig(objects=("duck",), support="plane", resolution=64, views=8, novel_views=4)),
    ("duck-table-64", SceneConfig(objects=("duck",), support="table", resolution=64, views=8, novel_views=4)),
    ("duck-tray-64", SceneConfig(objects=("duck",), support="tray", resolution=64, views=8, novel_views=4)),
    ("duck-table-128-default", SceneConfig()),
]
TARGET_64_S = 30.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/bench_scenes.json"))
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    results = []
    for name, config in CASES:
        times = []
        for _ in range(args.repeats):
            with tempfile.TemporaryDirectory() as tmp:
                t0 = time.perf_counter()
                make_scene(Path(tmp) / "scene", config)
                times.append(time.perf_counter() - t0)
        row = {"case": name, "median_s": statistics.median(times), "times_s": times}
        if config.resolution == 64:
            row["target_s"], row["meets_target"] = TARGET_64_S, row["median_s"] < TARGET_64_S
        results.append(row)
        print(f"{name}: {row['median_s']:.2f} s")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"machine": platform.processor() or platform.machine(),
                                    "results": results}, indent=2) + "\n")


if __name__ == "__main__":
    main()
