"""The decouple stage end to end on the ball-on-plane scene (48 px, reduced iterations), against analytic truth."""
from __future__ import annotations

import json

import numpy as np
import open3d as o3d
import pytest
import torch

from decoupled_gaussian import log
from decoupled_gaussian.cli import main
from decoupled_gaussian.errors import UserError
from decoupled_gaussian.io.ply import read_ply
from decoupled_gaussian.render.helpers import render_sh
from decoupled_gaussian.render.losses import psnr
from decoupled_gaussian.restore.config import DecoupleConfig
from decoupled_gaussian.restore.inpaint import dilate_mask
from decoupled_gaussian.restore.stage import decouple_workspace
from decoupled_gaussian.sh import sh0_to_rgb
from synthetic_restore import HOLE, RADIUS, ball_on_plane, write_workspace

# silhouette_offset off: this ball's masks are its splats' extent (R + about a splat radius), not the
# silhouette of the surface its centres sit on, so the offset would rightly move P_O off radius R
TINY = DecoupleConfig(poisson_depth=5, tsdf_resolution=32, object_iterations=20, scene_iterations=12,
                      prune_every=10, remesh_iterations=2, silhouette_offset=False)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    log.set_quiet(True)
    scene = ball_on_plane(views=6, res=48)
    ws = write_workspace(tmp_path_factory.mktemp("restore"), scene)
    out = decouple_workspace(ws, TINY, test_every=0)
    return scene, ws, out


def test_proxy_points_lie_on_the_ball(run):
    _, _, out = run
    p = out.result.proxy.points
    dev = np.abs(np.linalg.norm(p - [0, 0, RADIUS], axis=1) - RADIUS)
    voxel = 2 * RADIUS * (1 + 2 * TINY.tsdf_box_pad) / TINY.tsdf_resolution
    assert np.median(dev) < voxel and np.quantile(dev, 0.9) < 2.5 * voxel


def test_object_is_watertight_and_filled(run):
    _, _, out = run
    r = out.result
    v, f = r.meshes.object_poisson
    mesh = o3d.t.geometry.TriangleMesh(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.int32)))
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(mesh)
    # the dense interior before carving: every cell of X_O^S > 0.5, inside the Poisson surface by ray parity
    dense = r.scene_grid.to_world(np.argwhere(r.fields["object_in_scene"] > 0.5)).astype(np.float32)
    assert len(dense) > 200
    outside = rc.compute_occupancy(o3d.core.Tensor(dense), nsamples=3).numpy() < 0.5
    # up to the trilinear resampling of X_O onto the scene grid: a tenth of a cell at the surface
    if outside.any():
        assert rc.compute_distance(o3d.core.Tensor(dense[outside])).numpy().max() < 0.1 * r.scene_grid.cell
    # and inside the analytic ball, give or take two cells
    c = r.scene_grid.cell
    assert (np.linalg.norm(dense - [0, 0, RADIUS], axis=1) < RADIUS + 2 * c).all()
    assert len(r.interior) > 0 and r.object.extras["interior"].sum() == len(r.interior)


def test_no_object_cell_inside_the_scene_after_resolution(run):
    _, _, out = run
    f = out.result.fields
    assert not ((f["object_in_scene"] > 0.5) & (f["scene"] > 0.5)).any()
    assert out.result.conflicts.discarded_object_cells > 0  # the Poisson bubble did reach into the plane
    assert (out.result.interior[:, 2] > 0).all()


def test_patch_fills_the_hole_on_the_plane(run):
    _, _, out = run
    p = out.result.patch.means.numpy()
    c = out.result.scene_grid.cell
    assert np.abs(p[:, 2]).max() < 0.5 * c
    # every point of the hole has a patch Gaussian within 1.5 cells
    u = np.linspace(-HOLE, HOLE, 15)
    x, y = np.meshgrid(u, u)
    hole = np.c_[x.ravel(), y.ravel()][np.hypot(x.ravel(), y.ravel()) < HOLE]
    from scipy.spatial import cKDTree

    d, _ = cKDTree(p[:, :2]).query(hole)
    assert d.max() < 1.5 * c
    # flattened: the smallest scale is the configured epsilon, along the face normal (+-z here)
    assert torch.allclose(out.result.patch.scales.min(1).values, torch.tensor(TINY.flat_scale), rtol=1e-3)
    assert (out.result.patch.extras["normals"][:, 2].abs() > 0.99).all()


