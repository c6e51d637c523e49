"""Triangulated initialisation (issue 5): points from SIFT matches and known poses land on the true surfaces.

The scene is two noise-textured planes (a floor z = 0 and a wall y = 0.8) seen
from an arc of cameras; each view is drawn with OpenCV's exact plane
homographies and a depth test, so the surfaces are known analytically and
independent of our rasterizer and of COLMAP.
"""
import math
import sys

import cv2
import numpy as np
import pytest

from decoupled_gaussian import log
from decoupled_gaussian.cameras import Camera, look_at
from decoupled_gaussian.errors import UserError
from decoupled_gaussian.io.dataset import write_dataset
from decoupled_gaussian.io.load import load_dataset
from decoupled_gaussian.prepare import triangulate as tri
from decoupled_gaussian.prepare.config import PrepareConfig
from decoupled_gaussian.prepare.train import initial_cloud

# (origin, u axis, v axis) of each textured rectangle: points origin + a·u + b·v for a, b in [0, 1].
PLANES = [
    (np.array([-1.0, -1.0, 0.0]), np.array([2.0, 0.0, 0.0]), np.array([0.0, 1.8, 0.0])),  # floor z=0, y ≤ 0.8
    (np.array([-1.0, 0.8, 0.0]), np.array([2.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.2])),  # wall y=0.8, z ≤ 1.2
]
TEXTURE = 160


def noise_texture(rng) -> np.ndarray:
    """Colour blobs at two scales: plenty of distinctive SIFT keypoints, no repetition."""
    tex = sum(cv2.GaussianBlur(rng.uniform(0, 1, (TEXTURE, TEXTURE, 3)).astype(np.float32), (0, 0), s) * w
              for s, w in ((2.5, 3.0), (6.0, 8.0)))
    tex = (tex - tex.min()) / (tex.max() - tex.min())
    return (tex * 255).astype(np.uint8)


def render_view(cam: Camera, textures: list[np.ndarray]) -> np.ndarray:
    """The planes as ``cam`` sees them: a homography per plane, nearest plane wins (analytic depth)."""
    K, w2c = cam.K, cam.world_to_camera
    # Texel centres (cv2: integer) -> (a, b) in [0, 1]; our pixels (centre +0.5) -> cv2 pixels (integer).
    tex_to_ab = np.array([[1 / TEXTURE, 0, 0.5 / TEXTURE], [0, 1 / TEXTURE, 0.5 / TEXTURE], [0, 0, 1]])
    to_cv = np.array([[1, 0, -0.5], [0, 1, -0.5], [0, 0, 1.0]])
    v, u = np.mgrid[0 : cam.height, 0 : cam.width]
    rays = np.stack([(u + 0.5 - cam.cx) / cam.fx, (v + 0.5 - cam.cy) / cam.fy, np.ones_like(u, float)], -1)
    image = np.zeros((cam.height, cam.width, 3), np.uint8)
    best = np.full((cam.height, cam.width), np.inf)
    for (o, du, dv), tex in zip(PLANES, textures):
        plane_to_cam = w2c[:3, :3] @ np.c_[du, dv, o] + np.c_[np.zeros((3, 2)), w2c[:3, 3]]
        H = to_cv @ K @ plane_to_cam @ tex_to_ab
        warped = cv2.warpPerspective(tex, H, (cam.width, cam.height), flags=cv2.INTER_LINEAR, borderValue=0)
        # depth along each ray to the plane (camera frame): n·(t·ray − o_c) = 0
        n = w2c[:3, :3] @ np.cross(du, dv)
        oc = w2c[:3, :3] @ o + w2c[:3, 3]
        depth = (n @ oc) / (rays @ n)
        hit = (depth[..., None] * rays) @ np.linalg.inv(plane_to_cam).T
        ab = hit[..., :2] / hit[..., 2:]
        inside = (depth > 0) & (ab >= 0).all(-1) & (ab <= 1).all(-1) & (depth < best)
        image[inside] = warped[inside]
        best[inside] = depth[inside]
    return image


def distance_to_planes(points: np.ndarray) -> np.ndarray:
    """Distance of each point to the nearer of the two finite rectangles."""
    dists = []
    for o, du, dv in PLANES:
        ab = np.clip(np.stack([(points - o) @ du / (du @ du), (points - o) @ dv / (dv @ dv)], -1), 0, 1)
        dists.append(np.linalg.norm(points - (o + ab[:, :1] * du + ab[:, 1:] * dv), axis=-1))
    return np.min(dists, axis=0)


def arc_cameras(n: int = 10, width: int = 160, height: int = 120) -> list[Camera]:
    """Cameras on an arc in front of the wall, non-square pixels and an off-centre principal point."""
    cams = []
    for i, a in enumerate(np.linspace(math.radians(-150), math.radians(-30), n)):
        eye = [2.4 * math.cos(a), 2.4 * math.sin(a), 1.5]
        cams.append(Camera(f"v{i:02d}", 125.0, 130.0, width / 2 + 3.0, height / 2 - 2.0, width, height,
                           look_at(eye, [0, 0.2, 0.3], [0, 0, 1])))
    return cams


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("planes")
    (root / "images").mkdir()
    rng = np.random.default_rng(0)
    textures = [noise_texture(rng) for _ in PLANES]
    cams = arc_cameras()
    for cam in cams:
        cam.image_path = root / "images" / f"{cam.name}.png"
        cv2.imwrite(str(cam.image_path), cv2.cvtColor(render_view(cam, textures), cv2.COLOR_RGB2BGR))
    write_dataset(root, cams, meta={"scene": "noise-textured floor z=0 and wall y=0.8"})
    return load_dataset(root)


