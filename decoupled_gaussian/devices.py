"""One torch device for the whole pipeline, and every place where data must visit the host.

Every computing command takes ``--device cpu|cuda[:N]`` (:func:`add_device_flag`), and that one device
travels through each stage: prepare's trainer (parameters, Adam state, exposures, images), the rasterizer,
segment's affinity features, restore's carving and texture fine-tuning, the MPM solver and the frame renders of
the video. Warp kernels launch on the device of the tensors they see (:mod:`.warp_interop`), on torch's stream.

A tensor leaves the device only where a CPU-only library needs it, or a file or the user does. These are those
places, by library; tests/test_devices.py checks that the hot modules move nothing else to the host:

- **Open3D** (CPU build): TSDF fusion, Poisson reconstruction and ray casting of restore's proxy and fields
  (``restore/proxy.py``, ``restore/poisson.py``, ``restore/decouple.py``: the geometry steps run on CPU copies
  of O and S; carving and texture fine-tuning return to the device), the support plane's RANSAC
  (``segment/select.py``), and the benchmark's mesh metrics (``bench/metrics.py``, ``bench/runner.py``).
- **OpenCV**: GrabCut of click masks, image reads and resizes (``segment/masks.py``, ``io/images.py``), the
  inpainting of restore's targets (``restore/inpaint.py``, ``restore/scene_texture.py``).
- **pycolmap**: SIFT triangulation and SfM (``prepare/triangulate.py``, ``prepare/sfm.py``).
- **SciPy** ``cKDTree`` and ``ndimage``: nearest neighbours of feature smoothing (``segment/features.py``),
  of the patch's texture and the interior's colours (``restore/scene_texture.py``, ``restore/object.py``), of
  the particle filling (``simulate/filling.py``); morphology of masks (``restore/object.py``).
- **imageio / PLY / JSON writers**: video frames (``simulate/video.py``), frame PLYs and the workspace's clouds
  (``io/ply.py``), contact sheets and reports (``demo.py``, ``bench/``). A simulation frame is copied to the host
  once (its Gaussians deformed there, ``simulate/stage.py``) and its render goes back to the device.
- **Camera constants**: a camera's 25 numbers are Warp launch constants, read on the host
  (``render/rasterize.py``; the camera centre of the SH colour kernel, ``render/helpers.py``); the renders hand
  host tensors, so nothing is read back.

And one read-back that is not a library's: the rasterizer sizes its (Gaussian, block) pair buffers from the
total count (``render/autograd.py``, as gsplat does). The MPM substep reads nothing back; its error code is
read once a frame (``simulate/solver.py``).
"""
from __future__ import annotations

import re
from typing import TYPE_CHECKING

from .errors import UserError

if TYPE_CHECKING:  # torch is imported where a device is made: building the parser (dgs --help) must not load it
    import torch

DEVICE_HELP = "torch device: cpu, cuda or cuda:N (default cpu)"
_PATTERN = re.compile(r"cpu|cuda(:\d+)?")


def add_device_flag(parser) -> None:
    """``--device`` with the same help on every computing command."""
    parser.add_argument("--device", default="cpu", metavar="DEVICE", help=DEVICE_HELP)


def parse_device(name: str | torch.device | None) -> torch.device:
    """``cpu``, ``cuda`` or ``cuda:N`` as a torch device; anything else, or CUDA where there is none (or not that
    index), is a one-line UserError instead of torch's traceback."""
    import torch

    if name is None:
        return torch.device("cpu")
    text = str(name).strip()
    if not _PATTERN.fullmatch(text):
        raise UserError(f"--device {text}: expected cpu, cuda or cuda:N")
    device = torch.device(text)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise UserError(f"--device {text}: no CUDA device is available here (torch {torch.__version__}, "
                            "CPU build or no driver); use --device cpu, or install a CUDA torch with TORCH_SPEC")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise UserError(f"--device {text}: this machine has {torch.cuda.device_count()} CUDA device(s), "
                            f"cuda:0 to cuda:{torch.cuda.device_count() - 1}")
    return device


def to_device(t: torch.Tensor, device: torch.device | str) -> torch.Tensor:
    """``t`` on ``device`` without waiting for the device: a host-to-CUDA copy from pageable memory is staged on
    the spot, so ``non_blocking`` only spares torch's stream synchronisation (a no-op on the CPU)."""
    return t.to(device, non_blocking=True)
