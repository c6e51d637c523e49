"""Every dataset and PLY a user brings is validated where it is read (issue 19, root causes 2-4).

A bad value ends in one :class:`UserError` naming the file and the field, never in another exception, a
hang, or a silently wrong camera: transforms.json, dataset.json and COLMAP models, the image sizes they
declare, and the Gaussians of a 3DGS PLY. The fuzz tests generate broken documents and files; the only
exception allowed out of a reader is ``UserError``, and what a reader accepts is usable (finite, rigid).
"""
import copy
import dataclasses
import json
import math
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from plyfile import PlyData, PlyElement

from conftest import SHARED
from decoupled_gaussian import log
from decoupled_gaussian.bench.runner import _stage_sections, load_suite
from decoupled_gaussian.cameras import Camera, look_at, rigid_pose_problem
from decoupled_gaussian.cli import main
from decoupled_gaussian.errors import UserError
from decoupled_gaussian.io.dataset import write_dataset
from decoupled_gaussian.io.images import load_image, load_mask
from decoupled_gaussian.io.load import load_dataset
from decoupled_gaussian.io.ply import read_ply
from decoupled_gaussian.presets import RunSize
from synthetic import plane_dataset
from synthetic_objects import object_scene
from synthetic_restore import ball_on_plane, write_workspace
from test_datasets import qvec_from_rotmat, write_colmap_text, write_transforms
from test_ply import write_inria_with_plyfile

FUZZ = settings(max_examples=150, deadline=None, derandomize=True,  # CI runs the same cases every time
               suppress_health_check=[HealthCheck.function_scoped_fixture])


def raises_user_error(path, *fragments) -> str:
    """Load ``path`` expecting one UserError, a single line holding every fragment; returns the message."""
    with pytest.raises(UserError) as e:
        load_dataset(path)
    message = str(e.value)
    assert "\n" not in message
    for fragment in fragments:
        assert fragment in message, message
    return message


def assert_usable(ds) -> None:
    """What a reader returns can be used as is: positive focal lengths, sizes, rigid poses."""
    assert ds.cameras
    for cam in ds.cameras:
        assert cam.fx > 0 and cam.fy > 0 and math.isfinite(cam.cx) and math.isfinite(cam.cy)
        assert cam.width > 0 and cam.height > 0
        assert rigid_pose_problem(cam.world_to_camera) is None


# ---------------------------------------------------------------------------------------------- transforms.json

def edit_transforms(root, edit):
    """Rewrite ``root/transforms.json`` through ``edit(doc)`` (which may return a replacement document)."""
    path = root / "transforms.json"
    doc = json.loads(path.read_text())
    new = edit(doc)
    path.write_text(json.dumps(doc if new is None else new))
    return path


def set_frame(key, value, frame=0):
    return lambda d: d["frames"][frame].__setitem__(key, value)


def set_top(key, value):
    return lambda d: d.__setitem__(key, value)


def set_matrix(matrix):
    return set_frame("transform_matrix", np.asarray(matrix, dtype=float).tolist())


def angle_only(value):
    """Intrinsics from camera_angle_x alone (no fl_x), the angle set to ``value``."""
    def edit(d):
        for k in ("fl_x", "fl_y"):
            d.pop(k)
        d["camera_angle_x"] = value
    return edit


SCALED = np.diag([2.0, 1.0, 1.0, 1.0])
MIRRORED = np.diag([-1.0, 1.0, 1.0, 1.0])
SINGULAR = np.diag([1.0, 0.0, 1.0, 1.0])
BAD_ROW = np.vstack([np.eye(4)[:3], [0, 0, 1, 1]])


@pytest.mark.parametrize("edit, fragments", [
    (lambda d: [d], ["must be a JSON object"]),
    (set_top("frames", [1, 2, 3]), ["frames[0] must be a JSON object"]),
    (set_top("frames", {"a": 1}), ["frames must be a list"]),
    (set_top("frames", []), ["frames must not be empty"]),
    (set_frame("file_path", 17), ["frames[0].file_path = 17"]),
    (angle_only(0), ["camera_angle_x = 0 must be > 0"]),
    (angle_only(-1.0), ["camera_angle_x = -1.0 must be > 0"]),
    (angle_only(3.5), ["camera_angle_x = 3.5 must be below pi"]),
    (set_top("w", "wide"), ["transforms.json: w = 'wide' must be a finite number"]),
    (set_top("w", -1080), ["w = -1080 must be > 0"]),
    (set_top("h", 0), ["h = 0 must be > 0"]),
    (set_top("w", 64.5), ["w = 64.5 must be an integer"]),
    (set_top("w", 10**6), ["w = 1000000 exceeds"]),
    (set_top("fl_x", 0), ["fl_x = 0 must be > 0"]),
    (set_frame("fl_x", -50.0, frame=2), ["frames[2].fl_x = -50.0 must be > 0"]),
    (set_top("fl_y", "a"), ["fl_y = 'a' must be a finite number"]),
    (set_top("cx", [1]), ["cx = [1] must be a finite number"]),
    (set_top("k1", "x"), ["k1 = 'x' must be a finite number"]),
    (set_top("camera_model", "OPENCV_FISHEYE"), ["camera_model 'OPENCV_FISHEYE' is not supported"]),
    (set_matrix(SINGULAR), ["frames[0].transform_matrix: singular"]),
    (set_matrix(SCALED), ["frames[0].transform_matrix: rotation block is not orthonormal"]),
    (set_matrix(MIRRORED), ["frames[0].transform_matrix: rotation block is a reflection"]),
    (set_matrix(BAD_ROW), ["frames[0].transform_matrix: last row"]),
    (set_frame("transform_matrix", np.eye(4)[:3].tolist()), ["frames[0].transform_matrix must be a 4x4 matrix"]),
    (set_frame("transform_matrix", [[1, 0, 0, "x"], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
     ["frames[0].transform_matrix[0][3] = 'x' must be a finite number"]),
    (set_frame("mask_path", 5), ["frames[0].mask_path = 5"]),
    (set_top("ply_file_path", 3), ["ply_file_path = 3"]),
])
def test_bad_transforms_name_the_file_and_field(tmp_path, edit, fragments):
    write_transforms(tmp_path)
    path = edit_transforms(tmp_path, edit)
    raises_user_error(tmp_path, str(path), *fragments)


def test_a_pose_rounded_to_five_digits_is_still_rigid(tmp_path):
    """The orthonormality tolerance passes poses written with few digits (hand-made, or float32 exports)."""
    write_transforms(tmp_path)

    def rounded(doc):
        for frame in doc["frames"]:
            frame["transform_matrix"] = np.round(frame["transform_matrix"], 5).tolist()

    edit_transforms(tmp_path, rounded)
    assert_usable(load_dataset(tmp_path))


json_scalars = st.one_of(st.none(), st.booleans(), st.integers(-10**20, 10**20), st.text(max_size=8),
                         st.floats(allow_nan=True, allow_infinity=True),
                         st.sampled_from([0, -1, 0.0, 1e-300, 1e308, -1e308, 3.2, 4, "images/000.png", ""]))
json_values = st.recursive(json_scalars, lambda inner: st.one_of(st.lists(inner, max_size=5),
                                                                  st.dictionaries(st.text(max_size=6), inner,
                                                                                  max_size=4)), max_leaves=12)


def mutate_document(doc, data):
    """Replace, delete or insert a value somewhere in ``doc`` (a JSON document), or replace the whole of it."""
    doc = copy.deepcopy(doc)
    if data.draw(st.integers(0, 19)) == 0:
        return data.draw(json_values)
    parent, key = None, None
    node = doc
    while isinstance(node, (dict, list)) and node and data.draw(st.booleans()):
        parent = node
        key = data.draw(st.sampled_from(sorted(node) if isinstance(node, dict) else range(len(node))))
        node = node[key]
    if parent is None:
        return data.draw(json_values) if not isinstance(doc, dict) else {**doc, data.draw(st.text(max_size=6)):
                                                                         data.draw(json_values)}
    if data.draw(st.booleans()) or not isinstance(parent, dict):
        parent[key] = data.draw(json_values)
    else:
        del parent[key]
    return doc


@pytest.fixture(scope="module")
def transforms_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("transforms")
    write_transforms(root, n=3)
    (root / "images" / "000.png").rename(root / "images" / "000")  # file_path without a suffix also resolves
    return root, json.loads((root / "transforms.json").read_text())


@FUZZ
@given(data=st.data())
def test_transforms_fuzz_raises_only_user_error(transforms_dataset, data):
    root, doc = transforms_dataset
    mutated = mutate_document(doc, data)
    for _ in range(data.draw(st.integers(0, 2))):
        mutated = mutate_document(mutated, data)
    (root / "fuzzed.json").write_text(json.dumps(mutated))
    try:
        ds = load_dataset(root / "fuzzed.json")
    except UserError as e:
        assert "\n" not in str(e)
        return
    assert_usable(ds)


# ---------------------------------------------------------------------------------------------- dataset.json

def write_own_dataset(root, n=3):
    """Our dataset.json with ``n`` 20x16 views."""
    (root / "images").mkdir()
    cams = []
    for i in range(n):
        image = root / "images" / f"{i}.png"
        cv2.imwrite(str(image), np.zeros((16, 20, 3), np.uint8))
        cams.append(Camera(f"{i}", 20, 21, 10, 8, 20, 16, look_at([3, i, 1], [0, 0, 0], [0, 0, 1]), image_path=image))
    write_dataset(root, cams)
    return root


@pytest.fixture
def own_dataset(tmp_path):
    return write_own_dataset(tmp_path)


def edit_own(root, edit):
    path = root / "dataset.json"
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))
    return path


