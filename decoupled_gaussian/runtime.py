"""Process-wide runtime settings, applied once by the CLI, the tests and the benchmarks."""
from __future__ import annotations

import os


def configure_threads() -> int:
    """Use one torch intra-op thread on CPU unless ``DGS_TORCH_THREADS`` says otherwise.

    Our hot loops are Warp kernels (one thread on CPU) between many small torch
    ops on 1e4–1e5 elements, where torch's thread pool spends more on
    synchronisation than it gains: a prepare step on the 128 px duck scene
    took 0.28 s with one thread and 1.88 s with two on a busy 2-core machine.
    """
    import torch

    n = int(os.environ.get("DGS_TORCH_THREADS", "1"))
    if n > 0:
        torch.set_num_threads(n)
    return torch.get_num_threads()


def adam(param_groups: list[dict], **kwargs):
    """torch's Adam, fused where the device has the kernel (CPU, CUDA): the same update in one pass over the
    elements; torch's CPU default loops over the tensors op by op (G_O's 280k Gaussians × 49 channels, one CPU
    thread: 88 ms a step by default, 20 ms fused; benchmarks/bench_adam.py)."""
    import torch

    groups = [{**g, "params": list(g["params"])} for g in param_groups]  # a generator would be spent below
    devices = {p.device.type for g in groups for p in g["params"]}
    return torch.optim.Adam(groups, fused=devices <= {"cpu", "cuda"}, **kwargs)
