"""One entry point for every dataset format: our ``dataset.json``, ``transforms.json`` or a COLMAP model.

It sits above the format readers (``dataset``, ``transforms``, ``colmap``), which
share the :class:`~decoupled_gaussian.io.dataset.Dataset` type and never import
this module, so choosing a format takes no import cycle.
"""
from __future__ import annotations

from pathlib import Path

from ..errors import UserError
from .colmap import find_colmap_model, read_colmap
from .dataset import DATASET_FILE, Dataset, read_own_dataset
from .transforms import read_transforms


def load_dataset(path: str | Path, downscale: int = 1, skip_missing: bool = False) -> Dataset:
    """Load any supported dataset: our ``dataset.json``, ``transforms.json``, or a COLMAP model.

    ``path`` may be the folder or the JSON file itself.
    """
    path = Path(path)
    if not path.exists():
        raise UserError(f"{path}: no such file or folder")
    if downscale < 1:
        raise UserError(f"--downscale must be a positive integer, got {downscale}")
    if path.is_file():
        if path.name == DATASET_FILE:
            return read_own_dataset(path.parent, downscale)
        if path.suffix == ".json":
            return read_transforms(path, downscale=downscale, skip_missing=skip_missing)
        raise UserError(f"{path}: not a dataset (expected a folder, dataset.json or transforms.json)")
    if (path / DATASET_FILE).exists():
        return read_own_dataset(path, downscale)
    if (path / "transforms.json").exists():
        return read_transforms(path / "transforms.json", downscale=downscale, skip_missing=skip_missing)
    model = find_colmap_model(path)
    if model is not None:
        return read_colmap(path, model, downscale=downscale, skip_missing=skip_missing)
    raise UserError(f"{path}: not a dataset (no dataset.json, transforms.json or COLMAP sparse model found)")
