"""2D inpainting behind one small protocol (paper §4.2.4): OpenCV Telea by default, LaMa optional.

LaMa needs weights a user brings (a big-lama TorchScript file, as the
simple-lama-inpainting package loads); none can be downloaded here, so a
missing file is an error naming ``--lama-checkpoint``.
"""
from __future__ import annotations

from pathlib import Path
from typing import Protocol

import cv2
import numpy as np
import torch

from ..errors import UserError


class Inpainter(Protocol):
    name: str

    def inpaint(self, image: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """``image [H, W, 3]`` float in [0, 1] with ``mask [H, W]`` bool filled in; same shape and range."""
        ...


def dilate_mask(mask: np.ndarray, size: int) -> np.ndarray:
    """``mask`` dilated by a ``size``×``size`` square (the paper's 21×21 against boundary artifacts)."""
    return cv2.dilate(mask.astype(np.uint8), np.ones((size, size), np.uint8)) > 0


class TeleaInpainter:
    """OpenCV's fast-marching inpainting (Telea 2004)."""

    name = "telea"

    def __init__(self, radius: int = 5):
        self.radius = radius

    def inpaint(self, image: np.ndarray, mask: np.ndarray) -> np.ndarray:
        img8 = (np.clip(image, 0, 1) * 255).round().astype(np.uint8)
        out = cv2.inpaint(img8, mask.astype(np.uint8), self.radius, cv2.INPAINT_TELEA)
        return out.astype(np.float32) / 255.0


class LamaInpainter:
    """LaMa (Suvorov et al. 2022) from a big-lama TorchScript checkpoint: model(image, mask) in [0, 1]."""

    name = "lama"

    def __init__(self, checkpoint: str | Path, device: str = "cpu"):
        path = Path(checkpoint)
        if not path.is_file():
            raise UserError(f"--lama-checkpoint {path}: file not found (a big-lama TorchScript .pt is needed; "
                            "no weights can be downloaded here)")
        try:
            self.model = torch.jit.load(str(path), map_location=device).eval()
        except (RuntimeError, ValueError) as e:
            raise UserError(f"--lama-checkpoint {path}: not a TorchScript LaMa model ({e})") from None
        self.device = device

    def inpaint(self, image: np.ndarray, mask: np.ndarray) -> np.ndarray:
        h, w = mask.shape
        ph, pw = (-h) % 8, (-w) % 8  # LaMa works on sides divisible by 8
        img = np.pad(image, ((0, ph), (0, pw), (0, 0)), mode="reflect")
        m = np.pad(mask.astype(np.float32), ((0, ph), (0, pw)))
        with torch.no_grad():
            x = torch.from_numpy(img).permute(2, 0, 1)[None].float().to(self.device)
            mt = torch.from_numpy(m)[None, None].to(self.device)
            out = self.model(x, (mt > 0).float())[0].permute(1, 2, 0).clamp(0, 1).cpu().numpy()
        out = out[:h, :w]
        return np.where(mask[..., None], out, image).astype(np.float32)


def make_inpainter(name: str, lama_checkpoint: str | None = None, radius: int = 5, device: str = "cpu") -> Inpainter:
    if name == "telea":
        return TeleaInpainter(radius)
    if name == "lama":
        if not lama_checkpoint:
            raise UserError("--inpainter lama needs --lama-checkpoint PATH")
        return LamaInpainter(lama_checkpoint, device)
    raise UserError(f"--inpainter must be 'telea' or 'lama', got '{name}'")
