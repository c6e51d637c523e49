"""COLMAP sparse models (binary or text) through pycolmap, with points3D for initialisation.

pycolmap trusts its input: a truncated binary file can hang it, exhaust memory, or read as a model with
views missing; an ``images.txt`` without its POINTS2D lines reads as half the views; a zero quaternion
reads as the identity rotation. So the files are walked record by record here first, and every problem
is a :class:`UserError` naming the damaged file (and the record or line) before pycolmap sees them.

COLMAP >= 3.12 also writes ``rigs`` and ``frames`` (.bin or .txt): the rigs' sensors and their poses in the
rig, and per frame the rig's pose and the images it holds. Where they are, an image's pose is its frame's
(images.txt/.bin repeat it, and pycolmap ignores that copy), so they are walked like the others, and an image
whose stored pose disagrees with its frame's is refused rather than silently moved.
"""
from __future__ import annotations

import math
import os
import signal
import struct
import threading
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


Rigs = dict[int, dict[tuple[int, int], bool]]
"""Each rig's sensors, (type, id), and whether the rig knows the sensor's pose (its reference sensor: yes)."""
Frames = dict[int, tuple[int, list[tuple[int, int, int]]]]
"""Each frame's rig and data ids, (sensor type, sensor id, data id: an image id for a camera)."""
Images = dict[int, tuple[int, np.ndarray, np.ndarray]]
"""Each image's camera, the 3D point id of each of its 2D points (:data:`_NO_POINT` for none), and the pose the
file stores for it (QW QX QY QZ TX TY TZ)."""


def _walk_rigs(f: _Records) -> Rigs:
    rigs: Rigs = {}
    for i in range(f.count("rigs", 8)):
        rig_id, count = f.take("II", f"rig record {i}")
        sensors = rigs[_new_id(f, rigs, "rig", rig_id)] = {}
        if count > 0:
            sensors[f.take("iI", f"rig {rig_id}'s reference sensor")] = True
        for _ in range(count - 1):
            kind, sensor_id, has_pose = f.take("iIB", f"rig {rig_id}'s sensors")
            if (kind, sensor_id) in sensors:
                raise f.damaged(f"rig {rig_id} holds sensor {sensor_id} twice")
            sensors[kind, sensor_id] = bool(has_pose)
            if has_pose:
                f.skip(7, 8, f"rig {rig_id}'s sensor pose")
    return rigs


def _walk_frames(f: _Records) -> Frames:
    frames: Frames = {}
    for i in range(f.count("frames", 68)):
        values = f.take("II7dI", f"frame record {i}")
        data = [f.take("iIQ", f"frame {values[0]}'s data ids") for _ in range(values[-1])]
        frames[_new_id(f, frames, "frame", values[0])] = (values[1], data)
    return frames


_NO_POINT = -1
"""COLMAP's id of a 2D point without a 3D point (the largest uint64 in binary files, read signed)."""


def _walk_images(f: _Records) -> Images:
    images: Images = {}
    for i in range(f.count("images", 73)):
        values = f.take("I7dI", f"image record {i}")
        image_id = _new_id(f, images, "image", values[0])
        f.name(f"image {image_id}'s name")
        (count,) = f.take("Q", f"image {image_id}'s point count")
        start = f.at
        f.skip(count, 24, f"image {image_id}'s 2D points")
        points = np.frombuffer(f.raw, dtype="<i8", count=3 * count, offset=start).reshape(count, 3)[:, 2]
        images[image_id] = (values[-1], points, np.array(values[1:8]))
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
_SENSOR_TYPES = {"CAMERA": 0, "IMU": 1}
"""COLMAP's sensor types, as its text files name them and its binary files number them."""
_CAMERA_SENSOR = _SENSOR_TYPES["CAMERA"]


class _Framed(NamedTuple):
    """What :func:`_check_stored_pose` compares, for a model with frames."""

    images: Images
    frame_of: dict[int, int]
    """Each image's frame."""
    suffix: str


