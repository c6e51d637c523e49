"""COLMAP sparse models (binary or text) through pycolmap, with points3D for initialisation.

pycolmap trusts its input: a truncated binary file can hang it, exhaust memory, or read as a model with
views missing; an ``images.txt`` without its POINTS2D lines reads as half the views; a zero quaternion
reads as the identity rotation. So the files are walked record by record here first, and every problem
is a :class:`UserError` naming the damaged file (and the record or line) before pycolmap sees them.
"""
from __future__ import annotations

import math
import os
import struct
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np

from ..cameras import Camera, rigid_pose_problem
from ..errors import UserError
from .dataset import Dataset, check_images_found, fit_cameras_to_images, image_side


class _Model(NamedTuple):
    """A COLMAP camera model we can represent."""

    model_id: int
    """Its number in ``cameras.bin``."""
    param_count: int
    intrinsics: Callable[[list[float]], tuple]
    """(fx, fy, cx, cy, k1, k2, p1, p2) from its parameters."""


_MODELS = {
    "SIMPLE_PINHOLE": _Model(0, 3, lambda p: (p[0], p[0], p[1], p[2], 0, 0, 0, 0)),
    "PINHOLE": _Model(1, 4, lambda p: (p[0], p[1], p[2], p[3], 0, 0, 0, 0)),
    "SIMPLE_RADIAL": _Model(2, 4, lambda p: (p[0], p[0], p[1], p[2], p[3], 0, 0, 0)),
    "RADIAL": _Model(3, 5, lambda p: (p[0], p[0], p[1], p[2], p[3], p[4], 0, 0)),
    "OPENCV": _Model(4, 8, lambda p: tuple(p[:8])),
}
_MODEL_NAMES = {m.model_id: name for name, m in _MODELS.items()}


def _unsupported(source: Path, camera_id, model: str) -> UserError:
    return UserError(f"{source}: camera {camera_id} uses model {model}; supported: {', '.join(_MODELS)}")


def find_colmap_model(root: Path) -> Path | None:
    """The folder holding cameras/images/points3D (.bin or .txt) under ``root``, if any."""
    for cand in (root / "sparse" / "0", root / "sparse", root):
        if (cand / "cameras.bin").exists() or (cand / "cameras.txt").exists():
            return cand
    return None


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as e:
        raise UserError(f"{path}: cannot read ({e.strerror})") from None


class _Records:
    """A cursor over one binary model file that names the file and the record when its bytes run out."""

    def __init__(self, path: Path):
        self.path, self.raw, self.at = path, _read_bytes(path), 0

    def damaged(self, problem: str) -> UserError:
        return UserError(f"{self.path}: damaged or truncated COLMAP file: {problem}")

    def take(self, fmt: str, what: str) -> tuple:
        size = struct.calcsize("<" + fmt)
        if self.at + size > len(self.raw):
            raise self.damaged(f"it ends inside {what} (byte {len(self.raw)})")
        values = struct.unpack_from("<" + fmt, self.raw, self.at)
        self.at += size
        return values

    def skip(self, count: int, item_size: int, what: str) -> None:
        if count * item_size > len(self.raw) - self.at:
            raise self.damaged(f"it ends inside {what} ({count} entries of {item_size} bytes, "
                               f"{len(self.raw) - self.at} bytes left)")
        self.at += count * item_size

    def count(self, what: str, min_record: int) -> int:
        """The leading record count, checked against the bytes the file has for records of that many."""
        (n,) = self.take("Q", f"the {what} count")
        if n * min_record > len(self.raw) - self.at:
            raise self.damaged(f"it says {n} {what}, which take at least {n * min_record} bytes, "
                               f"{len(self.raw) - self.at} bytes are left")
        return n

    def name(self, what: str) -> None:
        end = self.raw.find(b"\0", self.at)
        if end < 0:
            raise self.damaged(f"it ends inside {what}")
        try:
            self.raw[self.at:end].decode()
        except UnicodeDecodeError:
            raise self.damaged(f"{what} is not UTF-8 text") from None
        self.at = end + 1

    def finish(self) -> None:
        if self.at != len(self.raw):
            raise self.damaged(f"{len(self.raw) - self.at} bytes follow its last record")