def set_camera(key, value):
    return lambda d: d["cameras"][1].__setitem__(key, value)


@pytest.mark.parametrize("edit, fragments", [
    (set_camera("K", np.zeros((3, 3)).tolist()), ["cameras[1].K: the focal lengths", "must be > 0"]),
    (set_camera("K", [[-20, 0, 10], [0, 21, 8], [0, 0, 1]]), ["cameras[1].K: the focal lengths K[0][0] = -20"]),
    (set_camera("K", [[20, 1, 10], [0, 21, 8], [0, 0, 1]]), ["cameras[1].K must be [[fx, 0, cx]"]),
    (set_camera("K", [[20, 0, 10], [0, 21, 8]]), ["cameras[1].K must be a 3x3 matrix"]),
    (set_camera("width", -1), ["cameras[1].width = -1 must be > 0"]),
    (set_camera("height", "a"), ["cameras[1].height = 'a' must be a finite number"]),
    (set_camera("world_to_camera", SINGULAR.tolist()), ["cameras[1].world_to_camera: singular"]),
    (set_camera("world_to_camera", SCALED.tolist()), ["cameras[1].world_to_camera: rotation block is not orthonormal"]),
    (set_camera("name", 5), ["cameras[1].name = 5"]),
    (set_camera("image", ["a"]), ["cameras[1].image = ['a']"]),
    (set_camera("distortion", [0.1, 0.2]), ["cameras[1].distortion must be [k1, k2, p1, p2]"]),
    (lambda d: d.__setitem__("cameras", "all"), ["cameras must be a list"]),
    (lambda d: d.__setitem__("cameras", [5]), ["cameras[0] must be a JSON object"]),
    (lambda d: d.__setitem__("version", 99), ["version 99 is not one this dgs reads"]),
    (lambda d: d.__setitem__("points", 7), ["points = 7"]),
])
def test_bad_dataset_json_names_the_file_and_field(own_dataset, edit, fragments):
    path = edit_own(own_dataset, edit)
    raises_user_error(own_dataset, str(path), *fragments)


@FUZZ
@given(data=st.data())
def test_dataset_json_fuzz_raises_only_user_error(tmp_path_factory, data):
    root = write_own_dataset(tmp_path_factory.mktemp("own"), n=1)
    doc = json.loads((root / "dataset.json").read_text())
    (root / "dataset.json").write_text(json.dumps(mutate_document(doc, data)))
    try:
        ds = load_dataset(root)
    except UserError as e:
        assert "\n" not in str(e)
        return
    assert_usable(ds)


# ---------------------------------------------------------------------------------------------- image sizes

def write_images(root, size, n=6, folder="images"):
    for i in range(n):
        cv2.imwrite(str(root / folder / f"{i:03d}.png"), np.zeros((size[1], size[0], 3), np.uint8))


def test_images_of_another_aspect_ratio_are_refused(tmp_path):
    write_transforms(tmp_path)  # declares 64x48
    write_images(tmp_path, (64, 64))
    raises_user_error(tmp_path, "000.png is 64x64 but its camera declares 64x48, another aspect ratio")


def test_images_of_the_same_aspect_scale_the_intrinsics_with_a_warning(tmp_path, monkeypatch):
    write_transforms(tmp_path)  # fl_x 50, fl_y 52, cx 31, cy 23 at 64x48
    write_images(tmp_path, (32, 24))
    warnings = []
    monkeypatch.setattr(log, "warn", warnings.append)
    cam = load_dataset(tmp_path).cameras[0]
    assert (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy) == (32, 24, 25.0, 26.0, 15.5, 11.5)
    assert load_image(cam).shape == (24, 32, 3)  # the image keeps its pixels, no resampling
    assert len(warnings) == 1 and "6 image(s) are 32x24 where 64x48 is declared" in warnings[0]


def test_a_size_within_a_pixel_is_left_to_the_loader(tmp_path):
    """images_N of a size that rounds the other way (nerfstudio floors, we round) keep the declared camera."""
    write_transforms(tmp_path, w=65, h=49, downscale_dirs=(2,))  # images_2 are 32x24, the cameras 32x24 or 33x25
    cam = load_dataset(tmp_path, downscale=2).cameras[0]
    assert (cam.width, cam.height) == (round(65 / 2), round(49 / 2))


def test_masks_of_another_aspect_ratio_are_refused(tmp_path):
    write_transforms(tmp_path, frames_extra={"mask_path": "masks/m.png"})
    (tmp_path / "masks").mkdir()
    cv2.imwrite(str(tmp_path / "masks" / "m.png"), np.zeros((10, 40), np.uint8))
    raises_user_error(tmp_path, "mask", "m.png is 40x10 but its view is 64x48")


def test_initial_points_must_be_finite(tmp_path):
    from decoupled_gaussian.io.ply import write_points_ply

    write_transforms(tmp_path, top={"fl_x": 50.0, "ply_file_path": "points.ply"})
    write_points_ply(tmp_path / "points.ply", np.array([[0, 0, 0], [1, np.nan, 0]], np.float32))
    raises_user_error(tmp_path, "points.ply: point 1 has coordinates that are not finite")


def test_own_dataset_images_are_checked_before_the_downscale(own_dataset):
    """Our format resizes images on load for --downscale: full-size images are right, other shapes are not."""
    assert load_dataset(own_dataset, downscale=2).cameras[0].width == 10
    cv2.imwrite(str(own_dataset / "images" / "2.png"), np.zeros((20, 20, 3), np.uint8))
    raises_user_error(own_dataset, "2.png is 20x20 but its camera declares 20x16")


