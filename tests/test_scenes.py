"""Benchmark scenes: masks, depth and resting contact checked against an independent Open3D ray-cast."""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import open3d as o3d
import pytest
from plyfile import PlyData
from scipy.spatial.transform import Rotation

from decoupled_gaussian.cameras import Camera
from decoupled_gaussian.commands import make_scene as scene_cli
from decoupled_gaussian.errors import UserError
from decoupled_gaussian.io.load import load_dataset
from decoupled_gaussian.synthetic.config import SceneConfig
from decoupled_gaussian.synthetic.physics import settle_scene
from decoupled_gaussian.synthetic.render import opengl_projection
from decoupled_gaussian.synthetic.rigs import novel_poses, training_poses
from decoupled_gaussian.synthetic.scene import make_scene

SMALL = dict(resolution=64, views=8, novel_views=4)


def read_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    ply = PlyData.read(str(path))
    v = ply["vertex"]
    return (np.stack([v["x"], v["y"], v["z"]], -1).astype(np.float32),
            np.stack(ply["face"]["vertex_indices"]).astype(np.uint32))


def raycast_labels(cam: Camera, meshes: list[tuple[np.ndarray, np.ndarray]], labels: list[int]):
    """Per-pixel label of the first mesh hit and its camera z-depth, through the pixel centres of ``cam``."""
    scene = o3d.t.geometry.RaycastingScene()
    ids = [scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f)) for v, f in meshes]
    u, v = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    pix = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], -1)  # camera z = 1
    dirs = pix @ cam.camera_to_world[:3, :3].T
    rays = np.concatenate([np.broadcast_to(cam.center, dirs.shape), dirs], -1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    geom = hit["geometry_ids"].numpy().astype(np.int64)
    label_of = np.zeros(max(ids) + 2, np.int64)
    for i, lab in zip(ids, labels):
        label_of[i] = lab
    out = np.where(geom == o3d.t.geometry.RaycastingScene.INVALID_ID, 0, label_of[np.minimum(geom, max(ids))])
    return out, hit["t_hit"].numpy()


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


@pytest.fixture(scope="module")
def duck_scene(tmp_path_factory) -> Path:
    return make_scene(tmp_path_factory.mktemp("duck") / "scene", SceneConfig(objects=("duck",), support="table",
                                                                           seed=0, **SMALL))


@pytest.fixture(scope="module")
def pair_scene(tmp_path_factory) -> Path:
    return make_scene(tmp_path_factory.mktemp("pair") / "scene",
                      SceneConfig(objects=("teddy", "soccerball"), support="tray", seed=3, **SMALL))


def check_views(root: Path, scene_root: Path, with_support: bool) -> list[float]:
    """IoU per view of our masks vs the ray-cast; asserts depth within 1% on object pixels."""
    ds = load_dataset(root)
    meta = json.loads((scene_root / "gt_geometry" / "meta.json").read_text())
    meshes = [read_mesh(scene_root / "gt_geometry" / o["mesh"]) for o in meta["objects"]]
    labels = [o["label"] for o in meta["objects"]]
    if with_support:
        meshes.append(read_mesh(scene_root / "gt_geometry" / "support.ply"))
        labels.append(0)
    ious = []
    for cam in ds.cameras:
        mask = iio.imread(cam.mask_path)
        depth = np.load(root / "depth" / f"{cam.name}.npy")
        ref, t_hit = raycast_labels(cam, meshes, labels)
        for lab in labels[: len(meta["objects"])]:
            ious.append(iou(mask == lab, ref == lab))
        both = (mask > 0) & (ref > 0)
        assert both.sum() > 50, f"view {cam.name}: the objects are barely visible"
        t_hit = np.nan_to_num(t_hit, posinf=0.0)  # misses are inf
        rel = np.abs(depth - t_hit) / np.maximum(t_hit, 1e-9)
        # TinyRenderer has no watertight edge rule: a pixel centre exactly on an edge shared by two
        # triangles (or on an occluding contour) now and then sees the surface behind. Those are a
        # pixel or two per view; all others agree, and there is no bias.
        within = rel[both] < 0.01
        assert within.mean() > 0.99, f"view {cam.name}: {1 - within.mean():.2%} of object pixels off by > 1%"
        assert np.median(rel[both]) < 1e-4, f"view {cam.name}: depth biased by {np.median(rel[both]):.3%}"
    return ious


def test_training_masks_and_depth_match_raycast(duck_scene):
    ious = check_views(duck_scene, duck_scene, with_support=True)
    assert min(ious) >= 0.95, ious


def test_object_views_match_raycast_and_background_is_constant(duck_scene):
    ious = check_views(duck_scene / "gt_object", duck_scene, with_support=False)
    assert min(ious) >= 0.95, ious
    for cam in load_dataset(duck_scene / "gt_object").cameras:
        rgb, mask = iio.imread(cam.image_path), iio.imread(cam.mask_path)
        # Anti-aliased on black: a pixel whose centre misses the object may still hold a part of it, but
        # only next to the mask; beyond a 1 px rim the background is exactly black, and no edge is lit by
        # the sky (TinyRenderer's white) the object was rendered in front of.
        rim = np.zeros_like(mask, bool)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                rim |= np.roll(mask > 0, (dy, dx), (0, 1))
        assert (rgb[~rim] == 0).all()
        edge = rim & (mask == 0)
        assert (rgb[edge].astype(int).sum(1) > 0).any()  # some rim pixels are partly the object
        inner = rgb[mask > 0].astype(int).max(0)
        assert (rgb[edge].astype(int) <= inner + 2).all()


def test_two_objects_get_their_own_labels(pair_scene):
    ious = check_views(pair_scene, pair_scene, with_support=True)
    assert min(ious) >= 0.95, ious
    masks = [iio.imread(c.mask_path) for c in load_dataset(pair_scene).cameras]
    assert {1, 2} <= set(np.unique(np.stack(masks)).tolist())


def test_scene_views_have_no_object_and_agree_outside_it(duck_scene):
    train, gt_scene = load_dataset(duck_scene), load_dataset(duck_scene / "gt_scene")
    assert [c.world_to_camera.tolist() for c in train.cameras] == [c.world_to_camera.tolist() for c in gt_scene.cameras]
    support = read_mesh(duck_scene / "gt_geometry" / "support.ply")
    for cam, gcam in zip(train.cameras, gt_scene.cameras):
        mask = iio.imread(cam.mask_path)
        with_obj, without = iio.imread(cam.image_path), iio.imread(gcam.image_path)
        # Unshadowed rendering: outside the object (and a 1 px antialiasing rim) the images are equal.
        rim = np.zeros_like(mask, bool)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                rim |= np.roll(mask > 0, (dy, dx), (0, 1))
        assert np.abs(with_obj[~rim].astype(int) - without[~rim].astype(int)).max() <= 2
        assert (with_obj[mask > 0] != without[mask > 0]).any()
        depth = np.load(duck_scene / "gt_scene" / "depth" / f"{gcam.name}.npy")
        ref, t_hit = raycast_labels(gcam, [support], [1])
        hit = (ref == 1) & (depth > 0)
        assert hit.mean() > 0.5
        assert (np.abs(depth[hit] - t_hit[hit]) / t_hit[hit]).max() < 0.01


@pytest.mark.parametrize("support", ["plane", "table", "tray"])
@pytest.mark.parametrize("name", ["duck", "teddy", "bunny", "soccerball"])
def test_object_rests_on_support(name, support):
    scene = settle_scene(SceneConfig(objects=(name,), support=support, seed=1))
    try:
        import pybullet as p

        obj = scene.objects[0]
        wv = obj.world_vertices
        height = np.ptp(wv[:, 2])
        # The support plane recorded in meta is where an independent downward ray-cast meets the support mesh.
        rc = o3d.t.geometry.RaycastingScene()
        rc.add_triangles(o3d.core.Tensor(scene.support_vertices.astype(np.float32)),
                         o3d.core.Tensor(scene.support_faces.astype(np.uint32)))
        below = wv[np.argmin(wv[:, 2])]
        ray = np.array([[below[0], below[1], 10.0, 0.0, 0.0, -1.0]], np.float32)
        surface = 10.0 - float(rc.cast_rays(o3d.core.Tensor(ray))["t_hit"].numpy()[0])
        assert abs(surface - scene.plane_point[2]) < 1e-4
        assert abs(wv[:, 2].min() - surface) <= 0.01 * height
        # Still at rest: another second of simulation barely moves it.
        before = wv.copy()
        for _ in range(240):
            p.stepSimulation(physicsClientId=scene.client)
        pos, quat = p.getBasePositionAndOrientation(obj.body, physicsClientId=scene.client)
        after = obj.vertices @ Rotation.from_quat(quat).as_matrix().T + np.asarray(pos)
        assert np.abs(after - before).max() < 0.01 * height
    finally:
        scene.close()


def test_same_seed_same_files_other_seed_other_yaw(duck_scene, tmp_path):
    again = make_scene(tmp_path / "again", SceneConfig(objects=("duck",), support="table", seed=0, **SMALL))
    files = sorted(p.relative_to(duck_scene) for p in duck_scene.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
    assert len(files) > 40
    for rel in files:
        assert (duck_scene / rel).read_bytes() == (again / rel).read_bytes(), rel
    other = settle_scene(SceneConfig(objects=("duck",), support="table", seed=1))
    other.close()
    meta = json.loads((duck_scene / "gt_geometry" / "meta.json").read_text())
    yaw0 = meta["objects"][0]["drop_yaw_deg"]
    assert abs((math.degrees(other.objects[0].yaw) - yaw0 + 180) % 360 - 180) > 1.0
    r0 = np.asarray(meta["objects"][0]["object_to_world"])[:3, :3]
    assert np.abs(other.objects[0].rotation - r0).max() > 0.01


def test_dataset_layout_and_points_from_depth(duck_scene):
    ds = load_dataset(duck_scene)
    assert len(ds.cameras) == 8 and ds.has_masks
    assert all(c.width == c.height == 64 for c in ds.cameras)
    meta = json.loads((duck_scene / "gt_geometry" / "meta.json").read_text())
    assert meta["gravity"] == [0.0, 0.0, -1.0] and meta["seed"] == 0
    assert meta["support"]["plane_normal"] == [0.0, 0.0, 1.0]
    assert len(load_dataset(duck_scene / "gt_object").cameras) == 4
    assert len(load_dataset(duck_scene / "gt_scene").cameras) == 8
    # Cameras look at the object from 15-60 degrees elevation; it spans 30-50% of the frame.
    target = np.asarray(meta["cameras"]["target"])
    obj = read_mesh(duck_scene / "gt_geometry" / "object_0.ply")[0].astype(np.float64)
    for cam in ds.cameras:
        d = target - cam.center
        assert 15 <= math.degrees(math.asin(-d[2] / np.linalg.norm(d))) <= 60
        assert np.dot(cam.forward, d / np.linalg.norm(d)) > 0.999
        span = np.ptp(cam.project(obj)[0], axis=0).max() / cam.width
        assert 0.3 <= span <= 0.5, span
    # Initial points lie on the rendered surfaces (within 2% of the orbit radius) and carry image colours;
    # the points on PyBullet's ground plane z = 0 beyond the orbit (the far floor) are about far_points of them.
    meshes = [read_mesh(duck_scene / "gt_geometry" / n) for n in ("object_0.ply", "support.ply")]
    rc = o3d.t.geometry.RaycastingScene()
    for v, f in meshes:
        rc.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f))
    dist = rc.compute_distance(o3d.core.Tensor(ds.points.astype(np.float32))).numpy()
    dist = np.minimum(dist, np.abs(ds.points[:, 2]))  # or on the ground plane
    assert len(ds.points) > 1000
    assert np.quantile(dist, 0.99) < 0.02 * meta["cameras"]["distance"]
    assert ds.point_colors.std() > 40  # the image colours' spread: 48.5 here, the views' own pixels 48.7
    far = np.linalg.norm(ds.points - target, axis=1) >= 2.0 * meta["cameras"]["distance"]
    assert abs(far.mean() - SceneConfig().far_points) < 0.05 and np.abs(ds.points[far, 2]).max() < 0.02