def _new_id(f: _Records, ids, kind: str, value: int) -> int:
    if value in ids:
        raise f.damaged(f"{kind} {value} appears twice")
    return value


def _walk_cameras(f: _Records) -> set[int]:
    """The camera ids."""
    ids: set[int] = set()
    for i in range(f.count("cameras", 24)):
        camera_id, model_id, _, _ = f.take("IiQQ", f"camera record {i}")
        if model_id not in _MODEL_NAMES:
            raise _unsupported(f.path, camera_id, f"id {model_id}")
        ids.add(_new_id(f, ids, "camera", camera_id))
        f.skip(_MODELS[_MODEL_NAMES[model_id]].param_count, 8, f"camera {camera_id}'s parameters")
    return ids


def _walk_rigs(f: _Records) -> dict[int, set[tuple[int, int]]]:
    """Each rig's sensors, (type, id)."""
    rigs: dict[int, set[tuple[int, int]]] = {}
    for i in range(f.count("rigs", 8)):
        rig_id, count = f.take("II", f"rig record {i}")
        sensors = rigs[_new_id(f, rigs, "rig", rig_id)] = set()
        if count > 0:
            sensors.add(f.take("iI", f"rig {rig_id}'s reference sensor"))
        for _ in range(count - 1):
            kind, sensor_id, has_pose = f.take("iIB", f"rig {rig_id}'s sensors")
            sensors.add((kind, sensor_id))
            if has_pose:
                f.skip(7, 8, f"rig {rig_id}'s sensor pose")
    return rigs


def _walk_frames(f: _Records) -> dict[int, tuple[int, list[tuple[int, int, int]]]]:
    """Each frame's rig and data ids, (sensor type, sensor id, data id)."""
    frames: dict[int, tuple[int, list[tuple[int, int, int]]]] = {}
    for i in range(f.count("frames", 68)):
        values = f.take("II7dI", f"frame record {i}")
        data = [f.take("iIQ", f"frame {values[0]}'s data ids") for _ in range(values[-1])]
        frames[_new_id(f, frames, "frame", values[0])] = (values[1], data)
    return frames


_NO_POINT = -1
"""COLMAP's id of a 2D point without a 3D point (the largest uint64 in binary files, read signed)."""


def _walk_images(f: _Records) -> dict[int, tuple[int, np.ndarray]]:
    """Each image's camera and the 3D point id of each of its 2D points (:data:`_NO_POINT` for none)."""
    images: dict[int, tuple[int, np.ndarray]] = {}
    for i in range(f.count("images", 73)):
        values = f.take("I7dI", f"image record {i}")
        image_id = _new_id(f, images, "image", values[0])
        f.name(f"image {image_id}'s name")
        (count,) = f.take("Q", f"image {image_id}'s point count")
        start = f.at
        f.skip(count, 24, f"image {image_id}'s 2D points")
        points = np.frombuffer(f.raw, dtype="<i8", count=3 * count, offset=start).reshape(count, 3)[:, 2]
        images[image_id] = (values[-1], points)
    return images


def _walk_points3d(f: _Records) -> tuple[np.ndarray, np.ndarray]:
    """The point ids and every track element ``[M, 2]`` (image id, index of its 2D point).

    Walked without ``take``/``skip``: models hold up to millions of points.
    """
    n = f.count("points", 51)
    raw, at, ids, tracks = f.raw, f.at, [], []
    for i in range(n):
        if at + 51 > len(raw):  # id, xyz, rgb, error, then the track length
            f.at = at
            raise f.damaged(f"it ends inside point record {i}")
        point_id, length = struct.unpack_from("<q", raw, at)[0], struct.unpack_from("<Q", raw, at + 43)[0]
        if length > (len(raw) - at - 51) // 8:
            f.at = at
            raise f.damaged(f"it ends inside point {point_id}'s track of {length} elements")
        ids.append(point_id)
        tracks.append(raw[at + 51:at + 51 + 8 * length])
        at += 51 + 8 * length
    f.at = at
    if len(set(ids)) != len(ids):
        raise f.damaged("a point id appears twice")
    return np.array(ids, dtype=np.int64), np.frombuffer(b"".join(tracks), dtype="<u4").reshape(-1, 2).astype(np.int64)