# ---------------------------------------------------------------------------------------------- COLMAP

def ring_w2cs(n=3):
    return [look_at([3 * math.cos(a), 3 * math.sin(a), 1], [0, 0, 0], [0, 0, 1]) for a in np.arange(n) * 1.0]


@pytest.fixture
def colmap_text(tmp_path):
    return tmp_path, write_colmap_text(tmp_path, ring_w2cs())


def replace_in(path, old, new):
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))


def test_colmap_zero_quaternion_is_refused_not_identity(colmap_text):
    root, sparse = colmap_text
    lines = (sparse / "images.txt").read_text().splitlines()
    tokens = lines[2].split()
    tokens[1:5] = ["0", "0", "0", "0"]
    lines[2] = " ".join(tokens)
    (sparse / "images.txt").write_text("\n".join(lines) + "\n")
    raises_user_error(root, "image 2 (img1.png): its quaternion QW QX QY QZ is zero")


def test_colmap_binary_zero_quaternion_is_refused(colmap_text):
    import pycolmap

    root, sparse = colmap_text
    rec = pycolmap.Reconstruction(str(sparse))
    for f in sparse.iterdir():
        f.unlink()
    rec.write_binary(str(sparse))
    # COLMAP >= 3.12 keeps poses in frames.bin: the first frame's quaternion follows the count, frame and rig ids
    raw = bytearray((sparse / "frames.bin").read_bytes())
    raw[16:48] = bytes(32)
    (sparse / "frames.bin").write_bytes(bytes(raw))
    raises_user_error(root, "image 1 (img0.png): its quaternion QW QX QY QZ is zero")


def test_colmap_unnormalised_quaternion_is_refused(colmap_text):
    root, sparse = colmap_text
    lines = (sparse / "images.txt").read_text().splitlines()
    tokens = lines[0].split()
    tokens[1:5] = [str(0.5 * float(t)) for t in tokens[1:5]]
    lines[0] = " ".join(tokens)
    (sparse / "images.txt").write_text("\n".join(lines) + "\n")
    raises_user_error(root, "image 1 (img0.png): its quaternion QW QX QY QZ has norm 0.5")


def test_images_txt_without_points2d_lines_is_refused(colmap_text):
    """pycolmap would read every other image of such a file (the first two of three here, silently)."""
    root, sparse = colmap_text
    lines = [line for line in (sparse / "images.txt").read_text().splitlines() if line]
    (sparse / "images.txt").write_text("\n".join(lines) + "\n")
    raises_user_error(root, "images.txt: line 2: the POINTS2D line of image 1 is not (X, Y, POINT3D_ID) triples")


def test_images_txt_ending_after_a_pose_line_is_refused(colmap_text):
    root, sparse = colmap_text
    (sparse / "images.txt").write_text((sparse / "images.txt").read_text().rstrip("\n") + "\n")
    raises_user_error(root, "images.txt: line 5: image 3 has no POINTS2D line after it")


@pytest.mark.parametrize("camera, fragments", [
    ("1 PINHOLE 64 48 0 52 31 23", ["camera 1: focal lengths fx = 0, fy = 52 must be > 0"]),
    ("1 PINHOLE 64 48 50 -52 31 23", ["fy = -52 must be > 0"]),
    ("1 PINHOLE 0 48 50 52 31 23", ["camera 1 width = 0 must be > 0"]),
    ("1 PINHOLE 64 48 50 52 31", ["cameras.txt: line 1: model PINHOLE takes 4 parameters, the line has 3"]),
    ("1 PINHOLE 64 48 50 52 31 x", ["cameras.txt: line 1: camera: 'x' is not a finite number"]),
    ("1 FISHEYE 64 48 50 52 31 23", ["camera 1 uses model FISHEYE; supported"]),
    ("7 PINHOLE 64 48 50 52 31 23", ["images.txt: damaged COLMAP file: image 1 names camera 1, which cameras.txt"]),
])
def test_colmap_bad_cameras_are_refused(colmap_text, camera, fragments):
    root, sparse = colmap_text
    (sparse / "cameras.txt").write_text(camera + "\n")
    raises_user_error(root, *fragments)


