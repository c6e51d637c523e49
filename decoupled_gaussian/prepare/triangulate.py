"""Initial points for posed captures without an SfM point cloud: triangulate SIFT matches with the known poses.

3DGS starts from COLMAP's sparse points (paper §4.1.1 builds on 3DGS/PGSR);
a capture exported with poses only (e.g. a transforms.json without
``ply_file_path``) has none, and random init trains slowly and poorly. With
the poses known, COLMAP's ``point_triangulator`` gives the same kind of points
without running SfM: extract SIFT, match, and triangulate with the cameras held
fixed. We drive it through pycolmap, on the images exactly as training sees
them (undistorted by our loader, at the dataset's downscale), with pinhole
intrinsics. COLMAP and we share the camera conventions: world-to-camera is
COLMAP's ``cam_from_world`` (OpenCV axes) and pixel centres sit at +0.5.
"""
from __future__ import annotations

import json
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from .. import log
from ..cameras import Camera
from ..errors import UserError
from ..io.atomic import write_json
from ..io.colmap import import_pycolmap
from ..io.dataset import Dataset
from ..io.images import load_image
from ..io.ply import read_points_ply, write_points_ply


@dataclass(frozen=True)
class FeatureMatching:
    """SIFT and matching settings of :func:`extract_and_match`, shared by the triangulated init and ``dgs sfm``."""

    max_features: int = 2048
    """SIFT features per image; small images need few (COLMAP's default 8192 is for full-size photos)."""
    exhaustive_max_views: int = 150
    """Match all pairs up to this many views; beyond, match each view with its 20 neighbours in capture order."""
    num_threads: int = 2
    """Threads for SIFT extraction, matching and the reconstruction after it."""


@dataclass(frozen=True)
class TriangulateConfig(FeatureMatching):
    """Feature, matching (:class:`FeatureMatching`) and filtering settings of the triangulated init."""

    max_reprojection_error: float = 2.0
    """Keep points whose mean reprojection error is at most this many pixels."""
    min_track_length: int = 3
    """Keep points seen in at least this many views."""


FEATURE = "--init triangulate"
"""What needs pycolmap here, as its missing-package error names it."""


def image_names(cameras: list[Camera]) -> list[str]:
    """File names of the images written for COLMAP: the view index keeps them unique and ordered."""
    return [f"{i:05d}.png" for i in range(len(cameras))]


def posed_reconstruction(cameras: list[Camera], names: list[str]):
    """A ``pycolmap.Reconstruction`` with one pinhole camera, rig, frame and image per view (ids 1..n), no points."""
    pycolmap = import_pycolmap(FEATURE)
    rec = pycolmap.Reconstruction()
    for i, (c, name) in enumerate(zip(cameras, names), start=1):
        cam = pycolmap.Camera(model="PINHOLE", width=int(c.width), height=int(c.height),
                              params=[c.fx, c.fy, c.cx, c.cy], camera_id=i)
        rec.add_camera(cam)
        rig = pycolmap.Rig(rig_id=i)
        rig.add_ref_sensor(cam.sensor_id)
        rec.add_rig(rig)
        image = pycolmap.Image(name=name, camera_id=i, image_id=i)
        image.frame_id = i
        frame = pycolmap.Frame(frame_id=i, rig_id=i)
        frame.add_data_id(image.data_id)
        frame.rig_from_world = pycolmap.Rigid3d(np.asarray(c.world_to_camera, np.float64)[:3, :4])
        rec.add_frame(frame)
        rec.add_image(image)
    return rec