def test_outputs_and_report(run):
    _, ws, out = run
    d = out.out_dir
    for name in ("object.ply", "object_interior.npy", "scene.ply", "patch.ply", "scene_poisson.ply",
                 "object_poisson.ply", "scene_patch.ply", "proxy_points.ply"):
        assert (d / name).exists(), name
    obj = read_ply(d / "object.ply")
    assert len(obj) == len(out.result.object) and "interior" in obj.extras
    np.testing.assert_allclose(np.load(d / "object_interior.npy"), out.result.interior)
    scene = read_ply(d / "scene.ply")
    assert len(scene) == len(out.result.scene)
    entry = json.loads((ws / "report.json").read_text())["stages"][-1]
    assert entry["stage"] == "decouple" and entry["config"]["poisson_depth"] == 5
    timings = entry["timings"]
    for step in ("proxy_s", "poisson_scene_s", "poisson_object_s", "conflicts_s", "patch_s", "object_carving_s",
                 "inpainting_s", "scene_texture_s"):
        assert timings[step] > 0, step
    steps = sum(t for step, t in timings.items() if step != "total_s")
    assert 0.9 * timings["total_s"] < steps <= timings["total_s"] + 1e-6  # the steps are the stage: 99.9 % here
    assert entry["metrics"]["mask_source"] == "dataset masks"
    assert entry["metrics"]["carving_mask_width_px"] == 3  # given masks: M_O^proj adds only missed regions
    assert entry["metrics"]["carving_pixels_added"] == 0  # none missed: the projected ball lies within its masks


def test_click_masks_are_marked_as_our_estimate(run, tmp_path):
    import shutil

    from decoupled_gaussian.restore.stage import gt_object_masks
    from decoupled_gaussian.workspace import Workspace

    _, ws, _ = run
    copy = tmp_path / "ws"
    shutil.copytree(ws, copy)
    ws_c = Workspace(copy)
    cams = ws_c.cameras()
    shutil.copytree(copy / "segment" / "masks", copy / "segment" / "click_masks")
    projected = [np.ones((c.height, c.width), bool) for c in cams]
    assert gt_object_masks(ws_c, cams, projected, None)[2] is True
    assert gt_object_masks(ws_c, cams, projected, copy / "segment" / "masks")[2] is False


def test_carving_mask_width_follows_the_masks_source_unless_set():
    assert DecoupleConfig().carving_mask_width(masks_estimated=False) == 3
    assert DecoupleConfig().carving_mask_width(masks_estimated=True) == 1
    assert DecoupleConfig(projected_min_width_px=5).carving_mask_width(masks_estimated=True) == 5
    with pytest.raises(UserError, match="projected_min_width_px"):
        DecoupleConfig(projected_min_width_px=0).validate()
    c = DecoupleConfig(projected_min_width_px=2)
    assert DecoupleConfig.from_json(c.to_json()) == c


def test_restored_scene_beats_the_hole_inside_the_mask(run):
    scene, _, out = run
    raw, restored = scene.scene, out.result.scene
    gains = []
    for cam, truth, m in zip(scene.cameras, scene.scene_images, scene.masks):
        region = torch.from_numpy(dilate_mask(m, TINY.inpaint_dilation))
        with torch.no_grad():
            a = render_sh(raw.means, raw.quats, raw.scales, raw.opacities, raw.sh, cam)[0].clamp(0, 1)
            b = render_sh(restored.means, restored.quats, restored.scales, restored.opacities, restored.sh, cam)[0]
        gains.append(psnr(b.clamp(0, 1), truth, region) - psnr(a, truth, region))
    assert np.mean(gains) > 1.0


def test_patch_is_opaque_over_the_hole(run):
    """The patch closes a hole in an opaque surface: rendered alone, it covers the hole's pixels whole (a
    see-through patch shows the background through the table)."""
    scene, _, out = run
    p = out.result.patch
    torch.testing.assert_close(p.opacities, torch.full((len(p),), TINY.patch_opacity))
    full = scene.full_scene
    hole = full.subset(torch.from_numpy(np.hypot(*full.means[:, :2].numpy().T) < 0.8 * HOLE))
    for cam in scene.cameras:
        with torch.no_grad():
            seen = render_sh(hole.means, hole.quats, hole.scales, hole.opacities, hole.sh, cam)[1][..., 0] > 0.9
            alpha = render_sh(p.means, p.quats, p.scales, p.opacities, p.sh, cam)[1][..., 0]
        assert seen.sum() > 20 and float(alpha[seen].min()) > 0.98