def test_truncated_colmap_binaries_name_the_damaged_file(colmap_text):
    """Each file cut at several places: one line naming that file, fast (pycolmap hung on an empty
    points3D.bin, and read a cameras.bin cut short as a model). In a subprocess, so a hang fails the test."""
    import pycolmap

    root, sparse = colmap_text
    (sparse / "images.txt").write_text((sparse / "images.txt").read_text().replace("img0.png\n\n",
                                                                                    "img0.png\n10 10 1 20 20 -1\n"))
    (sparse / "points3D.txt").write_text("1 0.1 0.2 0.3 255 0 0 0.5 1 0\n2 -0.1 0.0 0.4 0 255 0 0.5\n")
    rec = pycolmap.Reconstruction(str(sparse))
    for f in sparse.iterdir():
        f.unlink()
    rec.write_binary(str(sparse))
    script = """
import shutil, sys
from pathlib import Path
from decoupled_gaussian.errors import UserError
from decoupled_gaussian.io.load import load_dataset
root = Path(sys.argv[1]); sparse = root / "sparse" / "0"
for f in sorted(sparse.iterdir()):
    whole = f.read_bytes()
    for cut in sorted({0, 4, 12, len(whole) // 2, len(whole) - 1}):
        f.write_bytes(whole[:cut])
        try:
            load_dataset(root)
            print(f.name, cut, "LOADED")
        except UserError as e:
            print(f.name, cut, str(e).replace(chr(10), " "))
    f.write_bytes(whole)
"""
    out = subprocess.run([sys.executable, "-c", script, str(root)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert {line.split()[0] for line in lines} == {f.name for f in sparse.iterdir()} and len(lines) >= 20
    for line in lines:
        name, _, message = line.split(" ", 2)
        assert message.startswith(str(sparse / name) + ": damaged or truncated COLMAP file"), line


@pytest.fixture(scope="module")
def colmap_models(tmp_path_factory):
    """A text model and the same model in binary, with a 2D point in a track."""
    import pycolmap

    text = tmp_path_factory.mktemp("colmap_text")
    sparse = write_colmap_text(text, ring_w2cs())
    (sparse / "images.txt").write_text((sparse / "images.txt").read_text().replace("img0.png\n\n",
                                                                                    "img0.png\n10 10 1 20 20 -1\n"))
    (sparse / "points3D.txt").write_text("1 0.1 0.2 0.3 255 0 0 0.5 1 0\n2 -0.1 0.0 0.4 0 255 0 0.5\n")
    binary = tmp_path_factory.mktemp("colmap_binary")
    shutil.copytree(text / "images", binary / "images")
    (binary / "sparse" / "0").mkdir(parents=True)
    pycolmap.Reconstruction(str(sparse)).write_binary(str(binary / "sparse" / "0"))
    return {"text": text, "binary": binary}


@FUZZ
@given(data=st.data())
def test_colmap_fuzz_raises_only_user_error(colmap_models, data):
    kind = data.draw(st.sampled_from(["text", "binary"]))
    root = colmap_models[kind]
    files = sorted((root / "sparse" / "0").iterdir())
    f = data.draw(st.sampled_from(files))
    whole = f.read_bytes()
    if kind == "binary":
        raw = bytearray(whole)
        for _ in range(data.draw(st.integers(1, 4))):
            raw[data.draw(st.integers(0, len(raw) - 1))] = data.draw(st.integers(0, 255))
    else:
        tokens = whole.decode().split(" ")
        i = data.draw(st.integers(0, len(tokens) - 1))
        tokens[i] = data.draw(st.sampled_from(["0", "-1", "1e308", "x", "", "\n", "99", "3.5", "nan", "0 0", "-0"]))
        raw = " ".join(tokens).encode()
    f.write_bytes(bytes(raw))
    try:
        ds = load_dataset(root)
    except UserError as e:
        assert "\n" not in str(e)
        return
    finally:
        f.write_bytes(whole)
    assert_usable(ds)


# ------------------------------------------------------------------------------------ COLMAP rigs and frames

RIG_OFFSET = np.array([0.5, 0.0, 0.0])
"""Camera 2's position in the rig: camera 1's frame shifted along its x axis."""


def pose_tokens(w2c) -> str:
    return " ".join(f"{x:.17g}" for x in [*qvec_from_rotmat(w2c[:3, :3]), *w2c[:3, 3]])


def write_colmap_rig_text(root):
    """A text model of a two-camera rig as COLMAP >= 3.12 writes one: rig 1 holds camera 1 (its reference) and
    camera 2, RIG_OFFSET from it; frame 1 holds images 1 and 2 (one of each camera), frame 2 image 3 (camera 1);
    images.txt repeats each image's pose. Returns the sparse folder and each image's world-to-camera, composed
    here from the ring's poses and the offset."""
    ring = ring_w2cs()
    sparse = write_colmap_text(root, ring)
    offset = np.eye(4)
    offset[:3, 3] = RIG_OFFSET
    w2cs = [ring[0], offset @ ring[0], ring[2]]
    (sparse / "cameras.txt").write_text("1 PINHOLE 64 48 50 52 31 23\n2 PINHOLE 64 48 40 42 30 22\n")
    (sparse / "images.txt").write_text("".join(f"{i + 1} {pose_tokens(m)} {cam} img{i}.png\n\n"
                                               for i, (m, cam) in enumerate(zip(w2cs, (1, 2, 1)))))
    (sparse / "rigs.txt").write_text("# rigs\n1 2 CAMERA 1 CAMERA 2 1 1 0 0 0 0.5 0 0\n")
    (sparse / "frames.txt").write_text(f"# frames\n1 1 {pose_tokens(ring[0])} 2 CAMERA 1 1 CAMERA 2 2\n"
                                       f"2 1 {pose_tokens(ring[2])} 1 CAMERA 1 3\n")
    return sparse, w2cs


def as_binary(sparse) -> None:
    import pycolmap

    rec = pycolmap.Reconstruction(str(sparse))
    for f in sparse.iterdir():
        f.unlink()
    rec.write_binary(str(sparse))


@pytest.fixture
def colmap_rig(tmp_path):
    return tmp_path, *write_colmap_rig_text(tmp_path)


@pytest.mark.parametrize("binary", [False, True])
def test_a_colmap_rig_loads_with_its_sensor_poses(colmap_rig, binary):
    """pycolmap places image 2 by its frame and its camera's pose in the rig (images.txt's copy agrees)."""
    root, sparse, w2cs = colmap_rig
    if binary:
        as_binary(sparse)
        assert {f.name for f in sparse.iterdir()} >= {"rigs.bin", "frames.bin"}
    ds = load_dataset(root)
    assert [c.name for c in ds.cameras] == ["img0", "img1", "img2"]
    for cam, w2c in zip(ds.cameras, w2cs):
        np.testing.assert_allclose(cam.world_to_camera, w2c, atol=1e-9)
    assert (ds.cameras[1].fx, ds.cameras[1].cx) == (40, 30) and (ds.cameras[2].fx, ds.cameras[2].cx) == (50, 31)


def test_bonsai_as_text_with_rigs_and_frames_loads_with_colmaps_poses(tmp_path):
    """A real COLMAP 3.12 model (../shared/data/bonsai: rigs.bin, frames.bin) written as text by pycolmap, without
    its 2D points (a million, and not what this is about): every view where pycolmap puts it."""
    import pycolmap

    bonsai = SHARED / "data" / "bonsai"
    if not (bonsai / "sparse" / "0" / "frames.bin").exists():
        pytest.skip("../shared/data/bonsai is not available")
    sparse = tmp_path / "sparse" / "0"
    sparse.mkdir(parents=True)
    (tmp_path / "images").symlink_to(bonsai / "images")
    rec = pycolmap.Reconstruction(str(bonsai / "sparse" / "0"))
    rec.write_text(str(sparse))
    lines = (sparse / "images.txt").read_text().splitlines()
    data = [no for no, line in enumerate(lines) if line and not line.startswith("#")]
    for no in data[1::2]:  # each image's POINTS2D line, and the tracks that name them
        lines[no] = ""
    (sparse / "images.txt").write_text("\n".join(lines) + "\n")
    points = [" ".join(line.split()[:8]) for line in (sparse / "points3D.txt").read_text().splitlines()
              if line and not line.startswith("#")]
    (sparse / "points3D.txt").write_text("\n".join(points) + "\n")
    assert (sparse / "rigs.txt").exists() and len((sparse / "frames.txt").read_text().splitlines()) == 3 + 73
    ds = load_dataset(tmp_path)
    expected = {Path(im.name).stem: im.cam_from_world().matrix() for im in rec.images.values()}
    assert len(ds.cameras) == len(expected) == 73
    for cam in ds.cameras:
        np.testing.assert_allclose(cam.world_to_camera[:3], expected[cam.name], atol=1e-12)


@pytest.mark.parametrize("name, old, new, fragments", [
    # what pycolmap did with each: a C++ check's text naming neither file nor line, an unordered_map error,
    # 'bad optional access' raised when the pose was asked for (a traceback), or a silently different model
    ("rigs", "1 2 CAMERA", "1 x CAMERA", ["rigs.txt: line 2: rig 1's NUM_SENSORS: 'x' is not a count"]),
    ("rigs", "1 2 CAMERA", "1 -2 CAMERA", ["rigs.txt: line 2: rig 1's NUM_SENSORS: '-2' is not a count"]),
    ("rigs", "1 2 CAMERA 1 CAMERA 2 1 1 0 0 0 0.5 0 0", "1 2 CAMERA 1 CAMERA",
     ["rigs.txt: line 2: rig 1 has NUM_SENSORS 2, but the line ends inside rig 1's sensor 2 (TYPE ID HAS_POSE)"]),
    ("rigs", "0.5 0 0\n", "0.5 0\n", ["rigs.txt: line 2: rig 1 has NUM_SENSORS 2, but the line ends inside rig 1's "
                                      "sensor 2's pose"]),
    ("rigs", "1 2 CAMERA", "1 1 CAMERA", ["rigs.txt: line 2: rig 1: 10 values follow its sensors (NUM_SENSORS 1"]),
    ("rigs", "CAMERA 2 1", "LIDAR 2 1", ["rigs.txt: line 2: rig 1's sensor 2: sensor type 'LIDAR' is not one of"]),
    ("rigs", "CAMERA 2 1 1 0", "CAMERA 2 1 0 0", ["rigs.txt: line 2: rig 1's sensor 2's pose: its quaternion",
                                                   "is zero"]),
    ("rigs", "CAMERA 2 1 1 0", "CAMERA 2 1 2 0", ["rigs.txt: line 2: rig 1's sensor 2's pose: its quaternion",
                                                   "has norm 2"]),
    ("rigs", "CAMERA 2 1 1 0 0 0 0.5 0 0", "CAMERA 2 0", ["rigs.txt: line 2: damaged COLMAP file: rig 1 holds camera "
                                                          "2 without its pose in the rig (HAS_POSE 0)"]),
    ("rigs", "CAMERA 2 1 1", "CAMERA 2 2 1", ["rigs.txt: line 2: rig 1's sensor 2: HAS_POSE '2' is not 0 or 1"]),
    ("rigs", "CAMERA 1 CAMERA 2", "CAMERA 1 CAMERA 1", ["rigs.txt: line 2: rig 1 holds sensor CAMERA 1 twice"]),
    ("rigs", "CAMERA 1 CAMERA 2", "CAMERA 7 CAMERA 2", ["rigs.txt: line 2: damaged COLMAP file: rig 1 names camera 7, "
                                                        "which cameras.txt does not hold"]),
    ("rigs", "1 2 CAMERA 1 CAMERA 2 1 1 0 0 0 0.5 0 0", "", ["frames.txt: line 2: damaged COLMAP file: frame 1 "
                                                             "names rig 1, which rigs.txt does not hold"]),
    ("frames", "\n1 1 ", "\n1 9 ", ["frames.txt: line 2: damaged COLMAP file: frame 1 names rig 9"]),
    ("frames", "\n2 1 ", "\n1 1 ", ["frames.txt: line 3: frame 1 appears twice"]),
    ("frames", "\n2 1 ", "\n-2 1 ", ["frames.txt: line 3: frame: '-2' is not an id (an integer from 0 to "]),
    ("frames", "\n2 1 ", "\n99999999999 1 ", ["frames.txt: line 3: frame: '99999999999' is not an id"]),
    ("frames", " 2 CAMERA 1 1 CAMERA 2 2", " 2 CAMERA 1 1 CAMERA 2",
     ["frames.txt: line 2: frame 1 has NUM_DATA_IDS 2, 6 values (TYPE SENSOR_ID DATA_ID each), but 5 follow it"]),
    ("frames", " 2 CAMERA 1 1 CAMERA 2 2", " 1 CAMERA 1 1 CAMERA 2 2", ["frames.txt: line 2: frame 1 has "
                                                                       "NUM_DATA_IDS 1, 3 values", "but 6 follow"]),
    ("frames", " 1 CAMERA 1 3", " 0", ["images.txt: damaged COLMAP file: image 3 is in no frame of frames.txt"]),
    ("frames", " 1 CAMERA 1 3", " 1 CAMERA 1 9", ["frames.txt: line 3: damaged COLMAP file: frame 2 names image 9, "
                                                  "which images.txt does not hold"]),
    ("frames", " 1 CAMERA 1 3", " 1 CAMERA 1 1", ["frames.txt: line 3: damaged COLMAP file: image 1 is in frame 2 "
                                                  "and frame 1"]),
    ("frames", "CAMERA 2 2", "CAMERA 1 2", ["frames.txt: line 2: damaged COLMAP file: frame 1 holds image 2 as camera "
                                            "1's, but images.txt gives it camera 2"]),
    ("frames", "CAMERA 2 2", "camera 2 2", ["frames.txt: line 2: frame 1's data id: sensor type 'camera' is not"]),
    ("frames", " 1 CAMERA 1 3", " 1 CAMERA 7 3", ["frames.txt: line 3: damaged COLMAP file: frame 2 names sensor 7, "
                                                  "which rig 1 lacks"]),
    ("frames", " 1 CAMERA 1 3", " 1 CAMERA 2 3", ["frames.txt: line 3: damaged COLMAP file: frame 2 holds image 3 as "
                                                  "camera 2's, but images.txt gives it camera 1"]),
])
def test_bad_rigs_and_frames_txt_name_the_file_and_line(colmap_rig, name, old, new, fragments):
    root, sparse, _ = colmap_rig
    replace_in(sparse / f"{name}.txt", old, new)
    raises_user_error(root, str(sparse) + "/", *fragments)


@pytest.mark.parametrize("name, index, fragments", [
    ("frames", 7, ["image 1's pose is not the one frames.txt gives it (frame 1)"]),  # TY
    ("frames", 8, ["image 1's pose is not the one frames.txt gives it (frame 1)"]),  # TZ
    ("rigs", 11, ["image 2's pose is not the one frames.txt gives it (frame 1)"]),  # camera 2's TX in the rig
    ("frames", 3, ["frames.txt: line 2: frame 1's pose: its quaternion QW QX QY QZ has norm"]),  # QX
])
def test_a_pose_edited_in_frames_txt_or_images_txt_is_refused_not_taken(colmap_rig, name, index, fragments):
    """COLMAP takes an image's pose from its frame (and its camera's pose in the rig) and ignores images.txt's
    copy: one changed there, or a frames.txt from another model, would move a view without a word."""
    root, sparse, _ = colmap_rig
    path = sparse / f"{name}.txt"
    lines = path.read_text().splitlines()
    tokens = lines[1].split()
    tokens[index] = repr(float(tokens[index]) + 0.01)
    lines[1] = " ".join(tokens)
    path.write_text("\n".join(lines) + "\n")
    message = raises_user_error(root, *fragments)
    if "images.txt" in message:
        assert message.startswith(str(sparse / "images.txt")), message
        assert "remove rigs.txt and frames.txt to take the poses from images.txt" in message
        (sparse / "rigs.txt").unlink()
        (sparse / "frames.txt").unlink()
        assert len(load_dataset(root).cameras) == 3  # as the message says: images.txt's poses, without the rig


@pytest.mark.parametrize("binary", [False, True])
@pytest.mark.parametrize("missing", ["rigs", "frames"])
def test_rigs_without_frames_or_frames_without_rigs_is_refused(colmap_rig, binary, missing):
    root, sparse, _ = colmap_rig
    if binary:
        as_binary(sparse)
    suffix = ".bin" if binary else ".txt"
    (sparse / f"{missing}{suffix}").unlink()
    raises_user_error(root, f"{sparse / (missing + suffix)}: missing beside")


def test_a_binary_rig_camera_without_its_pose_is_named_not_a_traceback(colmap_rig):
    """rigs.bin with HAS_POSE 0 for camera 2: pycolmap raised 'bad optional access' when asked for image 2's pose."""
    root, sparse, _ = colmap_rig
    as_binary(sparse)
    raw = bytearray((sparse / "rigs.bin").read_bytes())
    at = 8 + 8 + 8 + 8  # the rig count, rig id and sensor count, the reference sensor; then camera 2's type and id
    assert raw[at] == 1
    raw[at:at + 57] = b"\0"  # HAS_POSE 0, and no pose
    (sparse / "rigs.bin").write_bytes(bytes(raw))
    raises_user_error(root, f"{sparse / 'rigs.bin'}: damaged COLMAP file: rig 1 holds camera 2 without its pose")


@pytest.fixture(scope="module")
def colmap_rig_models(tmp_path_factory):
    """The rig model in text and in binary, and the cameras it loads as."""
    text = tmp_path_factory.mktemp("rig_text")
    write_colmap_rig_text(text)
    binary = tmp_path_factory.mktemp("rig_binary")
    shutil.copytree(text, binary, dirs_exist_ok=True)
    as_binary(binary / "sparse" / "0")
    return {"text": text, "binary": binary}, load_dataset(text).cameras


@FUZZ
@given(data=st.data())
def test_colmap_rigs_and_frames_fuzz(colmap_rig_models, data):
    """rigs and frames (text or binary) with a token replaced, a line dropped or repeated, bytes changed, or cut
    anywhere: one UserError naming the file, or the very model the unbroken files give (every pose there is pinned
    by images.txt's copy, so nothing in these two files may move a view)."""
    models, cameras = colmap_rig_models
    kind = data.draw(st.sampled_from(["text", "binary"]))
    root = models[kind]
    name = data.draw(st.sampled_from(["rigs", "frames"])) + (".txt" if kind == "text" else ".bin")
    f = root / "sparse" / "0" / name
    whole = f.read_bytes()
    how = data.draw(st.sampled_from(["cut", "token", "line"] if kind == "text" else ["cut", "bytes"]))
    event(f"{name} {how}")
    if how == "cut":
        raw = whole[:data.draw(st.integers(0, len(whole) - 1))]
    elif how == "bytes":
        raw = bytearray(whole)
        for _ in range(data.draw(st.integers(1, 4))):
            raw[data.draw(st.integers(0, len(raw) - 1))] = data.draw(st.integers(0, 255))
    elif how == "token":
        tokens = whole.decode().split(" ")
        i = data.draw(st.integers(0, len(tokens) - 1))
        tokens[i] = data.draw(st.sampled_from(["0", "-1", "1", "2", "1e308", "x", "", "\n", "99", "3.5", "nan",
                                               "0 0", "-0", "CAMERA", "IMU", "4294967295"]))
        raw = " ".join(tokens).encode()
    else:
        lines = whole.decode().splitlines(keepends=True)
        i = data.draw(st.integers(0, len(lines) - 1))
        lines[i:i + 1] = [] if data.draw(st.booleans()) else [lines[i], lines[i]]
        raw = "".join(lines).encode()
    f.write_bytes(bytes(raw))
    try:
        ds = load_dataset(root)
    except UserError as e:
        assert "\n" not in str(e) and str(root / "sparse" / "0") in str(e), str(e)
        return
    finally:
        f.write_bytes(whole)
    assert [c.name for c in ds.cameras] == [c.name for c in cameras]
    for got, want in zip(ds.cameras, cameras):
        np.testing.assert_allclose(got.world_to_camera, want.world_to_camera, atol=1e-4)
        assert (got.fx, got.fy, got.cx, got.cy) == (want.fx, want.fy, want.cx, want.cy)


# ---------------------------------------------------------------------------------------------- PLY values

def ply_with(path, row, **values):
    """A small INRIA PLY (20 Gaussians, SH degree 1) with ``values`` (field: value) written into ``row``."""
    write_inria_with_plyfile(path, n=20, degree=1)
    data = PlyData.read(str(path))["vertex"].data.copy()
    for field, value in values.items():
        data[field][row] = value
    PlyData([PlyElement.describe(data, "vertex")]).write(str(path))
    return path


@pytest.mark.parametrize("values, fragments", [
    ({"scale_1": 200.0}, ["field 'scale_1': row 3 has log-scale 200", "overflows float32"]),
    ({"scale_0": 45.0}, ["field 'scale_0': row 3 has log-scale 45"]),
    ({f"rot_{k}": 1e-30 for k in range(4)}, ["fields 'rot_0..3': row 3 is the quaternion (1e-30, 1e-30",
                                              "does not normalise in float32"]),
    ({"rot_2": 1e30}, ["fields 'rot_0..3': row 3"]),
    ({"opacity": np.inf}, ["field 'opacity' has NaN or infinite values (in float32), first in row 3"]),
])
def test_ply_values_a_stage_cannot_use_are_refused(tmp_path, values, fragments):
    path = ply_with(tmp_path / "bad.ply", 3, **values)
    with pytest.raises(UserError) as e:
        read_ply(path)
    for fragment in [str(path), *fragments]:
        assert fragment in str(e.value), str(e.value)


def test_ply_log_scales_just_below_the_limit_are_kept(tmp_path):
    assert np.isfinite(read_ply(ply_with(tmp_path / "big.ply", 3, scale_2=43.0)).covariances.numpy()).all()


@FUZZ
@given(values=st.lists(st.floats(width=32, allow_nan=False, allow_infinity=False), min_size=7, max_size=7))
def test_ply_value_fuzz_reads_only_usable_gaussians(tmp_path_factory, values):
    """Any finite float32 scale and rotation: refused with a UserError, or the covariances are finite."""
    names = ["scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    path = ply_with(tmp_path_factory.mktemp("v") / "v.ply", 1, **dict(zip(names, values)))
    try:
        cloud = read_ply(path)
    except UserError:
        return
    assert np.isfinite(cloud.covariances.numpy()).all() and np.isfinite(cloud.rotations.numpy()).all()


def dgs(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "decoupled_gaussian.cli", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout)


def test_dgs_info_and_import_ply_refuse_unusable_gaussians(tmp_path):
    """Both report the file, the field and the row; import-ply writes nothing (no all-NaN scene.ply)."""
    bad = ply_with(tmp_path / "bad.ply", 7, scale_1=200.0)
    out = dgs("info", bad)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert str(bad) in out.stderr and "scale_1" in out.stderr and "row 7" in out.stderr
    write_transforms(tmp_path / "data")
    out = dgs("import-ply", bad, tmp_path / "data", tmp_path / "ws")
    assert out.returncode == 2 and "Traceback" not in out.stderr and "row 7" in out.stderr, out.stderr
    assert not list((tmp_path / "ws").rglob("*.ply")) if (tmp_path / "ws").exists() else True


# ------------------------------------------------------------------ bad values accepted, wrong blame (9, 10)

def refused(capsys, argv, *fragments) -> str:
    """``dgs argv``, in this process, ends with exit 2 and one line holding every fragment; returns that line."""
    assert main(["--quiet", *map(str, argv)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err, err
    for fragment in fragments:
        assert str(fragment) in err, err
    return err


@pytest.fixture(scope="module")
def little_plane(tmp_path_factory):
    log.set_quiet(True)
    return plane_dataset(tmp_path_factory.mktemp("little_plane"), n_views=4, res=24, init_points=100)


@pytest.mark.parametrize("flags, fragments", [
    (["--iterations", "-5"], ["iterations", "-5"]),
    (["--resolution-scale", "0"], ["--resolution-scale", "0"]),
    (["--resolution-scale", "nan"], ["--resolution-scale", "nan"]),
])
def test_prepare_refuses_steps_and_scales_it_cannot_train(little_plane, tmp_path, capsys, flags, fragments):
    refused(capsys, ["prepare", little_plane, tmp_path / "ws", *flags], *fragments)
    assert not (tmp_path / "ws" / "gaussians").exists()


def test_import_ply_refuses_negative_flatten_iterations(little_plane, tmp_path, capsys):
    ply = tmp_path / "in.ply"
    write_inria_with_plyfile(ply, 20)
    refused(capsys, ["import-ply", ply, little_plane, tmp_path / "ws", "--flatten-iterations", "-3"],
                    "--flatten-iterations", "-3")
    assert not (tmp_path / "ws" / "gaussians").exists()


@pytest.fixture(scope="module")
def label_scene(tmp_path_factory):
    log.set_quiet(True)
    return object_scene(tmp_path_factory.mktemp("labels"), n_views=4, res=48, sphere_points=200)


def write_masks_like(scene, folder, make) -> None:
    """One mask per view: ``make(ground-truth 0/1 mask)``."""
    folder.mkdir()
    for cam in scene.cameras:
        cv2.imwrite(str(folder / f"{cam.name}.png"), make(cv2.imread(str(cam.mask_path), cv2.IMREAD_UNCHANGED)))


def test_masks_of_another_aspect_ratio_name_the_mask_not_a_click(label_scene, tmp_path, capsys):
    """Resized to the view they would be stretched (the object moved); nobody clicked, so no click is blamed."""
    masks = tmp_path / "masks"
    write_masks_like(label_scene, masks, lambda m: cv2.resize(m, (m.shape[1] // 2, m.shape[0] // 3),
                                                              interpolation=cv2.INTER_NEAREST))
    err = refused(capsys, ["segment", label_scene.workspace, "--masks", masks, "--iterations", "5"],
                          masks, "24x16", "48x48", "aspect")
    assert "click" not in err


def test_masks_of_the_same_aspect_at_another_size_are_resampled(label_scene, tmp_path):
    masks = tmp_path / "masks"
    write_masks_like(label_scene, masks, lambda m: cv2.resize(m, (96, 96), interpolation=cv2.INTER_NEAREST))
    cam = label_scene.cameras[0]
    truth = cv2.imread(str(cam.mask_path), cv2.IMREAD_UNCHANGED)
    loaded = load_mask(replace(cam, mask_path=masks / f"{cam.name}.png"))
    assert loaded.shape == truth.shape and (loaded == truth).mean() > 0.99


def test_greyscale_masks_read_as_hundreds_of_classes_are_named(label_scene, tmp_path, capsys):
    """A greyscale or anti-aliased image is no label map: every grey level would be a class of its own."""
    masks = tmp_path / "masks"

    def greyscale(m):
        grey = (np.arange(m.size).reshape(m.shape) % 256).astype(np.uint8)
        grey[m > 0] = 255
        return grey

    write_masks_like(label_scene, masks, greyscale)
    main(["--quiet", "segment", str(label_scene.workspace), "--masks", str(masks), "--iterations", "5"])
    err = capsys.readouterr().err
    assert str(masks) in err and "256 distinct values" in err, err


@pytest.mark.parametrize("resolution", [2, 8])
def test_a_tsdf_too_coarse_is_named_not_the_masks(tmp_path, capsys, resolution):
    ws = write_workspace(tmp_path, ball_on_plane(views=4, res=32))
    err = refused(capsys, ["decouple", ws, "--tsdf-resolution", resolution], "tsdf_resolution",
                          resolution)
    assert "masks" not in err


def test_a_tsdf_too_fine_for_any_machine_is_refused_with_its_size(tmp_path, capsys):
    """100000³ voxels would be 4.8e16 bytes: one line naming the flag and the estimate, before any output."""
    ws = write_workspace(tmp_path, ball_on_plane(views=4, res=32))
    refused(capsys, ["decouple", ws, "--tsdf-resolution", 100000], "--tsdf-resolution", "100000",
            "4.8e+07 GB", "at most 1024")
    assert not (ws / "restore").exists()


def test_a_tsdf_larger_than_the_free_memory_is_refused(monkeypatch):
    """Within the bound, the TSDF must also fit what the host has free: 1024³ (51.5 GB) does not fit 10 GB, 512³
    (6.4 GB) does."""
    from decoupled_gaussian import runtime
    from decoupled_gaussian.restore.config import DecoupleConfig

    monkeypatch.setattr(runtime, "available_memory", lambda device: (10 * 10**9, "a test's figure"))
    with pytest.raises(UserError, match=r"--tsdf-resolution\) 1024 needs about 51.5 GB .*10 GB free \(a test's"):
        DecoupleConfig(tsdf_resolution=1024).validate()
    DecoupleConfig(tsdf_resolution=512).validate()


def test_the_tsdf_estimate_is_what_open3d_allocates():
    """Open3D makes (and zeroes) the whole volume at once: the process grows by TSDF_VOXEL_BYTES a voxel.

    Measured in a fresh process with malloc's defaults: under ``runtime.keep_freed_memory`` (this process's,
    from conftest) the volume may land on heap pages already resident, and the growth would understate it."""
    from decoupled_gaussian.restore.config import DecoupleConfig

    config = DecoupleConfig(tsdf_resolution=160)
    code = f"""
from pathlib import Path
import open3d as o3d
def resident():
    return int(Path("/proc/self/statm").read_text().split()[1]) * 4096
before = resident()
volume = o3d.pipelines.integration.UniformTSDFVolume(length=1.0, resolution={config.tsdf_resolution},
    sdf_trunc=0.04, color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8)
print(resident() - before)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-500:]
    grown = int(out.stdout.strip().splitlines()[-1])
    assert 0.97 < grown / config.tsdf_bytes() < 1.03, (grown, config.tsdf_bytes())


@pytest.mark.parametrize("config, fragments", [
    ({"inpaint_dilation": 100_001}, ["inpaint_dilation 100001", "1e+10-byte kernel", "at most 4096"]),
    ({"ransac_iterations": 10**9}, ["ransac_iterations 1000000000", "300 GB", "at most 1000000"]),
])
def test_sizes_that_allocate_up_front_have_an_upper_bound(config, fragments):
    """A dilation square's kernel is size² bytes, RANSAC draws all its trials at once: a value that would ask for
    gigabytes is one line, not a MemoryError."""
    from decoupled_gaussian.restore.config import DecoupleConfig
    from decoupled_gaussian.segment.config import SegmentConfig

    cls = DecoupleConfig if "inpaint_dilation" in config else SegmentConfig
    with pytest.raises(UserError) as e:
        cls(**config).validate()
    assert "\n" not in str(e.value) and all(f in str(e.value) for f in fragments), str(e.value)
    cls(**{k: 4096 if k == "inpaint_dilation" else 10**6 for k in config}).validate()


# ---------------------------------------------------------------- fuzzing --settings, bench suites, masks

RUN_SIZE_KEYS = [f.name for f in dataclasses.fields(RunSize)]


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    root = tmp_path_factory.mktemp("capture")
    write_transforms(root)
    return root


@FUZZ
@given(doc=st.one_of(st.dictionaries(st.sampled_from([*RUN_SIZE_KEYS, "bogus"]), json_values, max_size=4),
                     st.dictionaries(st.sampled_from(RUN_SIZE_KEYS), st.integers(-3, 10**9), max_size=4),
                     json_values))
def test_settings_fuzz_plans_only_usable_sizes(capture, tmp_path_factory, capsys, doc):
    """``dgs run --settings FILE --plan-only``: exit 2 with one line, or a plan of sizes every stage takes."""
    path = tmp_path_factory.mktemp("settings") / "settings.json"
    path.write_text(json.dumps(doc))
    code = main(["--quiet", "run", str(capture), str(path.parent / "out"), "--click", "0:1,1", "--settings",
                 str(path), "--plan-only"])
    err = capsys.readouterr().err
    if code == 2:
        assert err.count("\n") == 1 and "Traceback" not in err, err
        return
    assert code == 0
    size = dataclasses.replace(RunSize(), **doc)
    for name in RUN_SIZE_KEYS:
        value = getattr(size, name)
        assert type(value) is int and value >= 0, (name, value)
    for config in (size.prepare_config(), size.segment_config(), size.decouple_config()):
        config.validate()


SUITE_SECTIONS = ["scene", "drop", "gt_object", "eval", "prepare", "segment", "decouple"]


def suite_document(data):
    """A suite that is valid, then broken in one place: a value, a key, or the structure."""
    doc = copy.deepcopy(SMALL_SUITE)
    where = data.draw(st.sampled_from(["value", "key", "structure", "top"]))
    if where == "value":
        section = data.draw(st.sampled_from(SUITE_SECTIONS))
        fields = [f.name for f in dataclasses.fields(_stage_sections()[section])]
        target = data.draw(st.sampled_from([doc["defaults"], doc["cases"][0]]))
        target.setdefault(section, {})[data.draw(st.sampled_from(fields))] = data.draw(json_values)
    elif where == "key":
        section = data.draw(st.sampled_from([*SUITE_SECTIONS, "bogus"]))
        doc["cases"][0].setdefault(section, {})[data.draw(st.text(max_size=8))] = data.draw(json_values)
    elif where == "structure":
        key = data.draw(st.sampled_from(["methods", "defaults", "cases", "name"]))
        doc[key] = data.draw(json_values)
    else:
        doc = data.draw(json_values)
    return doc


SMALL_SUITE = {"name": "small", "methods": ["ours"],
               "defaults": {"prepare": {"iterations": 40}, "decouple": {"tsdf_resolution": 24}},
               "cases": [{"name": "duck_table", "scene": {"objects": ["duck"], "support": "table"}}]}


@FUZZ
@given(data=st.data())
def test_bench_suite_fuzz_raises_only_user_error(tmp_path_factory, data):
    """What load_suite accepts, every case's every section builds and validates."""
    path = tmp_path_factory.mktemp("suite") / "suite.json"
    path.write_text(json.dumps(suite_document(data)))
    try:
        suite = load_suite(path)
    except UserError as e:
        assert "\n" not in str(e)
        return
    for case in suite.cases:
        for section in SUITE_SECTIONS:
            config = case.config(section)
            if hasattr(config, "validate"):
                config.validate()
            for f in dataclasses.fields(config):
                value = getattr(config, f.name)
                assert not (isinstance(value, float) and not math.isfinite(value)), (section, f.name, value)


def mask_file(data, path) -> None:
    """A mask of any size, depth and channel count, or bytes that are no image."""
    kind = data.draw(st.sampled_from(["image", "garbage"]))
    if kind == "garbage":
        path.write_bytes(data.draw(st.binary(max_size=64)))
        return
    h, w = data.draw(st.integers(1, 40)), data.draw(st.integers(1, 40))
    dtype = data.draw(st.sampled_from([np.uint8, np.uint16]))
    channels = data.draw(st.sampled_from([0, 3, 4]))
    shape = (h, w) if channels == 0 else (h, w, channels)
    seed = data.draw(st.integers(0, 2**32 - 1))
    top = data.draw(st.sampled_from([1, 2, 255, int(np.iinfo(dtype).max)]))
    cv2.imwrite(str(path), np.random.default_rng(seed).integers(0, top + 1, shape).astype(dtype))


@FUZZ
@given(data=st.data())
def test_mask_fuzz_reads_label_maps_of_the_view_or_user_error(tmp_path_factory, data):
    """Any mask file gives a label map of the view's size (non-negative integers), or one UserError."""
    folder = tmp_path_factory.mktemp("mask")
    path = folder / "view.png"
    mask_file(data, path)
    cam = Camera(name="view", width=20, height=20, fx=20.0, fy=20.0, cx=10.0, cy=10.0,
                 world_to_camera=np.eye(4), mask_path=path)
    try:
        labels = load_mask(cam)
    except UserError as e:
        assert "\n" not in str(e) and str(path) in str(e)
        return
    assert labels.shape == (20, 20) and labels.dtype == np.int64 and labels.min() >= 0


# ------------------------------------------------------------------------- fuzzing the simulation config

WORLD_SIM = {"units": "world", "metres_per_unit": 0.5, "material": "jelly", "E": 2e5, "nu": 0.3, "density": 200,
             "n_grid": 32, "substep_dt": 2e-4, "frame_dt": 0.02, "frame_num": 20, "g": [0, 0, -9.8],
             "cfl_safety": 0.8, "sim_area": [-1, 1, -1, 1, -0.5, 1.5],
             "materials": [{}, {"material": "plasticine", "yield_stress": 2e3,
                                "melting": {"start_time": 0.1, "end_time": 0.3, "E_end": 1e4}}],
             "boundary_conditions": [{"type": "bounding_box", "padding": 3, "surface": "sticky"},
                                     {"type": "object_impulse", "force": [1, 0, 0], "num_dt": 5, "object": 1}]}
OFFICIAL_SIM = {"material": "metal", "E": 1e6, "nu": 0.3, "density": 1000, "rotation_degree": [90.0],
                "rotation_axis": [0], "z_offset": 0.1, "particle_filling": {"n_grid": 64, "visualize": False},
                "mpm_space_viewpoint_center": [1, 1, 1], "mpm_space_vertical_upward_axis": [0, 0, 1],
                "show_hint": False}


def finite_everywhere(value, where="config") -> None:
    """Every number in a parsed config (dataclasses, tuples, lists, dicts, all the way down) is finite."""
    if dataclasses.is_dataclass(value):
        for f in dataclasses.fields(value):
            finite_everywhere(getattr(value, f.name), f"{where}.{f.name}")
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            finite_everywhere(v, f"{where}[{i}]")
    elif isinstance(value, dict):
        for k, v in value.items():
            finite_everywhere(v, f"{where}.{k}")
    elif isinstance(value, float):
        assert math.isfinite(value), (where, value)


config_numbers = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**13, 10**13),
                           st.sampled_from([0, 1, -1, 2, 0.5, 1e-300, 1e-12, 1e12, 1e308]))


def number_at_a_key(doc, data):
    """``doc`` (a dict) with one of its own keys, or a key of one of its boundary conditions, given a number: the
    document's structure stays valid and only the value is wrong (or extreme)."""
    if not isinstance(doc, dict) or not doc:
        return doc
    bcs = doc.get("boundary_conditions")
    conditions = [bc for bc in bcs if isinstance(bc, dict)] if isinstance(bcs, list) else []
    target = data.draw(st.sampled_from([doc, *conditions]))
    keys = sorted(k for k in target if k != "type")
    if keys:
        target[data.draw(st.sampled_from(keys))] = data.draw(config_numbers)
    return doc


@FUZZ
@given(data=st.data())
def test_simulation_config_fuzz_raises_only_user_error(tmp_path_factory, data):
    """Valid configs (PhysGaussian's, ours in world units, an official one) broken in up to three places, or no
    config at all, read from a file: one UserError, or a config whose every number is finite and in range."""
    from decoupled_gaussian.simulate.checks import MAX_FRAMES, MAX_SUBSTEPS
    from decoupled_gaussian.simulate.config import load_config
    from test_mpm_config import PHYSGAUSSIAN_STYLE

    doc = copy.deepcopy(data.draw(st.sampled_from([PHYSGAUSSIAN_STYLE, WORLD_SIM, OFFICIAL_SIM])))
    for _ in range(data.draw(st.integers(1, 3))):
        doc = mutate_document(doc, data) if data.draw(st.booleans()) else number_at_a_key(doc, data)
    path = tmp_path_factory.mktemp("sim") / "sim.json"
    path.write_text(json.dumps(doc))
    try:
        cfg = load_config(path)
    except UserError as e:
        assert "\n" not in str(e) and str(path) in str(e), str(e)
        event("refused")
        return
    event("accepted")
    finite_everywhere(cfg)
    o = cfg.options
    assert o.n_grid >= 8 and o.dt > 0 and o.grid_lim > 0 and cfg.frame_dt > 0 and cfg.frame_num >= 1
    assert cfg.frame_num * round(cfg.frame_dt / o.dt) <= MAX_SUBSTEPS and cfg.frame_num <= MAX_FRAMES
    for i, m in enumerate(cfg.materials):
        m.validate(f"materials[{i}]")
    for bc in cfg.boundary_conditions:
        assert getattr(bc, "start_time", 0.0) < cfg.frame_num * cfg.frame_dt
        assert getattr(bc, "padding", 0) <= o.n_grid // 2 - 2
    if cfg.sim_area is not None:
        assert all(cfg.sim_area[2 * i] < cfg.sim_area[2 * i + 1] for i in range(3))
