#!/bin/sh
# The GPU check of issue 23, at most 8 minutes on one GPU: the CUDA tests, bench_render (1M Gaussians at
# 1080p), bench_mpm (1M particles, n_grid 256) and `dgs demo --device cuda --resolution 256`, with every figure
# in OUT/gpu_check.json (default out/gpu_check). --dry-run checks the same commands on the CPU in seconds.
#   scripts/gpu_check.sh [--dry-run] [--out DIR] [--budget SECONDS]
# PYTHON picks the interpreter (default: the project's .venv, else python3).
set -e
cd "$(dirname "$0")/.."
if [ -z "${PYTHON:-}" ]; then
    if [ -x .venv/bin/python ]; then PYTHON=.venv/bin/python; else PYTHON=python3; fi
fi
exec "$PYTHON" scripts/gpu_check.py "$@"
