"""``dgs sfm``: camera poses and SfM points for a folder of photos, through pycolmap, checked before use.

Global SfM (GLOMAP's rotation averaging then global positioning, in pycolmap
as ``global_mapping``) is the default mapper. Incremental mapping grows a model
view by view, and on an inward-facing 360° capture it can settle into a local
solution that registers a long run of views at one point, each turned a little
further (the shared bonsai model). Global SfM solves every rotation and
position at once from all the pairwise geometries, which a run of views cannot
drift away from. The result is checked with :func:`io.poses.check_pose_layout`,
the same check ``dgs prepare`` applies, so a bad model is reported here rather
than after hours of training.

The new dataset is a COLMAP folder: ``images/`` (and every ``images_N/`` of
the source, so ``--downscale`` keeps working) and ``sparse/0``. It is built
beside the destination and renamed into place, so a failed run leaves nothing.
"""
from __future__ import annotations

import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from .. import log
from ..errors import UserError
from ..io.colmap import import_pycolmap
from ..io.images import IMAGE_SUFFIXES
from ..io.load import load_dataset
from ..io.poses import check_pose_layout
from .triangulate import FeatureMatching, extract_and_match

MAPPERS = ("global", "incremental")


@dataclass(frozen=True)
class SfmConfig(FeatureMatching):
    """Settings of ``dgs sfm``: its features and matching (:class:`FeatureMatching`, photos in name order), the
    mapper and the camera model."""

    max_features: int = 8192
    """SIFT features per image: COLMAP's default, for full-size photos."""
    mapper: str = "global"
    """'global' (GLOMAP, default) or 'incremental' (COLMAP's mapper)."""
    camera_model: str = "SIMPLE_RADIAL"
    """COLMAP camera model shared by every photo (one camera: the photos come from one device)."""
    seed: int = 0


def source_images(source: Path) -> tuple[Path, list[str], list[Path]]:
    """The folder of full-size photos (``SOURCE/images`` or ``SOURCE`` itself), their file names in order, and the
    folder's ``images_N`` siblings."""
    source = Path(source)
    if not source.is_dir():
        raise UserError(f"{source}: not a folder of photos or a dataset folder with images/")
    folder = source / "images" if (source / "images").is_dir() else source
    photos = sorted(p.name for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if len(photos) < 3:
        raise UserError(f"{folder}: structure from motion needs at least 3 photos, found {len(photos)}")
    siblings = sorted(p for p in folder.parent.glob("images_*") if p.is_dir() and p.name[7:].isdigit()) \
        if folder.name == "images" else []
    return folder, photos, siblings


def run_sfm(source: str | Path, out: str | Path, config: SfmConfig | None = None) -> dict:
    """Poses and points for the photos under ``source``, written as a COLMAP dataset at ``out``; returns a summary."""
    config = config or SfmConfig()
    if config.mapper not in MAPPERS:
        raise UserError(f"--mapper must be one of {', '.join(MAPPERS)}, got '{config.mapper}'")
    out = Path(out)
    if out.exists():
        raise UserError(f"{out}: already exists; choose a new folder for the dataset")
    pycolmap = import_pycolmap("dgs sfm")
    images, names, siblings = source_images(Path(source))
    tmp = out.with_name(out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    work = tmp / "colmap"
    work.mkdir(parents=True)
    pycolmap.set_random_seed(config.seed)
    pycolmap.logging.minloglevel = 2
    t0 = time.time()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = config.camera_model
    extract_and_match(work / "database.db", images, names, config, "sfm", reader=reader,
                      camera_mode=pycolmap.CameraMode.SINGLE)
    log.info(f"sfm: {config.mapper} mapping of {len(names)} photos")
    options, mapping = ((pycolmap.GlobalPipelineOptions(), pycolmap.global_mapping) if config.mapper == "global"
                        else (pycolmap.IncrementalPipelineOptions(), pycolmap.incremental_mapping))
    options.num_threads = config.num_threads
    options.random_seed = config.seed
    models = mapping(work / "database.db", images, work, options=options)
    if not models:
        raise UserError(f"{images}: structure from motion registered no views (too little overlap or texture?)")
    best = max(models.values(), key=lambda m: m.num_reg_images())
    (tmp / "sparse" / "0").mkdir(parents=True)
    best.write(str(tmp / "sparse" / "0"))
    shutil.rmtree(work)
    for folder in [images, *siblings]:
        shutil.copytree(folder, tmp / folder.name)
    dataset = load_dataset(tmp, skip_missing=True)
    layout = check_pose_layout(dataset.cameras, dataset.points)
    if layout.degenerate:
        other = "incremental" if config.mapper == "global" else "global"
        raise UserError(f"{layout.summary(str(images))}: {config.mapper} SfM gave a degenerate model; "
                        f"try --mapper {other} (the partial result is in {tmp})")
    tmp.rename(out)
    summary = {"photos": len(names), "registered": best.num_reg_images(), "points": best.num_points3D(),
               "mean_reprojection_error_px": best.compute_mean_reprojection_error(), "mapper": config.mapper,
               "sfm_s": round(time.time() - t0, 1)}
    log.info(f"sfm: {summary['registered']} of {len(names)} photos registered, {summary['points']} points, "
             f"{summary['mean_reprojection_error_px']:.2f} px mean error in {summary['sfm_s']:.0f} s; wrote {out}")
    return summary
