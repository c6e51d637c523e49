"""A scene's view sets: images, depth maps and label masks beside their dataset.json, each written atomically."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import imageio.v3 as iio
import numpy as np

from ..cameras import Camera
from ..io.atomic import atomic_write
from ..io.dataset import write_dataset
from .render import SKY


def _write_png(path: Path, image: np.ndarray) -> None:
    with atomic_write(path) as f:
        f.write(iio.imwrite("<bytes>", image, extension=".png"))


def _write_npy(path: Path, array: np.ndarray) -> None:
    with atomic_write(path) as f:
        np.save(f, array)


def write_view_set(root: Path, cams: list[Camera], renders: list[tuple], labels: dict[int, int] | None,
                   background: tuple[int, int, int] | None, meta: dict, points=None, colors=None) -> None:
    """One dataset under ``root``: images/, depth/, masks/ (when ``labels`` maps body id -> label), dataset.json.

    ``renders`` are :func:`.render.render_view`'s, already on ``background`` where given (the sky otherwise):
    an anti-aliased edge pixel is part background, so the background goes in before the box filter, not here.
    """
    written = []
    for cam, (rgb, depth, seg) in zip(cams, renders):
        cam = replace(cam, image_path=root / "images" / f"{cam.name}.png",
                      mask_path=None if labels is None else root / "masks" / f"{cam.name}.png")
        _write_png(cam.image_path, rgb)
        _write_npy(root / "depth" / f"{cam.name}.npy", depth)
        if labels is not None:
            mask = np.zeros(seg.shape, np.uint8)
            for body, label in labels.items():
                mask[seg == body] = label
            _write_png(cam.mask_path, mask)
        written.append(cam)
    sky = [c / 255 for c in (background or SKY)]  # training uses it as the colour behind all Gaussians
    # rendered under fixed lighting: every view has the same exposure, nothing for training to compensate
    write_dataset(root, written, points, colors, {**meta, "depth": "depth/{name}.npy", "background": sky,
                                                  "fixed_exposure": True})