_BINARY_FILES = {"cameras.bin": _walk_cameras, "rigs.bin": _walk_rigs, "frames.bin": _walk_frames,
                 "images.bin": _walk_images, "points3D.bin": _walk_points3d}
_REQUIRED = ("cameras.bin", "images.bin", "points3D.bin")
_CAMERA_SENSOR = 0
"""COLMAP's sensor type of a camera (rigs may also hold IMUs)."""


def _check_binary_model(model: Path) -> None:
    """Walk every binary file's records (the layout COLMAP's writer follows) to their exact end."""
    found = {}
    for name, walk in _BINARY_FILES.items():
        path = model / name
        if not path.exists():
            if name in _REQUIRED:
                raise UserError(f"{path}: missing (a binary COLMAP model has {', '.join(_REQUIRED)})")
            continue
        records = _Records(path)
        found[name] = walk(records)
        records.finish()
    points, tracks = found["points3D.bin"]
    _check_references(model, ".bin", found["cameras.bin"], found["images.bin"], points, tracks,
                      found.get("rigs.bin"), found.get("frames.bin"))


def _check_references(model: Path, suffix: str, cameras: set[int], images: dict[int, tuple[int, np.ndarray]],
                      points: np.ndarray, tracks: np.ndarray, rigs: dict | None = None, frames: dict | None = None):
    """Check that the ids the files name in each other exist: pycolmap checks these with C++ assertions whose
    text names neither the file nor the record, or not at all. Arguments as the walkers return them."""

    def bad(name: str, problem: str) -> UserError:
        return UserError(f"{model / (name + suffix)}: damaged COLMAP file: {problem}")

    for rig_id, sensors in (rigs or {}).items():
        for kind, sensor_id in sensors:
            if kind == _CAMERA_SENSOR and sensor_id not in cameras:
                raise bad("rigs", f"rig {rig_id} names camera {sensor_id}, which cameras{suffix} does not hold")
    framed = set()
    for frame_id, (rig_id, data) in (frames or {}).items():
        if rig_id not in (rigs or {}):
            raise bad("frames", f"frame {frame_id} names rig {rig_id}, which rigs{suffix} does not hold")
        for kind, sensor_id, data_id in data:
            if (kind, sensor_id) not in rigs[rig_id]:
                raise bad("frames", f"frame {frame_id} names sensor {sensor_id}, which rig {rig_id} lacks")
            if kind == _CAMERA_SENSOR:
                framed.add(data_id)
    for image_id, (camera_id, point_ids) in images.items():
        if camera_id not in cameras:
            raise bad("images", f"image {image_id} names camera {camera_id}, which cameras{suffix} does not hold")
        if frames is not None and image_id not in framed:
            raise bad("images", f"image {image_id} is in no frame of frames{suffix}")
        if not np.isin(point_ids[point_ids != _NO_POINT], points).all():
            raise bad("images", f"image {image_id} names 3D points that points3D{suffix} does not hold")
    image_ids = np.array(sorted(images), dtype=np.int64)
    sizes = np.array([len(images[i][1]) for i in image_ids] + [0], dtype=np.int64)  # the last: no such image
    at = np.searchsorted(image_ids, tracks[:, 0])
    at[~np.isin(tracks[:, 0], image_ids)] = len(image_ids)
    outside = np.flatnonzero(tracks[:, 1] >= sizes[at])
    if len(outside):
        image_id, index = tracks[outside[0]]
        raise bad("points3D", f"a track names 2D point {index} of image {image_id}, which images{suffix} "
                              f"does not hold")


def _text_lines(path: Path) -> list[str]:
    try:
        return path.read_text().splitlines()
    except UnicodeDecodeError:
        raise UserError(f"{path}: not a COLMAP text file (it is not UTF-8 text)") from None
    except OSError as e:
        raise UserError(f"{path}: cannot read ({e.strerror})") from None


def _parses(token: str, kind: str) -> bool:
    """Whether ``token`` reads as ``kind``: ``i`` an integer, ``f`` a finite number, ``s`` anything."""
    try:
        if kind == "i":
            int(token)
        elif kind == "f":
            return math.isfinite(float(token))
        return True
    except ValueError:
        return False


