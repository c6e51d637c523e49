"""A folder of per-view label maps or masks: which file belongs to which view, reading them, writing ours.

The segment stage trains on such a folder (``--masks``, the benchmark scenes'
``masks/``) and writes two (``segment/masks``, ``segment/click_masks``); the
decouple stage reads the same folders for M_O^proj and M_O^GT. Both go through
:class:`MaskFolder`, so a view finds its file by the same rule everywhere.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from ..cameras import Camera
from .atomic import atomic_path, write_json
from .images import load_mask
from .validate import read_json

MARKER = "masks.json"
"""Written beside the masks this package makes: they are in the undistorted camera frame already."""
SUFFIXES = (".png", ".PNG", ".tif", ".tiff", ".bmp", ".jpg", ".jpeg")
"""Image files a view's mask may be (the first one found, in this order, is read)."""


@dataclass(frozen=True)
class MaskFolder:
    """Label-map images in a folder, matched to a view by its image's file stem or its camera name."""

    root: Path

    def undistorted(self) -> bool:
        """Masks this package wrote are already in the undistorted camera frame (``masks.json`` says so; a damaged
        one is a UserError naming it)."""
        marker = self.root / MARKER
        return marker.exists() and bool(read_json(marker).get("undistorted", False))

    def find(self, cam: Camera) -> Path | None:
        """The view's mask file: ``<image stem><suffix>``, else ``<camera name><suffix>``; None when absent."""
        stems = ([Path(cam.image_path).stem] if cam.image_path is not None else []) + [cam.name]
        for stem in stems:
            for suffix in SUFFIXES:
                if (self.root / f"{stem}{suffix}").exists():
                    return self.root / f"{stem}{suffix}"
        return None

    def read(self, cameras: list[Camera]) -> list[np.ndarray | None]:
        """Each view's integer label map ``[H, W]`` at its resolution (undistorted as its image is, unless the
        folder is ours), or None for a view without a file."""
        undistorted = self.undistorted()
        out = []
        for cam in cameras:
            path = self.find(cam)
            out.append(None if path is None else
                       load_mask(replace(cam, mask_path=path, distortion=None if undistorted else cam.distortion)))
        return out


def write_masks(folder: Path, cameras: list[Camera], masks: list[np.ndarray]) -> None:
    """Binary masks as 0/255 PNGs named by camera, and the marker (what :class:`MaskFolder` reads back)."""
    folder.mkdir(parents=True, exist_ok=True)
    for cam, m in zip(cameras, masks):
        with atomic_path(folder / f"{cam.name}.png") as tmp:
            cv2.imwrite(str(tmp), m.astype(np.uint8) * 255)
    write_json(folder / MARKER, {"undistorted": True, "resolution": [[c.width, c.height] for c in cameras[:1]][0],
                                 "values": "0 background, 255 object"})