def _rigs_and_frames_together(model: Path, suffix: str) -> bool:
    """Whether the model has rigs and frames; one without the other is refused (pycolmap fails on either with an
    unordered_map or 'Rig does not exist' error that names neither file)."""
    rigs, frames = (model / f"rigs{suffix}").exists(), (model / f"frames{suffix}").exists()
    if rigs != frames:
        have, lack = (f"rigs{suffix}", f"frames{suffix}") if rigs else (f"frames{suffix}", f"rigs{suffix}")
        raise UserError(f"{model / lack}: missing beside {have} (COLMAP writes the two together; remove "
                        f"{have} too to take the poses from images{suffix})")
    return rigs


def _check_binary_model(model: Path) -> _Framed | None:
    """Walk every binary file's records (the layout COLMAP's writer follows) to their exact end."""
    _rigs_and_frames_together(model, ".bin")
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
    frame_of = _check_references(model, ".bin", found["cameras.bin"], found["images.bin"], points, tracks,
                                 found.get("rigs.bin"), found.get("frames.bin"))
    return None if frame_of is None else _Framed(found["images.bin"], frame_of, ".bin")


def _check_references(model: Path, suffix: str, cameras: set[int], images: Images, points: np.ndarray,
                      tracks: np.ndarray, rigs: Rigs | None = None, frames: Frames | None = None,
                      lines: dict[str, dict[int, int]] | None = None) -> dict[int, int] | None:
    """Check that the ids the files name in each other exist: pycolmap checks these with C++ assertions whose
    text names neither the file nor the record, or not at all. Arguments as the walkers return them; ``lines``:
    the line of each rig and frame id in a text model. Returns each image's frame (None: no frames)."""

    def bad(name: str, problem: str, record: int | None = None) -> UserError:
        line = (lines or {}).get(name, {}).get(record)
        where = "" if line is None else f" line {line}:"
        return UserError(f"{model / (name + suffix)}:{where} damaged COLMAP file: {problem}")

    for rig_id, sensors in (rigs or {}).items():
        for kind, sensor_id in sensors:
            if kind == _CAMERA_SENSOR and sensor_id not in cameras:
                raise bad("rigs", f"rig {rig_id} names camera {sensor_id}, which cameras{suffix} does not hold",
                          rig_id)
    frame_of: dict[int, int] = {}
    for frame_id, (rig_id, data) in (frames or {}).items():
        if rig_id not in (rigs or {}):
            raise bad("frames", f"frame {frame_id} names rig {rig_id}, which rigs{suffix} does not hold", frame_id)
        for kind, sensor_id, data_id in data:
            if (kind, sensor_id) not in rigs[rig_id]:
                raise bad("frames", f"frame {frame_id} names sensor {sensor_id}, which rig {rig_id} lacks", frame_id)
            if kind != _CAMERA_SENSOR:
                continue
            if data_id not in images:
                raise bad("frames", f"frame {frame_id} names image {data_id}, which images{suffix} does not hold",
                          frame_id)
            if images[data_id][0] != sensor_id:
                raise bad("frames", f"frame {frame_id} holds image {data_id} as camera {sensor_id}'s, but "
                                    f"images{suffix} gives it camera {images[data_id][0]}", frame_id)
            if data_id in frame_of:
                where = "twice" if frame_of[data_id] == frame_id else f"and frame {frame_of[data_id]}"
                raise bad("frames", f"image {data_id} is in frame {frame_id} {where}", frame_id)
            if not rigs[rig_id][kind, sensor_id]:
                raise bad("rigs", f"rig {rig_id} holds camera {sensor_id} without its pose in the rig (HAS_POSE 0), "
                                  f"so the pose of image {data_id} (frame {frame_id}) is unknown", rig_id)
            frame_of[data_id] = frame_id
    for image_id, (camera_id, point_ids, _) in images.items():
        if camera_id not in cameras:
            raise bad("images", f"image {image_id} names camera {camera_id}, which cameras{suffix} does not hold")
        if frames is not None and image_id not in frame_of:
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
    return None if frames is None else frame_of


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