def _write_images(cameras: list[Camera], names: list[str], folder: Path) -> None:
    """The undistorted, resized images our loader gives training, as 8-bit PNGs for COLMAP."""
    folder.mkdir(parents=True, exist_ok=True)
    for cam, name in zip(log.track(cameras, "triangulate: images"), names):
        rgb = (load_image(cam) * 255).round().astype(np.uint8)
        cv2.imwrite(str(folder / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def _write_database(rec, path: Path) -> None:
    """Put our cameras, rigs, frames and images in the database first, so feature extraction keeps their ids."""
    pycolmap = import_pycolmap(FEATURE)
    with pycolmap.Database.open(str(path)) as db:
        for cam in rec.cameras.values():
            db.write_camera(cam, use_camera_id=True)
        for rig in rec.rigs.values():
            db.write_rig(rig, use_rig_id=True)
        for frame in rec.frames.values():
            db.write_frame(frame, use_frame_id=True)
        for image in rec.images.values():
            db.write_image(image, use_image_id=True)


def extract_and_match(db_path: Path, images_dir: Path, names: list[str], settings: FeatureMatching, step: str,
                      reader=None, camera_mode=None) -> None:
    """SIFT on ``names`` under ``images_dir`` into the database, then matching: every pair up to
    ``settings.exhaustive_max_views`` views, beyond that each view with its 20 neighbours in the given order."""
    pycolmap = import_pycolmap(FEATURE)
    cpu = pycolmap.Device.cpu
    log.info(f"{step}: SIFT on {len(names)} views (≤ {settings.max_features} features each)")
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = settings.num_threads
    extraction.sift.max_num_features = settings.max_features
    optional = {k: v for k, v in (("reader_options", reader), ("camera_mode", camera_mode)) if v is not None}
    pycolmap.extract_features(db_path, images_dir, image_names=names, extraction_options=extraction, device=cpu,
                              **optional)
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = settings.num_threads
    if len(names) <= settings.exhaustive_max_views:
        log.info(f"{step}: matching all {len(names) * (len(names) - 1) // 2} view pairs")
        pycolmap.match_exhaustive(db_path, matching_options=matching, device=cpu)
    else:
        log.info(f"{step}: {len(names)} views > {settings.exhaustive_max_views}: matching each view with its "
                 "20 neighbours in capture order")
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = 20
        pycolmap.match_sequential(db_path, matching_options=matching, pairing_options=pairing, device=cpu)


def triangulate_dataset(dataset: Dataset, work_dir: Path, config: TriangulateConfig | None = None,
                        seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Points ``[M, 3]`` (world frame) and colours ``[M, 3]`` uint8 triangulated from the dataset's posed images.

    ``work_dir`` receives the images, the COLMAP database and the sparse model;
    ``seed`` seeds COLMAP's RANSAC.
    """
    config = config or TriangulateConfig()
    pycolmap = import_pycolmap(FEATURE)
    cameras = dataset.cameras
    if len(cameras) < 2:
        raise UserError(f"{dataset.root}: triangulation needs at least 2 posed views, got {len(cameras)}")
    work_dir = Path(work_dir)
    if work_dir.exists():
        shutil.rmtree(work_dir)
    images_dir, db_path, sparse_dir = work_dir / "images", work_dir / "database.db", work_dir / "sparse"
    sparse_dir.mkdir(parents=True)
    pycolmap.set_random_seed(seed)
    pycolmap.logging.minloglevel = 2  # COLMAP's per-image INFO lines; our bars show progress
    names = image_names(cameras)
    _write_images(cameras, names, images_dir)
    rec = posed_reconstruction(cameras, names)
    _write_database(rec, db_path)
    t0 = time.time()
    extract_and_match(db_path, images_dir, names, config, "triangulate")
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = config.num_threads
    options.random_seed = seed
    result = pycolmap.triangulate_points(rec, db_path, images_dir, sparse_dir, options=options)
    points = list(result.points3D.values())
    keep = [p for p in points
            if p.error <= config.max_reprojection_error and p.track.length() >= config.min_track_length]
    log.info(f"triangulate: {len(keep)} of {len(points)} points kept (error ≤ {config.max_reprojection_error} px, "
             f"≥ {config.min_track_length} views) in {time.time() - t0:.0f} s")
    xyz = np.array([p.xyz for p in keep], np.float32).reshape(-1, 3)
    rgb = np.array([p.color for p in keep], np.uint8).reshape(-1, 3)
    return xyz, rgb


def _signature(dataset: Dataset, config: TriangulateConfig, seed: int) -> dict:
    """What the cached points depend on: the views (names, sizes, poses, intrinsics) and the settings."""
    views = [[c.name, c.width, c.height, np.round(c.K, 6).tolist(), np.round(c.world_to_camera, 6).tolist()]
             for c in dataset.cameras]
    return {"dataset": str(Path(dataset.root).resolve()), "views": views, "config": asdict(config), "seed": seed}


def cached_triangulation(dataset: Dataset, ply_path: Path, work_dir: Path, config: TriangulateConfig | None = None,
                         seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """:func:`triangulate_dataset`, reusing ``ply_path`` when it was made from the same views and settings.

    The signature sits next to it (``.json``); the COLMAP scratch folder is removed after success.
    """
    config = config or TriangulateConfig()
    ply_path = Path(ply_path)
    sig_path = ply_path.with_suffix(".json")
    signature = _signature(dataset, config, seed)
    if ply_path.exists() and sig_path.exists() and json.loads(sig_path.read_text()).get("signature") == signature:
        points, colors = read_points_ply(ply_path)
        log.info(f"triangulate: reusing {len(points)} points from {ply_path}")
        return points, colors
    t0 = time.time()
    points, colors = triangulate_dataset(dataset, work_dir, config, seed)
    if len(points) < 4:
        raise UserError(f"{dataset.root}: triangulation found only {len(points)} points (too little texture or "
                        "overlap between views?); use --init random")
    write_points_ply(ply_path, points, colors)
    write_json(sig_path, {"points": len(points), "triangulate_s": time.time() - t0, "signature": signature})
    shutil.rmtree(work_dir, ignore_errors=True)
    return points, colors
