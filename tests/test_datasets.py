import json
import math
import subprocess
import sys

import cv2
import numpy as np
import pytest

from decoupled_gaussian.cameras import Camera, closest_point_to_axes, look_at
from decoupled_gaussian.errors import UserError
from decoupled_gaussian.io.dataset import write_dataset
from decoupled_gaussian.io.images import load_image
from decoupled_gaussian.io.load import load_dataset


def ring_c2w_opengl(n=6, radius=3.0, height=1.0):
    """OpenGL camera-to-world poses on a ring, all looking at the origin (built without our code)."""
    out = []
    for i in range(n):
        a = 2 * math.pi * i / n
        eye = np.array([radius * math.cos(a), radius * math.sin(a), height])
        back = eye / np.linalg.norm(eye)  # OpenGL camera looks down -z, so +z points back
        right = np.cross([0, 0, 1.0], back)
        right /= np.linalg.norm(right)
        up = np.cross(back, right)
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, up, back, eye
        out.append(m)
    return out


def write_transforms(root, frames_extra=None, top=None, n=6, w=64, h=48, downscale_dirs=()):
    (root / "images").mkdir(parents=True, exist_ok=True)
    frames = []
    for i, m in enumerate(ring_c2w_opengl(n)):
        cv2.imwrite(str(root / "images" / f"{i:03d}.png"), np.full((h, w, 3), 40 * i % 255, np.uint8))
        for f in downscale_dirs:
            (root / f"images_{f}").mkdir(exist_ok=True)
            cv2.imwrite(str(root / f"images_{f}" / f"{i:03d}.png"), np.zeros((h // f, w // f, 3), np.uint8))
        frames.append({"file_path": f"images/{i:03d}.png", "transform_matrix": m.tolist(), **(frames_extra or {})})
    data = {"w": w, "h": h, "frames": frames, **(top or {"fl_x": 50.0, "fl_y": 52.0, "cx": 31.0, "cy": 23.0})}
    (root / "transforms.json").write_text(json.dumps(data))
    return root


def test_transforms_opengl_to_opencv(tmp_path):
    ds = load_dataset(write_transforms(tmp_path))
    assert len(ds.cameras) == 6
    for cam in ds.cameras:
        uv, z = cam.project(np.zeros((1, 3)))  # every camera looks at the origin
        assert z[0] > 0
        np.testing.assert_allclose(uv[0], [cam.cx, cam.cy], atol=1e-9)
        uv, z = cam.project(np.array([[0, 0, 0.5]]))  # world up is image up (smaller v)
        assert uv[0, 1] < cam.cy


def test_camera_angle_fallback_and_downscale(tmp_path):
    write_transforms(tmp_path, top={"camera_angle_x": 1.0}, downscale_dirs=(2,))
    ds = load_dataset(tmp_path, downscale=2)
    cam = ds.cameras[0]
    assert cam.fx == pytest.approx(0.5 * 64 / math.tan(0.5) / 2)
    assert (cam.width, cam.height, cam.cx, cam.cy) == (32, 24, 16.0, 12.0)
    assert cam.image_path.parent.name == "images_2"


def test_per_frame_intrinsics_override(tmp_path):
    write_transforms(tmp_path, frames_extra={"fl_x": 70.0, "fl_y": 71.0})
    cam = load_dataset(tmp_path).cameras[0]
    assert (cam.fx, cam.fy, cam.cx) == (70.0, 71.0, 31.0)


def test_missing_images_are_listed_unless_skipped(tmp_path):
    write_transforms(tmp_path)
    (tmp_path / "images" / "002.png").unlink()
    with pytest.raises(UserError, match="002.png.*--skip-missing"):
        load_dataset(tmp_path)
    assert len(load_dataset(tmp_path, skip_missing=True).cameras) == 5


def test_distorted_images_are_undistorted_on_load(tmp_path):
    k = np.array([[60.0, 0, 40], [0, 60, 30], [0, 0, 1]])
    dist = np.array([0.3, -0.1, 0.01, -0.005])
    point = np.array([[0.55, 0.4, 1.0]])  # camera frame, lands near a corner where distortion is large
    distorted, _ = cv2.projectPoints(point, np.zeros(3), np.zeros(3), k, dist)
    img = np.zeros((60, 80, 3), np.uint8)
    u, v = distorted[0, 0]
    # OpenCV draws with pixel centres at integers; our pixel centres are at +0.5
    cv2.circle(img, (int(round((u - 0.5) * 16)), int(round((v - 0.5) * 16))), 16, (255, 255, 255), -1,
               lineType=cv2.LINE_AA, shift=4)
    cv2.imwrite(str(tmp_path / "d.png"), img)
    cam = Camera("d", 60, 60, 40, 30, 80, 60, np.eye(4), image_path=tmp_path / "d.png", distortion=tuple(dist))
    out = load_image(cam)[..., 0]
    ys, xs = np.nonzero(out > 0.5)
    wts = out[ys, xs]
    centroid = np.array([(xs * wts).sum(), (ys * wts).sum()]) / wts.sum() + 0.5
    ideal = (k @ point[0])[:2]
    assert np.linalg.norm(ideal - np.array([u, v])) > 3  # the test is meaningful: distortion moved it
    np.testing.assert_allclose(centroid, ideal, atol=0.6)


def test_own_dataset_round_trip(tmp_path):
    (tmp_path / "images").mkdir()
    cams = []
    for i in range(3):
        p = tmp_path / "images" / f"{i}.png"
        cv2.imwrite(str(p), np.zeros((16, 16, 3), np.uint8))
        cams.append(Camera(f"{i}", 20, 21, 8, 7.5, 16, 16, look_at([3, i, 1], [0, 0, 0], [0, 0, 1]), image_path=p))
    pts = np.random.default_rng(0).normal(size=(10, 3)).astype(np.float32)
    write_dataset(tmp_path, cams, pts, np.full((10, 3), 7, np.uint8), meta={"seed": 1})
    ds = load_dataset(tmp_path)
    assert [c.name for c in ds.cameras] == ["0", "1", "2"]
    np.testing.assert_allclose(ds.cameras[1].world_to_camera, cams[1].world_to_camera)
    assert ds.cameras[2].image_path == cams[2].image_path
    np.testing.assert_array_equal(ds.points, pts)
    assert ds.meta == {"seed": 1}


COLMAP_CAMERAS = "# Camera list\n1 PINHOLE 64 48 50 52 31 23\n"


def qvec_from_rotmat(r):
    w = math.sqrt(max(0.0, 1 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
    return np.array([w, (r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w), (r[1, 0] - r[0, 1]) / (4 * w)])


def write_colmap_text(root, w2cs):
    sparse = root / "sparse" / "0"
    sparse.mkdir(parents=True)
    (root / "images").mkdir()
    (sparse / "cameras.txt").write_text(COLMAP_CAMERAS)
    lines = []
    for i, m in enumerate(w2cs):
        q, t = qvec_from_rotmat(m[:3, :3]), m[:3, 3]
        lines.append(f"{i + 1} {' '.join(f'{x:.17g}' for x in q)} {' '.join(f'{x:.17g}' for x in t)} 1 img{i}.png")
        lines.append("")
        cv2.imwrite(str(root / "images" / f"img{i}.png"), np.zeros((48, 64, 3), np.uint8))
    (sparse / "images.txt").write_text("\n".join(lines) + "\n")
    (sparse / "points3D.txt").write_text("1 0.1 0.2 0.3 255 0 0 0.5\n2 -0.1 0.0 0.4 0 255 0 0.5\n")
    return sparse


@pytest.mark.parametrize("binary", [False, True])
def test_colmap_text_and_binary(tmp_path, binary):
    w2cs = [look_at([3 * math.cos(a), 3 * math.sin(a), 1], [0, 0, 0], [0, 0, 1]) for a in (0.0, 1.0, 2.0)]
    sparse = write_colmap_text(tmp_path, w2cs)
    if binary:
        import pycolmap

        rec = pycolmap.Reconstruction(str(sparse))
        for f in sparse.iterdir():
            f.unlink()
        rec.write_binary(str(sparse))
        assert (sparse / "cameras.bin").exists()
    ds = load_dataset(tmp_path)
    assert len(ds.cameras) == 3
    for cam, m in zip(ds.cameras, w2cs):
        np.testing.assert_allclose(cam.world_to_camera, m, atol=1e-9)
        assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height) == (50, 52, 31, 23, 64, 48)
    np.testing.assert_allclose(sorted(ds.points[:, 0]), [-0.1, 0.1], atol=1e-6)
    assert ds.point_colors.tolist()[0] in ([255, 0, 0], [0, 255, 0])


def test_fox_real_capture(fox_dir):
    ds = load_dataset(fox_dir, downscale=4)
    assert len(ds.cameras) == 50
    cam = ds.cameras[0]
    assert cam.fx == pytest.approx(343.9, abs=0.05) and cam.cx == pytest.approx(138.6, abs=0.05)
    assert (cam.width, cam.height) == (270, 480)
    assert load_image(cam).shape == (480, 270, 3)

    def fraction_seeing(cameras):
        p = closest_point_to_axes(cameras)
        seen = 0
        for c in cameras:
            uv, z = c.project(p[None])
            seen += bool(z[0] > 0 and 0 <= uv[0, 0] < c.width and 0 <= uv[0, 1] < c.height)
        return seen / len(cameras)

    assert fraction_seeing(ds.cameras) >= 0.9
    # The same poses with the OpenGL->OpenCV flip forgotten: the camera looks backwards.
    from dataclasses import replace

    flip = np.diag([1.0, -1, -1, 1])
    wrong = [replace(c, world_to_camera=flip @ c.world_to_camera) for c in ds.cameras]
    assert fraction_seeing(wrong) == 0.0


def test_dgs_info_json_on_fox(fox_dir):
    out = subprocess.run([sys.executable, "-m", "decoupled_gaussian.cli", "info", str(fox_dir), "--downscale", "4",
                          "--json"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    s = json.loads(out.stdout)
    assert s["camera_count"] == 50 and s["downscale"] == 4
    c = s["cameras"][0]
    assert set(c) >= {"name", "image", "mask", "width", "height", "K", "world_to_camera"}
    assert c["mask"] is None and c["width"] == 270 and np.asarray(c["K"]).shape == (3, 3)


def test_dgs_info_bad_dataset_exits_2(tmp_path):
    (tmp_path / "dataset.json").write_text("{not json")
    out = subprocess.run([sys.executable, "-m", "decoupled_gaussian.cli", "info", str(tmp_path)],
                         capture_output=True, text=True)
    assert out.returncode == 2 and "dataset.json" in out.stderr and "Traceback" not in out.stderr


def test_backproject_inverts_project():
    """Camera.backproject puts a pixel centre at a depth back where Camera.project found it."""
    rng = np.random.default_rng(0)
    cam = Camera("c", 120.0, 95.0, 31.5, 24.0, 64, 48,
                 look_at(np.array([1.0, -2.0, 1.5]), np.zeros(3), np.array([0, 0, 1.0])))
    pts = rng.uniform(-0.5, 0.5, (50, 3))
    uv, z = cam.project(pts)
    back = cam.backproject(uv[:, 0] - 0.5, uv[:, 1] - 0.5, z)  # project gives centres at integer + 0.5
    assert np.abs(back - pts).max() < 1e-9
    grid = cam.backproject(*np.meshgrid(np.arange(4.0), np.arange(3.0)), np.full((3, 4), 2.0))
    assert grid.shape == (3, 4, 3)
    assert np.allclose(cam.project(grid.reshape(-1, 3))[1], 2.0)


def test_pixels_finds_the_pixel_a_point_falls_in_and_flags_the_rest():
    """Camera.pixels: a point back-projected from inside pixel (col, row) comes back to it; points behind the
    camera or off the image are flagged, and their clipped indices still read safely."""
    cam = Camera("c", 120.0, 95.0, 31.5, 24.0, 64, 48,
                 look_at(np.array([1.0, -2.0, 1.5]), np.zeros(3), np.array([0, 0, 1.0])))
    cols, rows = np.meshgrid(np.arange(64), np.arange(48))
    # 0.3 px off the centre, towards the pixel's top-left corner: still the same pixel.
    pts = cam.backproject(cols.ravel() - 0.3, rows.ravel() - 0.3, np.full(cols.size, 1.7))
    col, row, z, inside = cam.pixels(pts)
    assert inside.all() and (col == cols.ravel()).all() and (row == rows.ravel()).all() and np.allclose(z, 1.7)
    off = np.stack([cam.backproject(np.array(-2.0), np.array(5.0), np.array(1.0)),  # left of the image
                    cam.backproject(np.array(10.0), np.array(48.5), np.array(1.0)),  # below it
                    2 * cam.center - cam.backproject(np.array(10.0), np.array(5.0), np.array(1.0))])  # behind
    col, row, z, inside = cam.pixels(off)
    assert not inside.any() and (col >= 0).all() and (col < 64).all() and (row >= 0).all() and (row < 48).all()
    assert z[2] < 0