def _check_text_model(model: Path) -> _Framed | None:
    """Check the text files line by line, in the layout COLMAP's reader assumes without checking."""
    framed = _rigs_and_frames_together(model, ".txt")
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
    rigs = frames = None
    lines: dict[str, dict[int, int]] = {}
    if framed:
        rigs, lines["rigs"] = _check_rigs_text(model / "rigs.txt")
        frames, lines["frames"] = _check_frames_text(model / "frames.txt")
    images = _check_images_text(model / "images.txt")
    path, points, tracks = model / "points3D.txt", set(), []
    for no, tokens in _data_lines(path):
        if len(tokens) < 8 or len(tokens) % 2:
            raise UserError(f"{path}: line {no}: a point needs POINT3D_ID X Y Z R G B ERROR and then "
                            f"(IMAGE_ID, POINT2D_IDX) pairs, the line has {len(tokens)} values")
        _check_numbers(path, no, tokens, "ifffiiif" + "i" * (len(tokens) - 8), "point")
        points.add(_new_text_id(path, no, points, "point", tokens[0]))
        tracks += [int(t) for t in tokens[8:]]
    frame_of = _check_references(model, ".txt", cameras, images, np.array(sorted(points), dtype=np.int64),
                                 np.array(tracks, dtype=np.int64).reshape(-1, 2), rigs, frames, lines)
    return None if frame_of is None else _Framed(images, frame_of, ".txt")


_ID_MAX = 2 ** 32 - 2
"""The largest rig, camera, frame or image id: COLMAP's are uint32, the largest meaning 'invalid'."""


def _text_id(path: Path, line: int, token: str, what: str, largest: int = _ID_MAX, noun: str = "an id") -> int:
    """An id or count token, as COLMAP's unsigned ids: an integer in [0, ``largest``] (its stream reader wraps -3
    around)."""
    if not _parses(token, "i") or not 0 <= int(token) <= largest:
        raise UserError(f"{path}: line {line}: {what}: {token!r} is not {noun} (an integer from 0 to {largest})")
    return int(token)


def _sensor(path: Path, line: int, kind: str, sensor_id: str, what: str) -> tuple[int, int]:
    """(type, id) of a sensor written as ``TYPE ID``."""
    if kind not in _SENSOR_TYPES:
        raise UserError(f"{path}: line {line}: {what}: sensor type {kind!r} is not one of "
                        f"{', '.join(_SENSOR_TYPES)}")
    return _SENSOR_TYPES[kind], _text_id(path, line, sensor_id, f"{what}'s id")


def _check_rotation(path: Path, line: int, tokens: list[str], what: str) -> None:
    """``QW QX QY QZ TX TY TZ`` as finite numbers whose quaternion is a rotation (unit norm, as for images)."""
    _check_numbers(path, line, tokens, "f" * 7, what)
    norm = math.hypot(*(float(t) for t in tokens[:4]))
    if not norm > 1e-12:
        raise UserError(f"{path}: line {line}: {what}: its quaternion QW QX QY QZ is zero: no rotation")
    if abs(norm - 1) > 1e-3:
        raise UserError(f"{path}: line {line}: {what}: its quaternion QW QX QY QZ has norm {norm:.6g}, not 1")


def _check_rigs_text(path: Path) -> tuple[Rigs, dict[int, int]]:
    """``rigs.txt``: per line ``RIG_ID NUM_SENSORS``, the reference sensor ``TYPE ID``, then each other sensor as
    ``TYPE ID HAS_POSE`` and, when HAS_POSE is 1, its pose in the rig. COLMAP's reader ignores what follows the
    sensors it counted, so a miscounted line loses sensors silently; here the line must end with them. Returns what
    :func:`_walk_rigs` does and the line of each rig."""
    rigs: Rigs = {}
    lines: dict[int, int] = {}
    for no, tokens in _data_lines(path):
        if len(tokens) < 2:
            raise UserError(f"{path}: line {no}: a rig needs RIG_ID NUM_SENSORS and then its sensors, the line has "
                            f"{len(tokens)} value")
        rig_id = _text_id(path, no, tokens[0], "rig")
        count = _text_id(path, no, tokens[1], f"rig {rig_id}'s NUM_SENSORS", noun="a count")
        at, sensors = 2, {}

        def take(n: int, what: str) -> list[str]:
            nonlocal at
            if at + n > len(tokens):
                raise UserError(f"{path}: line {no}: rig {rig_id} has NUM_SENSORS {count}, but the line ends "
                                f"inside {what}")
            at += n
            return tokens[at - n:at]

        for k in range(count):
            what = f"rig {rig_id}'s sensor {k + 1}"
            if k == 0:
                key, has_pose = _sensor(path, no, *take(2, f"{what} (the reference: TYPE ID)"), what), True
            else:
                kind, sensor_id, flag = take(3, f"{what} (TYPE ID HAS_POSE)")
                key = _sensor(path, no, kind, sensor_id, what)
                if flag not in ("0", "1"):
                    raise UserError(f"{path}: line {no}: {what}: HAS_POSE {flag!r} is not 0 or 1")
                has_pose = flag == "1"
                if has_pose:
                    _check_rotation(path, no, take(7, f"{what}'s pose QW QX QY QZ TX TY TZ"), f"{what}'s pose")
            if key in sensors:
                raise UserError(f"{path}: line {no}: rig {rig_id} holds sensor {_kind_name(key[0])} {key[1]} twice")
            sensors[key] = has_pose
        if at != len(tokens):
            raise UserError(f"{path}: line {no}: rig {rig_id}: {len(tokens) - at} values follow its sensors "
                            f"(NUM_SENSORS {count}: is it right?)")
        rigs[_new_text_id(path, no, rigs, "rig", tokens[0])] = sensors
        lines[rig_id] = no
    return rigs, lines


