"""The camera-layout check that refuses degenerate SfM models before training (io.poses)."""
import math

import numpy as np
import pytest

from conftest import SHARED
from decoupled_gaussian.cameras import Camera, look_at
from decoupled_gaussian.errors import UserError
from decoupled_gaussian.io.load import load_dataset
from decoupled_gaussian.io.poses import check_pose_layout
from decoupled_gaussian.prepare.config import PrepareConfig
from decoupled_gaussian.prepare.stage import prepare
from synthetic import plane_dataset


def orbit(n: int, radius: float = 3.0) -> list[Camera]:
    return [Camera(f"v{i:03d}", 50.0, 50.0, 32.0, 32.0, 64, 64,
                   look_at([radius * math.cos(a), radius * math.sin(a), 1.0], [0, 0, 0], [0, 0, 1]))
            for i, a in enumerate(np.linspace(0, 2 * math.pi, n, endpoint=False))]


def collapse(cameras: list[Camera], views: range) -> list[Camera]:
    """The SfM failure: ``views`` keep their orientations but all sit at the first one's centre."""
    out = list(cameras)
    anchor = cameras[views[0]].center
    for i in views:
        w2c = cameras[i].world_to_camera.copy()
        w2c[:3, 3] = -w2c[:3, :3] @ anchor
        out[i] = Camera(cameras[i].name, 50.0, 50.0, 32.0, 32.0, 64, 64, w2c)
    return out


def test_orbits_pass_sparse_and_dense():
    # 12° apart on a ring of radius 3: a 15° turn needs a 0.78 baseline, far above 5% of the 3.2 depth.
    for n in (30, 400):
        layout = check_pose_layout(orbit(n))
        assert layout.stationary == [] and not layout.degenerate
        assert layout.depth == pytest.approx(math.hypot(3.0, 1.0), rel=1e-6)


def test_views_turning_on_the_spot_are_named():
    cams = collapse(orbit(30), range(10, 18))  # 8 views, 84° of turn, at one point
    layout = check_pose_layout(cams)
    assert layout.stationary == [f"v{i:03d}" for i in range(10, 18)]
    assert layout.degenerate
    # two views at one point (a retake) stay under the 10 % bar
    assert not check_pose_layout(collapse(orbit(30), range(10, 12))).degenerate


def test_scene_depth_comes_from_the_points_in_view():
    pts = np.random.default_rng(0).normal(0, 0.05, (500, 3))  # a small object at the ring's centre
    assert check_pose_layout(orbit(30, radius=2.0), pts).depth == pytest.approx(math.hypot(2.0, 1.0), rel=0.02)


def test_prepare_refuses_a_degenerate_model_before_training(tmp_path):
    root = plane_dataset(tmp_path / "plane", n_views=12)
    ds = load_dataset(root)
    from decoupled_gaussian.io.dataset import write_dataset

    anchor = ds.cameras[2].center
    for cam in ds.cameras[2:6]:
        cam.world_to_camera[:3, 3] = -cam.world_to_camera[:3, :3] @ anchor
    write_dataset(root, ds.cameras, ds.points, ds.point_colors, meta=ds.meta)
    with pytest.raises(UserError, match=r"4 of 12 views \(002, 003, 004, 005\) are posed turning on the spot.*dgs sfm"):
        prepare(root, tmp_path / "ws", PrepareConfig(iterations=2))
    assert not (tmp_path / "ws" / "gaussians" / "scene.ply").exists()
    result = prepare(root, tmp_path / "ws", PrepareConfig(iterations=2), accept_poses=True)
    assert result.scene_ply.exists()


def test_the_shared_bonsai_model_is_flagged():
    root = SHARED / "data" / "bonsai"
    if not (root / "sparse" / "0").exists():
        pytest.skip("../shared/data/bonsai is not available")
    ds = load_dataset(root, 2)
    layout = check_pose_layout(ds.cameras, ds.points)
    assert layout.degenerate
    assert {"DSCF5613", "DSCF5673", "DSCF5753"} <= set(layout.stationary)
    assert "DSCF5805" not in layout.stationary  # the part of the arc COLMAP got right