def test_cli_errors_name_the_problem(tmp_path, capsys):
    assert main(["decouple", str(tmp_path)]) == 2
    assert "segment" in capsys.readouterr().err
    assert main(["decouple", str(tmp_path), "--inpainter", "lama", "--lama-checkpoint", str(tmp_path / "no.pt")]) == 2
    assert "--lama-checkpoint" in capsys.readouterr().err


def test_cli_flags_reach_the_config():
    from decoupled_gaussian.cli import build_parser
    from decoupled_gaussian.commands.restore import config_from_args

    args = build_parser().parse_args(["decouple", "ws", "--no-proxy", "--no-joint", "--no-dense", "--no-unce",
                                      "--object-iterations", "7", "--poisson-depth", "6"])
    c = config_from_args(args)
    assert ((c.proxy, c.joint, c.dense, c.unce, c.object_iterations, c.poisson_depth)
            == (False, False, False, False, 7, 6))
    assert DecoupleConfig.from_json(c.to_json()) == c


def test_object_label_is_the_one_overlapping_the_projected_mask():
    from decoupled_gaussian.restore.stage import object_label

    lab = np.zeros((8, 8), np.int64)
    lab[1:4, 1:4] = 1
    lab[4:8, 4:8] = 3
    proj = np.zeros((8, 8), bool)
    proj[4:7, 4:8] = True
    assert object_label([lab, None], [proj, proj]) == 3
    with pytest.raises(Exception, match="no non-zero label"):
        object_label([np.zeros((8, 8), np.int64)], [proj])


@pytest.mark.parametrize("drop", [True, False])
def test_scene_leftovers_inside_the_object_are_dropped(tmp_path, drop):
    """Scene Gaussians deep inside the ball (an imperfect selection) must not survive into the restored scene."""
    import dataclasses

    from decoupled_gaussian.gaussians import GaussianCloud
    from synthetic_restore import flat_cloud

    log.set_quiet(True)
    s = ball_on_plane(views=6, res=48)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(60, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    centre = np.array([0.0, 0.0, RADIUS])
    # half deep inside, half on the upper surface (where a selection's misses sit: the duck's were 0.7 mm off it)
    d[30:, 2] = np.abs(d[30:, 2])
    radii = np.concatenate([rng.uniform(0.1, 0.5, 30), np.full(30, 1.0)])[:, None]
    pts = centre + d * RADIUS * radii
    leftovers = flat_cloud(pts, d, np.tile([1.0, 0.0, 0.0], (60, 1)), 0.02)  # red: the ball and plane are not
    s = dataclasses.replace(s, scene=GaussianCloud.concat([s.scene, leftovers]))
    ws = write_workspace(tmp_path, s)
    out = decouple_workspace(ws, dataclasses.replace(TINY, drop_scene_leftovers=drop), test_every=0)
    restored = out.result.scene.means.cpu().numpy()
    r = np.linalg.norm(restored - centre, axis=1)
    on_or_in = int(((r < 1.02 * RADIUS) & (restored[:, 2] > 0.3 * RADIUS)).sum())  # above the plane's contact
    far_plane = int((np.linalg.norm(s.scene.means.numpy()[:, :2], axis=1) > 1.5 * RADIUS).sum())
    kept_far = int((np.linalg.norm(restored[:, :2], axis=1) > 1.5 * RADIUS).sum())
    if drop:
        assert out.result.metrics["scene_leftovers_dropped"] >= 57
        assert on_or_in == 0
        assert kept_far >= far_plane  # the plane away from the ball is all kept
        # the patch took its colours from the kept scene, not from the dropped red leftovers
        patch = read_ply(ws / "restore" / "patch.ply")
        rgb = sh0_to_rgb(patch.sh[:, 0]).numpy()
        assert int(((rgb[:, 0] - rgb[:, 1:].max(1)) > 0.3).sum()) == 0
    else:
        assert on_or_in >= 55  # the control: the leftovers really were there to drop