def _kind_name(kind: int) -> str:
    return next(name for name, number in _SENSOR_TYPES.items() if number == kind)


def _check_frames_text(path: Path) -> tuple[Frames, dict[int, int]]:
    """``frames.txt``: per line ``FRAME_ID RIG_ID``, the rig's pose ``QW QX QY QZ TX TY TZ``, ``NUM_DATA_IDS`` and
    that many ``TYPE SENSOR_ID DATA_ID`` triples (for a camera, the data id is an image's). Returns what
    :func:`_walk_frames` does and the line of each frame."""
    frames: Frames = {}
    lines: dict[int, int] = {}
    for no, tokens in _data_lines(path):
        if len(tokens) < 10:
            raise UserError(f"{path}: line {no}: a frame needs FRAME_ID RIG_ID QW QX QY QZ TX TY TZ NUM_DATA_IDS and "
                            f"then its data ids, the line has {len(tokens)} values")
        frame_id = _text_id(path, no, tokens[0], "frame")
        rig_id = _text_id(path, no, tokens[1], f"frame {frame_id}'s rig")
        _check_rotation(path, no, tokens[2:9], f"frame {frame_id}'s pose")
        count = _text_id(path, no, tokens[9], f"frame {frame_id}'s NUM_DATA_IDS", noun="a count")
        if len(tokens) != 10 + 3 * count:
            raise UserError(f"{path}: line {no}: frame {frame_id} has NUM_DATA_IDS {count}, {3 * count} values "
                            f"(TYPE SENSOR_ID DATA_ID each), but {len(tokens) - 10} follow it")
        data = []
        for k in range(10, len(tokens), 3):
            kind, sensor_id = _sensor(path, no, tokens[k], tokens[k + 1], f"frame {frame_id}'s data id")
            data.append((kind, sensor_id, _text_id(path, no, tokens[k + 2], f"frame {frame_id}'s data id",
                                                   2 ** 64 - 1)))
        frames[_new_text_id(path, no, frames, "frame", tokens[0])] = (rig_id, data)
        lines[frame_id] = no
    return frames, lines


def _new_text_id(path: Path, line: int, ids: set, kind: str, token: str) -> int:
    value = int(token)
    if value in ids:
        raise UserError(f"{path}: line {line}: {kind} {value} appears twice")
    return value


def _check_images_text(path: Path) -> Images:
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
        point_ids = _points2d(lines[no].split())
        no += 1
        if point_ids is None:
            raise UserError(f"{path}: line {no}: the POINTS2D line of image {image_id} is not (X, Y, POINT3D_ID) "
                            f"triples; each image takes two lines, its pose and then its 2D points (an empty "
                            f"line when it has none), and this file looks written without them")
        images[image_id] = (int(tokens[8]), point_ids, np.array([float(t) for t in tokens[1:8]]))
    return images


