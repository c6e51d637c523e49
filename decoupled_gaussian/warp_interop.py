"""Handing torch tensors to Warp kernels: zero-copy array views and launches on torch's device and stream.

torch owns every buffer and Warp only sees views of it, so the callers keep working with tensors. On
CUDA, Warp's work goes to torch's current stream, so Warp kernels and the torch ops between them see
their shared buffers in program order without any synchronisation.
"""
from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator

import torch
import warp as wp


def to_warp(t: torch.Tensor, dtype=None) -> wp.array:
    """A Warp array viewing the tensor's memory (no copy), with elements of ``dtype`` (e.g. ``wp.vec3``).

    ``requires_grad=False``: our kernels are differentiated by hand or not at all, so Warp must
    neither read nor allocate torch's ``.grad``.
    """
    return wp.from_torch(t, dtype=dtype, requires_grad=False)


class WarpLauncher:
    """``launch(kernel, dim, inputs)`` on the Warp twin of a torch device, on torch's current stream there."""

    def __init__(self, device: torch.device | str):
        wp.init()  # idempotent; Warp needs it before device queries
        device = torch.device(device)
        # by name: Warp resolves an index-less "cuda" to the current CUDA device only when given a string
        self.device = wp.device_from_torch(str(device))
        self.stream = wp.stream_from_torch(device) if device.type == "cuda" else None

    def __call__(self, kernel, dim: int, inputs: list) -> None:
        wp.launch(kernel, dim=dim, inputs=inputs, device=self.device, stream=self.stream)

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