def _check_numbers(path: Path, line: int, tokens: list[str], kinds: str, what: str) -> None:
    """Each token parses as its kind (see :func:`_parses`), as COLMAP's stream reader requires."""
    for token, kind in zip(tokens, kinds):
        if not _parses(token, kind):
            expected = "an integer" if kind == "i" else "a finite number"
            raise UserError(f"{path}: line {line}: {what}: {token!r} is not {expected}")


def _data_lines(path: Path):
    """(line number, tokens) of each line that is neither blank nor a comment."""
    for no, text in enumerate(_text_lines(path), 1):
        tokens = text.split()
        if tokens and not tokens[0].startswith("#"):
            yield no, tokens


def _check_text_model(model: Path) -> None:
    """Check the text files line by line, in the layout COLMAP's reader assumes without checking."""
    path, cameras = model / "cameras.txt", set()
    for no, tokens in _data_lines(path):
        if len(tokens) < 4:
            raise UserError(f"{path}: line {no}: a camera needs CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]")
        if tokens[1] not in _MODELS:
            raise _unsupported(path, tokens[0], tokens[1])
        count = _MODELS[tokens[1]].param_count
        if len(tokens) != 4 + count:
            raise UserError(f"{path}: line {no}: model {tokens[1]} takes {count} parameters, "
                            f"the line has {len(tokens) - 4}")
        _check_numbers(path, no, tokens, "isii" + "f" * count, "camera")
        cameras.add(_new_text_id(path, no, cameras, "camera", tokens[0]))
    images = _check_images_text(model / "images.txt")
    path, points, tracks = model / "points3D.txt", set(), []
    for no, tokens in _data_lines(path):
        if len(tokens) < 8 or len(tokens) % 2:
            raise UserError(f"{path}: line {no}: a point needs POINT3D_ID X Y Z R G B ERROR and then "
                            f"(IMAGE_ID, POINT2D_IDX) pairs, the line has {len(tokens)} values")
        _check_numbers(path, no, tokens, "ifffiiif" + "i" * (len(tokens) - 8), "point")
        points.add(_new_text_id(path, no, points, "point", tokens[0]))
        tracks += [int(t) for t in tokens[8:]]
    _check_references(model, ".txt", cameras, images, np.array(sorted(points), dtype=np.int64),
                      np.array(tracks, dtype=np.int64).reshape(-1, 2))


def _new_text_id(path: Path, line: int, ids: set, kind: str, token: str) -> int:
    value = int(token)
    if value in ids:
        raise UserError(f"{path}: line {line}: {kind} {value} appears twice")
    return value


def _check_images_text(path: Path) -> dict[int, tuple[int, np.ndarray]]:
    """``images.txt`` takes two lines per image: the pose, then its 2D points (an empty line when none).

    COLMAP's reader takes the line after a pose line as its points whatever it holds, so a file written
    without the POINTS2D lines reads as every other image, and one truncated after a pose line loses it.
    Returns what :func:`_walk_images` does.
    """
    lines, images = _text_lines(path), {}
    no = 0
    while no < len(lines):
        tokens = lines[no].split()
        no += 1
        if not tokens or tokens[0].startswith("#"):
            continue
        if len(tokens) < 10:
            raise UserError(f"{path}: line {no}: an image needs IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, "
                            f"the line has {len(tokens)} values")
        _check_numbers(path, no, tokens, "ifffffffi", "image")
        image_id = _new_text_id(path, no, images, "image", tokens[0])
        if no == len(lines):
            raise UserError(f"{path}: line {no}: image {image_id} has no POINTS2D line after it (the file "
                            f"ends; each image takes two lines, the second may be empty)")
        points = lines[no].split()
        no += 1
        if len(points) % 3 or not all(_parses(t, "ffi"[j % 3]) for j, t in enumerate(points)):
            raise UserError(f"{path}: line {no}: the POINTS2D line of image {image_id} is not (X, Y, POINT3D_ID) "
                            f"triples; each image takes two lines, its pose and then its 2D points (an empty "
                            f"line when it has none), and this file looks written without them")
        images[image_id] = (int(tokens[8]), np.array([int(t) for t in points[2::3]], dtype=np.int64))
    return images