def _points2d(tokens: list[str]) -> np.ndarray | None:
    """The 3D point ids of a POINTS2D line, ``X Y POINT3D_ID`` triples with finite X, Y and 64-bit integer ids;
    None when it is not one. numpy parses the tokens (a real model's images.txt holds millions)."""
    if len(tokens) % 3:
        return None
    try:
        xy = np.array([tokens[0::3], tokens[1::3]], dtype=np.float64)
        ids = np.array(tokens[2::3], dtype=np.int64)
    except (ValueError, OverflowError):
        return None
    return ids.reshape(-1) if np.isfinite(xy).all() else None


def import_pycolmap(feature: str):
    """The ``pycolmap`` module, with this process's SIGTERM handling kept; a UserError naming ``feature`` without it.

    Importing pycolmap installs glog's failure handler for SIGTERM at the C level, under Python's own: a
    ``kill`` then printed a stack trace and aborted instead of raising where the CLI saves a prepare checkpoint
    (two bonsai trainings lost their checkpoints so). Python still believes its handler is set, so setting it
    again takes the signal back."""
    try:
        import pycolmap
    except ImportError:
        raise UserError(f"{feature} needs the Python package 'pycolmap' (pip install pycolmap)") from None
    if threading.current_thread() is threading.main_thread():
        handler = signal.getsignal(signal.SIGTERM)
        signal.signal(signal.SIGTERM, handler if handler is not None else signal.SIG_DFL)
    return pycolmap


def _read_reconstruction(model: Path):
    """pycolmap's reconstruction, once the files are checked, and what :func:`_check_stored_pose` needs."""
    pycolmap = import_pycolmap("reading a COLMAP model")

    framed = _check_binary_model(model) if (model / "cameras.bin").exists() else _check_text_model(model)
    try:
        return pycolmap.Reconstruction(str(model)), framed
    except Exception as e:  # what the checks leave to pycolmap: a few invariants
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise UserError(f"{model}: not a readable COLMAP model ({first})") from None


def _quat_to_rotation(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


POSE_TOLERANCE = 1e-4
"""How far an image's stored pose may be from its frame's (rotation entries; translation, relative beyond 1):
rounding in files written with fewer digits, never a pose someone changed."""


def _check_stored_pose(model: Path, framed: _Framed, image_id: int, w2c: np.ndarray) -> None:
    """With frames, an image's pose is its frame's (and its sensor's in the rig): pycolmap ignores the copy in
    images.txt/.bin, so a pose edited there (or a frames file left from another model) would go unnoticed."""
    _, _, stored = framed.images[image_id]
    norm = np.linalg.norm(stored[:4])
    if np.isfinite(stored).all() and norm > 1e-12:
        rotation, translation = _quat_to_rotation(stored[:4]), stored[4:]
        # relative to the smaller of the two: a byte changed into 1e154 in either must not widen the tolerance
        scale = max(1.0, min(float(np.linalg.norm(w2c[:3, 3])), float(np.linalg.norm(translation))))
        if (np.abs(rotation - w2c[:3, :3]).max() <= POSE_TOLERANCE
                and np.abs(translation - w2c[:3, 3]).max() <= POSE_TOLERANCE * scale):
            return
    suffix = framed.suffix
    raise UserError(f"{model / ('images' + suffix)}: image {image_id}'s pose is not the one frames{suffix} gives it "
                    f"(frame {framed.frame_of[image_id]}), which COLMAP takes; correct one of them, or remove "
                    f"rigs{suffix} and frames{suffix} to take the poses from images{suffix}")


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
    try:
        pose = im.cam_from_world()
    except (RuntimeError, ValueError) as e:  # a rig without its sensor's pose (refused by the checks, too)
        raise UserError(f"{model}: image {image_id} ({im.name}): no pose ({e})") from None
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
    rec, framed = _read_reconstruction(model)
    image_dir = root / ("images" if downscale == 1 else f"images_{downscale}")
    cams, missing = [], []
    for image_id in sorted(rec.images):
        im = rec.images[image_id]
        if not im.has_pose:
            continue
        cam = rec.cameras[im.camera_id]
        fx, fy, cx, cy, *dist = _camera_intrinsics(model, im.camera_id, cam)
        w2c = _world_to_camera(model, image_id, im)
        if framed is not None:
            _check_stored_pose(model, framed, image_id, w2c)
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
