"""Handing torch tensors to Warp kernels: zero-copy array views and launches on torch's device and stream.

torch owns every buffer and Warp only sees views of it, so the callers keep working with tensors. On
CUDA, Warp's work goes to torch's current stream, so Warp kernels and the torch ops between them see
their shared buffers in program order without any synchronisation. On the CPU, where Warp runs a
kernel on the calling thread alone, :meth:`WarpLauncher.split` spreads one launch over the cores.
"""
from __future__ import annotations

import os
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor, wait
from contextlib import contextmanager
from typing import Callable, Iterator

import torch
import warp as wp

from . import log
from .runtime import kernel_threads

# Below this many indices a split costs more (a launch per piece and a thread hand-over, ~0.1 ms) than it saves.
SPLIT_MIN = 4096

_pool: tuple[ThreadPoolExecutor, int] | None = None  # with its number of threads


def _workers(n: int) -> ThreadPoolExecutor:
    """The process's pool of ``n`` or more threads that run split launches next to the caller's."""
    global _pool
    if _pool is None or _pool[1] < n:
        if _pool is not None:
            _pool[0].shutdown(wait=False)
        _pool = ThreadPoolExecutor(max_workers=n, thread_name_prefix="warp-split"), n
    return _pool[0]


def _forget_pool() -> None:
    global _pool
    _pool = None


os.register_at_fork(after_in_child=_forget_pool)  # a forked child has none of the pool's threads: it starts its own


CUDA_DRIVER_NOTE = "Warp CUDA warning: Could not find or load the NVIDIA CUDA driver"
"""What Warp's native library prints when it initialises on a machine without a CUDA driver, quiet or not."""

_initialised = False


def init_warp() -> None:
    """``wp.init()``; under ``--quiet`` without its start-up banner and module-load lines (a log level) nor its
    native no-CUDA-driver note.

    The note is an unconditional ``fprintf(stderr)`` in the native library's initialisation (neither a Warp
    setting nor an environment variable turns it off), so the first initialisation runs with file descriptor 2
    caught in a temporary file, and whatever else was written meanwhile (another thread's lines, a native error)
    is written out after it.
    """
    global _initialised
    if not log.is_quiet():
        wp.init()  # idempotent
        return
    wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)
    if _initialised:
        return
    sys.stderr.flush()
    try:
        saved = os.dup(2)
    except OSError:  # no stderr to catch
        wp.init()
        _initialised = True
        return
    with tempfile.TemporaryFile() as caught:
        os.dup2(caught.fileno(), 2)
        try:
            wp.init()
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
        caught.seek(0)
        text = caught.read().decode(errors="replace")
    _initialised = True
    rest = [line for line in text.splitlines(keepends=True) if not line.startswith(CUDA_DRIVER_NOTE)]
    if rest:
        sys.stderr.write("".join(rest))
        sys.stderr.flush()


def to_warp(t: torch.Tensor, dtype=None) -> wp.array:
    """A Warp array viewing the tensor's memory (no copy), with elements of ``dtype`` (e.g. ``wp.vec3``).

    ``requires_grad=False``: our kernels are differentiated by hand or not at all, so Warp must
    neither read nor allocate torch's ``.grad``.
    """
    return wp.from_torch(t, dtype=dtype, requires_grad=False)


class WarpLauncher:
    """``launch(kernel, dim, inputs)`` on the Warp twin of a torch device, on torch's current stream there;
    ``split`` for kernels written to run over part of their range."""

    def __init__(self, device: torch.device | str):
        init_warp()  # Warp needs it before device queries
        device = torch.device(device)
        # by name: Warp resolves an index-less "cuda" to the current CUDA device only when given a string
        self.device = wp.device_from_torch(str(device))
        self.stream = wp.stream_from_torch(device) if device.type == "cuda" else None
        # one launch fills a GPU; on the CPU, each thread runs its own launch (Warp releases the GIL inside it)
        self.threads = kernel_threads() if self.device.is_cpu else 1

    def __call__(self, kernel, dim: int, inputs: list) -> None:
        wp.launch(kernel, dim=dim, inputs=inputs, device=self.device, stream=self.stream)

    def parts(self, dim: int, max_parts: int | None = None) -> int:
        """How many parts :meth:`split` cuts ``dim`` indices into: one per thread, at most ``max_parts``, or one
        for a small range."""
        if dim < SPLIT_MIN:
            return 1
        return self.threads if max_parts is None else max(1, min(self.threads, max_parts))

    def split(self, kernel, dim: int, inputs: list | Callable[[int], list], pieces_per_thread: int = 1,
              max_parts: int | None = None) -> None:
        """``kernel(offset, *inputs)`` over indices ``[0, dim)``, in :meth:`parts` parts on as many threads at once.

        The kernel's first argument is ``offset``, and its index ``wp.tid() + offset``. The range is cut
        into ``parts × pieces_per_thread`` consecutive pieces; part ``p``'s thread runs pieces ``p``,
        ``p + parts``, … in that order (several pieces each even out uneven work, such as a
        rasterizer's rows). Which part handles an index thus depends on nothing but ``dim`` and the
        number of parts, so a kernel that accumulates gets bit-identical sums run to run when ``inputs`` is
        a function ``part → inputs`` that gives each part its own accumulators: Warp's ``atomic_add`` is
        a plain read-add-write on the CPU, not atomic between threads. A list is shared by every part.
        With one thread, on CUDA, and below :data:`SPLIT_MIN` indices, part 0 runs it all in one launch.
        """
        parts = self.parts(dim, max_parts)
        args = [inputs(part) if callable(inputs) else inputs for part in range(parts)]
        if parts == 1:
            self(kernel, dim, [0, *args[0]])
            return
        kernel.module.load(self.device, block_dim=1)  # as wp.launch loads it on the CPU; here, not in two threads
        n_pieces = parts * pieces_per_thread
        bounds = [dim * k // n_pieces for k in range(n_pieces + 1)]

        def run(part: int) -> None:
            for k in range(part, n_pieces, parts):
                if bounds[k + 1] > bounds[k]:
                    self(kernel, bounds[k + 1] - bounds[k], [bounds[k], *args[part]])

        others = [_workers(parts - 1).submit(run, part) for part in range(1, parts)]
        try:
            run(0)
        finally:
            wait(others)  # their buffers must outlive their launches, even when this part failed
        for f in others:
            f.result()

    @contextmanager
    def as_current(self) -> Iterator[None]:
        """This device and stream as Warp's current ones, for the Warp utilities that take neither
        (radix sorts, scans, ``zero_``)."""
        with wp.ScopedDevice(self.device):
            if self.stream is None:
                yield
            else:
                with wp.ScopedStream(self.stream):
                    yield