def _read_reconstruction(model: Path):
    import pycolmap

    if (model / "cameras.bin").exists():
        _check_binary_model(model)
    else:
        _check_text_model(model)
    try:
        return pycolmap.Reconstruction(str(model))
    except Exception as e:  # what the checks leave to pycolmap: rigs.txt and frames.txt, and a few invariants
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise UserError(f"{model}: not a readable COLMAP model ({first})") from None


def _camera_intrinsics(model: Path, camera_id: int, cam) -> tuple[float, ...]:
    """(fx, fy, cx, cy, k1, k2, p1, p2) of a pycolmap camera, refused unless a pinhole can use them."""
    model_name = cam.model.name if hasattr(cam.model, "name") else str(cam.model)
    if model_name not in _MODELS:
        raise _unsupported(model, camera_id, model_name)
    where = f"{model}: camera {camera_id}"
    image_side(f"{where} width", int(cam.width))
    image_side(f"{where} height", int(cam.height))
    values = tuple(float(v) for v in _MODELS[model_name].intrinsics(list(cam.params)))
    if not all(math.isfinite(v) for v in values):
        raise UserError(f"{where}: parameters {list(cam.params)} are not all finite")
    if not (values[0] > 0 and values[1] > 0):
        raise UserError(f"{where}: focal lengths fx = {values[0]:g}, fy = {values[1]:g} must be > 0")
    return values


def _world_to_camera(model: Path, image_id: int, im) -> np.ndarray:
    """The image's pose, refused where its quaternion is not a rotation (pycolmap does not normalise it)."""
    pose = im.cam_from_world()
    q = np.asarray(pose.rotation.quat, dtype=np.float64)
    where = f"{model}: image {image_id} ({im.name})"
    norm = math.hypot(*q) if np.isfinite(q).all() else math.nan
    if not norm > 1e-12:
        raise UserError(f"{where}: its quaternion QW QX QY QZ is zero or not finite: no rotation")
    if abs(norm - 1) > 1e-3:
        raise UserError(f"{where}: its quaternion QW QX QY QZ has norm {norm:.6g}, not 1")
    w2c = np.eye(4)
    w2c[:3, :] = np.asarray(pose.matrix())
    problem = rigid_pose_problem(w2c)
    if problem:
        raise UserError(f"{where}: pose {problem}")
    return w2c


def read_colmap(root: Path, model: Path, downscale: int = 1, skip_missing: bool = False) -> Dataset:
    """Load a COLMAP model; images come from ``root/images`` (``images_N`` when downscaled)."""
    rec = _read_reconstruction(model)
    image_dir = root / ("images" if downscale == 1 else f"images_{downscale}")
    cams, missing = [], []
    for image_id in sorted(rec.images):
        im = rec.images[image_id]
        if not im.has_pose:
            continue
        cam = rec.cameras[im.camera_id]
        fx, fy, cx, cy, *dist = _camera_intrinsics(model, im.camera_id, cam)
        w2c = _world_to_camera(model, image_id, im)
        path = image_dir / im.name
        if not os.path.isfile(path):
            missing.append(str(path))
            continue
        c = Camera(Path(im.name).stem, fx, fy, cx, cy, int(cam.width), int(cam.height), w2c,
                   image_path=path, distortion=tuple(dist))
        cams.append(c.scaled(1.0 / downscale) if downscale > 1 else c)
    check_images_found(model, cams, missing, skip_missing)
    cams = fit_cameras_to_images(model, cams)
    with np.errstate(over="ignore"):  # a coordinate beyond float32 becomes inf, refused below
        pts = np.array([p.xyz for p in rec.points3D.values()], dtype=np.float32).reshape(-1, 3)
    cols = np.array([p.color for p in rec.points3D.values()], dtype=np.uint8).reshape(-1, 3)
    if not np.isfinite(pts).all():
        raise UserError(f"{model}: points3D has {int((~np.isfinite(pts).all(1)).sum())} point(s) with coordinates "
                        f"that are not finite (in float32)")
    return Dataset(root, cams, pts if len(pts) else None, cols if len(pts) else None,
                   {"source": "colmap", "model": str(model), "skipped": missing, "downscale": downscale})
