"""Process-wide runtime settings, applied once by the CLI, the tests and the benchmarks."""
from __future__ import annotations

import ctypes
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from .errors import UserError

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)
_kernel_threads: int | None = None  # None: DGS_THREADS or every core, read when first asked


def keep_freed_memory() -> None:
    """Have glibc's malloc serve large blocks from its heap and keep freed memory, instead of mapping each block
    afresh and unmapping it when freed (its default above a few MB).

    Every training step allocates and frees the same per-Gaussian buffers (a gradient of the SH coefficients is
    36 MB at 200k Gaussians); mapped afresh, each one page-faults in again and the kernel zeroes its pages.
    Kept, a 200k prepare step was 8 % faster at the same peak memory (``docs/decisions.md``). Nothing on a
    system without glibc (the call is absent there)."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return
    mallopt(_M_MMAP_THRESHOLD, 1 << 30)
    mallopt(_M_TRIM_THRESHOLD, (1 << 31) - 1)


def configure_runtime() -> int:
    """One torch intra-op thread on CPU unless ``DGS_TORCH_THREADS`` says otherwise, and freed memory kept for
    reuse (:func:`keep_freed_memory`); returns torch's thread count.

    Our hot loops are Warp kernels between many small torch ops on 1e4–1e5
    elements, where torch's thread pool spends more on synchronisation than it
    gains: a prepare step on the 128 px duck scene took 0.28 s with one thread
    and 1.88 s with two on a busy 2-core machine. The Warp kernels get the cores
    instead, through :func:`kernel_threads`.
    """
    import torch

    keep_freed_memory()
    n = int(os.environ.get("DGS_TORCH_THREADS", "1"))
    if n > 0:
        torch.set_num_threads(n)
    return torch.get_num_threads()


def kernel_threads() -> int:
    """How many threads a CPU Warp launch is split over (``WarpLauncher.split``): ``DGS_THREADS``, by default
    every core this process may run on. Warp runs a CPU kernel on the calling thread only."""
    global _kernel_threads
    if _kernel_threads is None:
        value = os.environ.get("DGS_THREADS", "").strip()
        if not value:
            _kernel_threads = len(os.sched_getaffinity(0))
        elif value.isdigit() and int(value) >= 1:
            _kernel_threads = int(value)
        else:
            raise UserError(f"DGS_THREADS={value!r}: needs a whole number ≥ 1")
    return _kernel_threads


@contextmanager
def kernel_threads_set(n: int) -> Iterator[None]:
    """:func:`kernel_threads` is ``n`` inside the block: the tests and benchmarks compare thread counts in one
    process."""
    global _kernel_threads
    if n < 1:
        raise ValueError(f"kernel threads: {n}, needs ≥ 1")
    before = _kernel_threads
    _kernel_threads = n
    try:
        yield
    finally:
        _kernel_threads = before


def adam(param_groups: list[dict], **kwargs):
    """torch's Adam, fused where the device has the kernel (CPU, CUDA): the same update in one pass over the
    elements; torch's CPU default loops over the tensors op by op (G_O's 280k Gaussians × 49 channels, one CPU
    thread: 88 ms a step by default, 20 ms fused; benchmarks/bench_adam.py)."""
    import torch

    groups = [{**g, "params": list(g["params"])} for g in param_groups]  # a generator would be spent below
    devices = {p.device.type for g in groups for p in g["params"]}
    return torch.optim.Adam(groups, fused=devices <= {"cpu", "cuda"}, **kwargs)


def available_memory(device: str) -> tuple[int, str]:
    """Free bytes on ``device`` and where that figure comes from: the CUDA driver, or for the CPU the kernel's
    MemAvailable, lowered to the cgroup's limit when the process runs in a container with a smaller one."""
    if str(device).startswith("cuda"):
        import torch  # here: the CLI's start-up reads this module without the numerical libraries

        free, _ = torch.cuda.mem_get_info(torch.device(device))
        return int(free), f"free on {device}"
    meminfo = Path("/proc/meminfo")
    if not meminfo.exists():  # not Linux: the physical memory is the best bound there is
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"), "physical memory"
    fields = dict(line.split(":", 1) for line in meminfo.read_text().splitlines() if ":" in line)
    free, where = int(fields["MemAvailable"].split()[0]) * 1024, "MemAvailable in /proc/meminfo"
    limit, used = Path("/sys/fs/cgroup/memory.max"), Path("/sys/fs/cgroup/memory.current")
    if limit.exists() and used.exists() and limit.read_text().strip() != "max":
        left = int(limit.read_text()) - int(used.read_text())
        if left < free:
            free, where = left, "left under the cgroup's memory.max"
    return free, where