@pytest.fixture(scope="module")
def triangulated(scene, tmp_path_factory):
    """(workspace, points, colours) of one cached triangulation shared by the tests."""
    log.set_quiet(True)
    ws = tmp_path_factory.mktemp("ws")
    points, colors = tri.cached_triangulation(scene, ws / "gaussians" / "triangulated.ply", ws / "prepare" / "colmap")
    return ws, points, colors


def test_pose_conversion_projects_like_our_camera():
    cams = arc_cameras(4)
    rec = tri.posed_reconstruction(cams, tri.image_names(cams))
    rng = np.random.default_rng(1)
    points = rng.uniform([-1, -1, 0], [1, 0.8, 1.2], (20, 3))
    for i, cam in enumerate(cams, start=1):
        image = rec.images[i]
        assert image.name == tri.image_names(cams)[i - 1]
        np.testing.assert_allclose(np.asarray(image.cam_from_world().matrix()), cam.world_to_camera[:3], atol=1e-9)
        uv, z = cam.project(points)
        assert (z > 0).all()
        ours = np.stack([np.asarray(image.project_point(p)) for p in points])
        np.testing.assert_allclose(ours, uv, atol=1e-4)


def test_points_lie_on_the_true_surfaces(scene, triangulated):
    ws, points, colors = triangulated
    assert len(points) >= 300 and colors.shape == (len(points), 3) and colors.dtype == np.uint8
    d = distance_to_planes(points)
    scene_size = 2.0
    assert np.median(d) < 0.005 * scene_size
    assert np.percentile(d, 90) < 0.02 * scene_size
    # both surfaces are covered, not just the one most views face
    on_floor = np.abs(points[:, 2]) < 0.02
    on_wall = np.abs(points[:, 1] - 0.8) < 0.02
    assert on_floor.sum() >= 50 and on_wall.sum() >= 50
    # colours are the texture's: sampled where each point projects in a view that sees it
    cam = scene.cameras[len(scene.cameras) // 2]
    uv, _ = cam.project(points)
    img = cv2.cvtColor(cv2.imread(str(cam.image_path)), cv2.COLOR_BGR2RGB).astype(float)
    ok = (uv >= 1).all(-1) & (uv[:, 0] < cam.width - 1) & (uv[:, 1] < cam.height - 1)
    sampled = img[uv[ok, 1].astype(int), uv[ok, 0].astype(int)]
    assert np.median(np.abs(sampled - colors[ok]).mean(-1)) < 25
    # the scratch folder is gone, the cache and its signature stay
    assert (ws / "gaussians" / "triangulated.ply").exists() and (ws / "gaussians" / "triangulated.json").exists()
    assert not (ws / "prepare" / "colmap").exists()


def test_default_init_triangulates_a_dataset_without_points_and_says_so(scene, triangulated, monkeypatch, capsys):
    ws, points, _ = triangulated

    def no_rerun(*a, **k):
        raise AssertionError("the cached points should have been reused")

    monkeypatch.setattr(tri, "triangulate_dataset", no_rerun)
    log.set_quiet(False)
    try:
        cloud = initial_cloud(scene, PrepareConfig(init="points", sh_degree=1), ws)
    finally:
        log.set_quiet(True)
    err = capsys.readouterr().err
    assert "has no point cloud" in err and "triangulates" in err and "reusing" in err
    assert len(cloud) == len(points)
    np.testing.assert_allclose(cloud.means.numpy(), points)
    # other settings invalidate the cache
    cfg = PrepareConfig(init="triangulate", triangulate=tri.TriangulateConfig(max_reprojection_error=1.0))
    with pytest.raises(AssertionError, match="cached points"):
        initial_cloud(scene, cfg, ws)


def test_triangulate_init_needs_a_workspace_and_pycolmap(scene, monkeypatch):
    with pytest.raises(UserError, match="workspace"):
        initial_cloud(scene, PrepareConfig(init="triangulate"), None)
    monkeypatch.setitem(sys.modules, "pycolmap", None)  # makes `import pycolmap` fail
    with pytest.raises(UserError, match="pycolmap"):
        tri.posed_reconstruction(scene.cameras, tri.image_names(scene.cameras))
    with pytest.raises(UserError, match="--init must be"):
        initial_cloud(scene, PrepareConfig(init="sfm"), None)


def test_triangulate_settings_replay_from_report_json():
    cfg = PrepareConfig(init="triangulate", triangulate=tri.TriangulateConfig(max_features=512))
    back = PrepareConfig.from_json(cfg.to_json())
    assert back.triangulate == cfg.triangulate and back.init == "triangulate"
    with pytest.raises(UserError, match="triangulate"):
        PrepareConfig.from_json({"triangulate": {"max_feature": 3}})