def test_novel_poses_are_not_training_poses():
    el, az = training_poses(48)
    nel, naz = novel_poses(16, 48)
    assert 15 <= el.min() and el.max() <= 60 and len(el) == 48
    train = {(round(e, 3), round(a % 360, 3)) for e, a in zip(el, az)}
    assert not train & {(round(e, 3), round(a, 3)) for e, a in zip(nel, naz)}
    assert len(set(np.round(el, 3))) == 3  # three rings


def test_projection_matches_pybullet_for_a_centred_camera():
    import pybullet as p

    cam = Camera("c", 70.0, 70.0, 32.0, 32.0, 64, 64, np.eye(4))
    fov = math.degrees(2 * math.atan(32.0 / 70.0))
    ref = np.asarray(p.computeProjectionMatrixFOV(fov, 1.0, 0.01, 100.0)).reshape(4, 4).T
    np.testing.assert_allclose(opengl_projection(cam, 0.01, 100.0), ref, rtol=1e-5, atol=1e-6)


def make_args(out: Path, *extra: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    scene_cli.add_parser(parser.add_subparsers())
    return parser.parse_args(["make-scene", str(out), *extra])


@pytest.mark.parametrize("flags, word", [
    (["--views", "0"], "--views"),
    (["--res", "8"], "--res"),
    (["--object", "no_such_thing"], "--object"),
    (["--object", "random_urdfs/4242"], "random_urdfs"),
    (["--object-scale", "0"], "--object-scale"),
])
def test_cli_rejects_bad_input_with_the_flag_named(tmp_path, flags, word):
    args = make_args(tmp_path / "s", *flags)
    with pytest.raises(UserError, match=word):
        args.func(args)


def test_cli_refuses_non_empty_folder_and_overwrites_a_scene(tmp_path, duck_scene):
    (tmp_path / "junk.txt").write_text("x")
    args = make_args(tmp_path, "--res", "32")
    with pytest.raises(UserError, match="not empty"):
        args.func(args)
    out = tmp_path / "s"
    args = make_args(out, "--object", "random_urdfs/007", "--support", "plane", "--res", "32", "--views", "4",
                     "--novel-views", "1")
    assert args.func(args) == 0
    args = make_args(out, "--objects", "bunny", "--res", "32", "--views", "2", "--novel-views", "1", "--overwrite")
    assert args.func(args) == 0
    assert sorted(p.name for p in (out / "images").iterdir()) == ["0000.png", "0001.png"]
    assert json.loads((out / "gt_geometry" / "meta.json").read_text())["objects"][0]["name"] == "bunny"


def test_object_from_an_obj_path_is_scaled_and_rests(tmp_path):
    corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 2) for z in (0, 0.5)], float)  # a 1 x 2 x 0.5 box
    quads = [(1, 2, 4, 3), (5, 7, 8, 6), (1, 5, 6, 2), (3, 4, 8, 7), (1, 3, 7, 5), (2, 6, 8, 4)]
    path = tmp_path / "box.obj"
    path.write_text("".join(f"v {x} {y} {z}\n" for x, y, z in corners)
                    + "".join(f"f {a} {b} {c} {d}\n" for a, b, c, d in quads))
    scene = settle_scene(SceneConfig(objects=(str(path),), support="plane", object_scale=0.5))
    scene.close()
    wv = scene.objects[0].world_vertices
    # Longest side 0.2 m x 0.5; it lies flat, so it is 0.025 m high and touches the ground.
    np.testing.assert_allclose(np.sort(np.linalg.norm(wv[[0, 1, 2, 4]] - wv[0], axis=1))[1:], [0.025, 0.05, 0.1],
                               rtol=1e-6)
    assert abs(np.ptp(wv[:, 2]) - 0.025) < 1e-3 and abs(wv[:, 2].min()) < 0.01 * 0.025 + 1e-4
