"""Unit tests of the segment stage's pieces on hand-made inputs with known answers."""
import math

import cv2
import numpy as np
import pytest
import torch

from decoupled_gaussian.cameras import Camera, look_at
from decoupled_gaussian.errors import UserError
from decoupled_gaussian.gaussians import GaussianCloud
from decoupled_gaussian.io.masks import write_masks
from decoupled_gaussian.segment.config import SegmentConfig
from decoupled_gaussian.segment.features import IGNORE, AffinityModel, smooth_features
from decoupled_gaussian.segment.masks import MaskDir, SegmentInputs, contiguous_labels, grabcut, mask_seed
from decoupled_gaussian.segment.select import Click, connected_to_clicks, parse_click, remove_outliers, select_object
from decoupled_gaussian.support import fit_support_plane, parse_up


def _camera(name="000", res=32, eye=(0.0, 0.0, 3.0)):
    f = 0.5 * res / math.tan(math.radians(25))
    return Camera(name, f, f, res / 2, res / 2, res, res, look_at(eye, [0, 0, 0], [0, 1, 0]))


# ---------------------------------------------------------------- label maps


def test_contiguous_labels_renumbers_and_keeps_background_and_ignore():
    a = np.array([[0, 255], [255, IGNORE]])
    b = np.array([[7, 0], [0, 255]])
    ra, rb = contiguous_labels([a, b])
    np.testing.assert_array_equal(ra, [[0, 2], [2, IGNORE]])
    np.testing.assert_array_equal(rb, [[1, 0], [0, 2]])


def test_mask_dir_matches_views_by_image_stem_or_camera_name(tmp_path):
    cams = [_camera("a"), _camera("b"), _camera("c")]
    cams[0].image_path = tmp_path / "imgs" / "frame_0.jpg"
    masks = tmp_path / "m"
    masks.mkdir()
    m = np.zeros((32, 32), np.uint8)
    m[4:10, 5:20] = 255
    cv2.imwrite(str(masks / "frame_0.png"), m)  # by image stem
    cv2.imwrite(str(masks / "b.png"), 255 - m)  # by camera name; view c has none
    src = MaskDir(masks)
    maps = src.label_maps(SegmentInputs(None, cams, [], SegmentConfig()))
    np.testing.assert_array_equal(maps[0], (m > 0).astype(np.int64))
    np.testing.assert_array_equal(maps[1], (m == 0).astype(np.int64))
    assert (maps[2] == IGNORE).all() and src.missing == ["c"]


def test_mask_dir_without_any_file_names_the_flag(tmp_path):
    (tmp_path / "m").mkdir()
    with pytest.raises(UserError, match="--masks .*no mask file"):
        MaskDir(tmp_path / "m").label_maps(SegmentInputs(None, [_camera()], [], SegmentConfig()))
    with pytest.raises(UserError, match="not a folder"):
        MaskDir(tmp_path / "nope").label_maps(SegmentInputs(None, [_camera()], [], SegmentConfig()))


def test_written_masks_read_back_without_undistorting_again(tmp_path):
    cam = _camera()
    cam.distortion = (0.3, 0.0, 0.0, 0.0)  # strong: undistorting twice would move the edges
    m = np.zeros((32, 32), bool)
    m[3:29, 2:12] = True
    write_masks(tmp_path / "out", [cam], [m])
    back = MaskDir(tmp_path / "out").label_maps(SegmentInputs(None, [cam], [], SegmentConfig()))[0]
    np.testing.assert_array_equal(back, m.astype(np.int64))


def test_grabcut_recovers_a_colour_disc_from_a_rough_seed():
    h = w = 48
    v, u = np.mgrid[0:h, 0:w]
    truth = (u - 24) ** 2 + (v - 20) ** 2 < 10 ** 2
    rng = np.random.default_rng(0)
    img = np.where(truth[..., None], [0.2, 0.8, 0.3], [0.6, 0.4, 0.2]) + rng.normal(0, 0.03, (h, w, 3))
    rough = (u - 26) ** 2 + (v - 21) ** 2 < 8 ** 2  # shifted and too small
    got = grabcut(img, mask_seed(rough, inner=2, band=6), 5)
    iou = (got & truth).sum() / (got | truth).sum()
    assert iou > 0.9


# ---------------------------------------------------------------- clicks and selection


def test_parse_click_accepts_index_or_name_and_rejects_bad_input():
    cams = [_camera("left"), _camera("right")]
    assert parse_click("1:3.5,7", cams) == Click(1, 3.5, 7.0)
    assert parse_click("left:0,0", cams).view == 0
    for bad, msg in (("1-3,4", "expected VIEW:X,Y"), ("5:1,1", "no view '5'"), ("0:40,1", "outside")):
        with pytest.raises(UserError, match=msg):
            parse_click(bad, cams)
    with pytest.raises(UserError, match="--click-negative"):
        parse_click("x", cams, "--click-negative")


def _two_blob_cloud(n=200, seed=0):
    """Blob A at x=-0.5 and blob B at x=+0.5 (small isotropic Gaussians), features e0 vs e1 plus noise."""
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(n, 3, generator=g) * 0.08 + torch.tensor([-0.5, 0.0, 0.0])
    b = torch.randn(n, 3, generator=g) * 0.08 + torch.tensor([0.5, 0.0, 0.0])
    means = torch.cat([a, b])
    cloud = GaussianCloud(means, torch.tensor([[1.0, 0, 0, 0]]).expand(2 * n, 4).clone(),
                          torch.full((2 * n, 3), math.log(0.05)), torch.full((2 * n,), 4.0),
                          torch.zeros(2 * n, 1, 3))
    feats = torch.zeros(2 * n, 4)
    feats[:n, 0], feats[n:, 1] = 1.0, 1.0
    feats += 0.05 * torch.randn(2 * n, 4, generator=g)
    return cloud, feats


def _pixel_of(cam, point):
    uv, _ = cam.project(np.asarray([point], dtype=np.float64))
    return float(uv[0, 0]), float(uv[0, 1])


def test_click_selects_exactly_the_blob_under_it():
    cloud, feats = _two_blob_cloud()
    cam = _camera()
    cfg = SegmentConfig(tau=0.8, outlier_k=8, outlier_std_ratio=3.0)
    x, y = _pixel_of(cam, [0.5, 0, 0])
    sel = select_object(cloud, feats, [cam], [Click(0, x, y)], cfg)
    truth = torch.arange(len(cloud)) >= len(cloud) // 2
    assert (sel.mask & ~truth).sum() == 0
    assert (sel.mask & truth).sum() >= 0.95 * truth.sum()


def test_class_head_vetoes_similar_features_of_another_class():
    cloud, feats = _two_blob_cloud()
    feats[:, 2] = 3.0  # both blobs now point the same way (cos > 0.9 everywhere)
    cam = _camera()
    n = len(cloud) // 2
    # ζ separates the blobs on channels 0/1 although cosine no longer can.
    model = AffinityModel(feats, torch.tensor([[5.0, -5, 0, 0], [-5.0, 5, 0, 0]]), torch.zeros(2))
    x, y = _pixel_of(cam, [-0.5, 0, 0])
    cfg = SegmentConfig(tau=0.8, connect_reach=0)  # the blobs lie apart: without the cut, cosine alone fails
    assert select_object(cloud, feats, [cam], [Click(0, x, y)], cfg).mask[n:].sum() > 0.9 * n
    sel = select_object(cloud, model, [cam], [Click(0, x, y)], cfg)
    assert sel.query_class == 0 and sel.mask[n:].sum() == 0 and sel.mask[:n].sum() > 0.9 * n


def test_negative_click_removes_the_gaussians_that_look_like_it():
    cloud, feats = _two_blob_cloud()
    feats[:, 2] = 3.0
    cam = _camera()
    n = len(cloud) // 2
    xa, ya = _pixel_of(cam, [-0.5, 0, 0])
    xb, yb = _pixel_of(cam, [0.5, 0, 0])
    sel = select_object(cloud, feats, [cam], [Click(0, xa, ya)], SegmentConfig(tau=0.8), [Click(0, xb, yb)])
    assert sel.mask[n:].sum() == 0 and sel.mask[:n].sum() > 0.9 * n


def test_only_the_parts_connected_to_a_click_stay():
    """Two blobs that look alike: cosine alone selects both; a click on one keeps it and cuts the other, apart in
    space; a click on each keeps both."""
    cloud, feats = _two_blob_cloud()
    feats[:] = torch.tensor([1.0, 0, 0, 0])
    cam, n = _camera(), len(cloud) // 2
    a, b = Click(0, *_pixel_of(cam, [-0.5, 0, 0])), Click(0, *_pixel_of(cam, [0.5, 0, 0]))
    assert select_object(cloud, feats, [cam], [a], SegmentConfig(tau=0.8, connect_reach=0)).mask.float().mean() > 0.97
    sel = select_object(cloud, feats, [cam], [a], SegmentConfig(tau=0.8, connect_reach=8.0))
    assert sel.mask[:n].float().mean() > 0.97 and not sel.mask[n:].any()
    assert sel.disconnected >= 0.97 * n
    both = select_object(cloud, feats, [cam], [a, b], SegmentConfig(tau=0.8, connect_reach=8.0))
    assert both.mask.float().mean() > 0.97 and both.disconnected == 0


def test_a_bridge_of_gaussians_joins_two_parts_and_a_gap_cuts_them():
    g = torch.Generator().manual_seed(3)
    blobs = torch.cat([torch.randn(300, 3, generator=g) * 0.05 + torch.tensor([x, 0.0, 0.0]) for x in (-1.0, 1.0)])
    spacing = float(np.median(np.sort(torch.cdist(blobs, blobs).numpy(), 1)[:, 1]))
    bridge = torch.stack([torch.linspace(-1, 1, int(2 / spacing)), torch.zeros(int(2 / spacing)),
                          torch.zeros(int(2 / spacing))], 1)
    click = np.array([[-1.0, 0.0, 0.0]])
    alone = connected_to_clicks(blobs, torch.ones(600, dtype=torch.bool), click, reach=8.0)
    assert alone[:300].all() and not alone[300:].any()
    means = torch.cat([blobs, bridge])
    joined = connected_to_clicks(means, torch.ones(len(means), dtype=torch.bool), click, reach=8.0)
    assert joined.all()
    assert connected_to_clicks(blobs, torch.ones(600, dtype=torch.bool), click, reach=0).all()


def test_click_on_empty_space_is_a_user_error():
    cloud, feats = _two_blob_cloud()
    with pytest.raises(UserError, match="hits no surface"):
        select_object(cloud, feats, [_camera()], [Click(0, 1.0, 1.0)], SegmentConfig())


def test_outlier_removal_drops_far_strays_and_keeps_the_blob():
    g = torch.Generator().manual_seed(1)
    blob = torch.randn(300, 3, generator=g) * 0.05
    strays = torch.tensor([[1.0, 0, 0], [0, -1.2, 0.3], [0.8, 0.8, 0.8]])
    means = torch.cat([blob, strays])
    kept = remove_outliers(means, torch.ones(len(means), dtype=torch.bool), k=16, std_ratio=2.0)
    assert not kept[300:].any()
    assert kept[:300].float().mean() > 0.95


def test_smoothing_is_the_knn_mean_and_fixes_a_lone_flipped_feature():
    g = torch.Generator().manual_seed(2)
    means = torch.rand(60, 3, generator=g)
    feats = torch.randn(60, 5, generator=g)
    k = 6
    d = torch.cdist(means, means)
    ref = feats[d.argsort(dim=1)[:, :k]].mean(1)  # brute-force reference
    torch.testing.assert_close(smooth_features(means, feats, k), ref)
    grid = torch.stack(torch.meshgrid(*[torch.arange(5.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    f = torch.tensor([[1.0, 0.0]]).repeat(len(grid), 1)
    f[62] = torch.tensor([-1.0, 0.0])  # an interior Gaussian mislabelled
    assert smooth_features(grid, f, 7)[62, 0] > 0.5


# ---------------------------------------------------------------- support plane


def _plane_scene(normal, rng, n=3000, noise=0.002):
    """Points on the plane through the origin with ``normal``, a blob on it, and a wall far away."""
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    t1 = np.cross(normal, [0.3, 0.5, 0.8])
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(normal, t1)
    uv = rng.uniform(-1.5, 1.5, (n, 2))
    plane = uv[:, :1] * t1 + uv[:, 1:] * t2 + rng.normal(0, noise, (n, 1)) * normal
    blob = 0.2 * normal + rng.normal(0, 0.07, (400, 3))
    wall = 1.4 * t1 + rng.uniform(-1.5, 1.5, (n, 1)) * t2 + rng.uniform(0, 2, (n, 1)) * normal  # big, but far
    cams = np.stack([2.5 * normal + 2 * np.cos(a) * t1 + 2 * np.sin(a) * t2 for a in np.linspace(0, 6, 8)])
    return normal, np.concatenate([plane, wall]), blob, cams


def test_ransac_finds_the_contact_plane_not_the_bigger_wall():
    rng = np.random.default_rng(0)
    normal, scene, blob, cams = _plane_scene([0.2, -0.3, 1.0], rng)
    sp = fit_support_plane(scene, blob, cams, extent=3.0, config=SegmentConfig(ransac_distance=0.005))
    assert math.degrees(math.acos(min(1.0, float(sp.normal @ normal)))) < 0.5
    assert abs(sp.offset) < 0.01
    np.testing.assert_allclose(sp.gravity, -sp.normal)  # gravity points from the cameras into the support
    assert sp.gravity_source == "plane" and (sp.distance(cams) > 0).all()
    assert (np.abs(sp.distance(scene[sp.inliers])) <= sp.threshold + 1e-9).all()


def test_ransac_plane_is_reproducible_and_finds_the_plane_among_outliers():
    from decoupled_gaussian.support import ransac_plane

    rng = np.random.default_rng(5)
    normal = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])
    t1 = np.cross(normal, [1.0, 0, 0])
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(normal, t1)
    uv = rng.uniform(-1, 1, (3000, 2))
    plane = uv[:, :1] * t1 + uv[:, 1:] * t2 + 0.5 * normal + rng.normal(0, 0.002, (3000, 1)) * normal
    points = np.concatenate([plane, rng.uniform(-2, 2, (2000, 3))])  # 40 % outliers
    first = ransac_plane(points, np.array([[0.0, 0.0, 5.0]]), 0.01, 500, seed=3)
    second = ransac_plane(points, np.array([[0.0, 0.0, 5.0]]), 0.01, 500, seed=3)
    assert np.array_equal(first[0], second[0]) and first[1] == second[1] and np.array_equal(first[2], second[2])
    n, offset, inl = first
    assert math.degrees(math.acos(min(1.0, float(n @ normal)))) < 0.2 and abs(offset + 0.5) < 0.002
    assert set(range(3000)) <= set(inl.tolist()) and len(inl) < 3000 + 0.02 * 2000  # the plane and few others


def test_a_prior_plane_keeps_the_support_search_on_a_small_top_beside_larger_draped_sides():
    rng = np.random.default_rng(4)
    top = np.c_[rng.uniform(-0.2, 0.2, (300, 2)), rng.normal(0, 0.002, 300)]  # a small table top, z = 0
    sides = [np.c_[np.full(6000, x), rng.uniform(-0.2, 0.2, 6000), rng.uniform(-1.5, 0, 6000)] for x in (-0.2, 0.2)]
    scene = np.concatenate([top, *sides])  # a cloth's two sides hang 1.5 below it, denser than the top
    blob = np.c_[rng.normal(0, 0.05, (400, 2)), rng.uniform(0.0, 1.0, 400)]  # a tall object standing on the top
    cams = np.array([[2.0, 0.3, 0.4], [-2.0, 0.1, 0.5], [0.2, 2.0, 0.4], [0.1, -2.0, 0.6]])
    cfg = SegmentConfig(ransac_distance=0.005)
    assert abs(fit_support_plane(scene, blob, cams, 3.0, cfg).normal[0]) > 0.99  # the search alone: a side
    rough = np.array([0.02, 0.0, 1.0]) / np.hypot(0.02, 1.0)  # the click masks' plane, 1.1° off
    sp = fit_support_plane(scene, blob, cams, 3.0, cfg, prior=(rough, 0.01, 0.05))
    assert sp.normal[2] > math.cos(math.radians(1.5)) and abs(sp.offset) < 0.01


def test_up_overrides_gravity_and_bad_up_is_rejected():
    rng = np.random.default_rng(1)
    _, scene, blob, cams = _plane_scene([1.0, 0.0, 0.0], rng)  # a wall-mounted object
    up = parse_up("0,0,2")
    np.testing.assert_allclose(up, [0, 0, 1])
    sp = fit_support_plane(scene, blob, cams, 3.0, SegmentConfig(), up)
    np.testing.assert_allclose(sp.gravity, [0, 0, -1])
    assert sp.gravity_source == "--up" and abs(sp.normal[0]) > 0.999
    for bad in ("0,0", "a,b,c", "0,0,0"):
        with pytest.raises(UserError, match="--up"):
            parse_up(bad)


def test_an_object_not_touching_the_plane_is_a_user_error():
    rng = np.random.default_rng(3)
    normal, scene, blob, cams = _plane_scene([0.0, 0.0, 1.0], rng)
    cfg = SegmentConfig(ransac_distance=0.005, footprint_scale=6.0)
    fit_support_plane(scene, blob, cams, 3.0, cfg)  # resting on it: fine
    with pytest.raises(UserError, match="does not touch"):
        fit_support_plane(scene, blob + 0.6 * normal, cams, 3.0, cfg)


def test_no_scene_near_the_object_is_a_user_error():
    blob = np.random.default_rng(2).normal(0, 0.05, (100, 3))
    far = blob + 10.0
    with pytest.raises(UserError, match="no support surface"):
        fit_support_plane(far, blob, np.ones((2, 3)), 1.0, SegmentConfig())


def test_config_round_trip_and_unknown_keys():
    cfg = SegmentConfig(tau=0.7)
    assert SegmentConfig.from_json(cfg.to_json()) == cfg
    with pytest.raises(UserError, match="unknown key.*taux"):
        SegmentConfig.from_json({"taux": 1})
    with pytest.raises(UserError, match="tau"):
        SegmentConfig(tau=2.0).validate()


def test_click_seed_floods_up_to_the_depth_edge_of_the_clicked_box():
    import cv2 as _cv2

    from decoupled_gaussian.segment.masks import click_seed, discontinuities

    h = w = 40
    depth = np.full((h, w), 3.0)
    depth[10:22, 12:26] = 2.0  # a box in front of a wall
    normal = np.zeros((h, w, 3))
    normal[..., 2] = -1.0
    edges = discontinuities(depth, normal, np.ones((h, w)))
    seed = click_seed((h, w), edges, [Click(0, 18.5, 15.5)], [Click(0, 30.5, 30.5)], radius=1)
    prob_fg = (seed == _cv2.GC_PR_FGD) | (seed == _cv2.GC_FGD)
    box = np.zeros((h, w), bool)
    box[10:22, 12:26] = True
    assert not (prob_fg & ~box).any()  # never past the depth edge
    assert prob_fg[11:21, 13:25].all()  # the whole box inside its one-pixel edge ring
    assert seed[30, 30] == _cv2.GC_BGD and seed[15, 18] == _cv2.GC_FGD


def test_discontinuities_without_creases_keep_depth_jumps_and_drop_a_fold():
    from decoupled_gaussian.segment.masks import discontinuities

    h = w = 40
    depth = np.full((h, w), 3.0)
    depth[10:22, 12:26] = 2.0  # a box in front of a wall
    normal = np.zeros((h, w, 3))
    normal[..., 2] = -1.0
    normal[:, 30:] = [0.0, -0.8, -0.6]  # a 53° fold in the wall at column 30, no depth change
    creases, jumps = discontinuities(depth, normal, np.ones((h, w))), discontinuities(
        depth, normal, np.ones((h, w)), angle_deg=None)
    assert creases[:, 29:31].all() and not jumps[:, 29:31].any()
    assert (creases[10:22, 11] == jumps[10:22, 11]).all() and jumps[10:22, 11].all()  # the box's edge in both


def test_lift_votes_only_for_the_visible_gaussian_on_a_ray():
    from decoupled_gaussian.segment.masks import lift_masks, render_labels

    cam = _camera(res=32)
    # A front sheet at z=0.5 covering the centre, and one Gaussian right behind it at z=-0.5.
    u = torch.linspace(-0.3, 0.3, 7)
    gx, gy = torch.meshgrid(u, u, indexing="ij")
    front = torch.stack([gx.flatten(), gy.flatten(), torch.full((49,), 0.5)], -1)
    means = torch.cat([front, torch.tensor([[0.0, 0.0, -0.5]])])
    n = len(means)
    cloud = GaussianCloud(means, torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
                          torch.log(torch.tensor([[0.06, 0.06, 0.001]])).repeat(n, 1),
                          torch.full((n,), 5.0), torch.zeros(n, 1, 3))
    depth = render_labels(cloud, torch.zeros(n), cam).depth
    votes = lift_masks(cloud, [cam], {0: np.ones((32, 32), bool)}, {0: depth})
    assert (votes[:49] == 1).all() and votes[49] == 0
    half = np.zeros((32, 32), bool)
    half[:, :16] = True  # left half of the image: x < 0 in this camera
    votes = lift_masks(cloud, [cam], {0: half}, {0: depth})
    uv, _ = cam.project(front.numpy().astype(np.float64))
    np.testing.assert_array_equal(votes[:49].numpy() == 1, uv[:, 0] < 16)


def _turned(seed: int = 3) -> np.ndarray:
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


@pytest.mark.parametrize("seed", [0, 1])
def test_support_rim_is_the_cloth_around_the_base_and_below_it_not_the_objects_bottom(seed):
    """A box stand (sides and top) and a ball on a plane, selected with a ring of the surface around the box, a
    drape below the plane and a skirt of surface at the box's foot: exactly the ring, the drape and, given the
    normals, the skirt are the support's; the box's lowest side Gaussians and the ball's belly, inside their own
    footprints, stay. Under a random rotation of the world."""
    from decoupled_gaussian.support import SupportPlane, support_rim

    rng = np.random.default_rng(seed)
    R = _turned(seed)
    u = rng.uniform(-0.2, 0.2, (2, 1600))  # the box's 0.4 x 0.4 footprint, 0.3 high
    z = rng.uniform(0.0, 0.3, 1600)
    sides = np.concatenate([np.c_[np.full(400, s * 0.2), u[0, k:k + 400], z[k:k + 400]] for s, k in ((-1, 0), (1, 400))]
                           + [np.c_[u[0, k:k + 400], np.full(400, s * 0.2), z[k:k + 400]] for s, k in ((-1, 800),
                                                                                                    (1, 1200))])
    top = np.c_[u.T[:400], np.full(400, 0.3)]
    a = rng.uniform(0, 2 * np.pi, 300)
    square = rng.uniform(-0.3, 0.3, (3000, 2))
    square = square[np.abs(square).max(1) >= 0.24][:300]  # the surface's band 0.04-0.1 outside the box's sides
    ring = np.c_[square, rng.normal(0, 0.003, 300)]
    drape = np.c_[0.32 * np.cos(a[:100]), 0.32 * np.sin(a[:100]), rng.uniform(-0.2, -0.05, 100)]
    v = rng.normal(size=(600, 3))
    ball = v / np.linalg.norm(v, axis=1, keepdims=True) * 0.1 + [0.8, 0.0, 0.1]  # touches the plane at its bottom
    # a skirt: flat surface splats at the box's foot, within the band of its footprint (the bonsai's cloth)
    skirt = np.c_[rng.uniform(-0.21, 0.21, (2, 200)).T, rng.normal(0, 0.003, 200)]
    skirt[:100, 0] = np.sign(skirt[:100, 0]) * rng.uniform(0.2, 0.215, 100)
    pts = np.vstack([sides, top, ring, drape, skirt, ball])
    # oriented normals: the sides face out, the top and the surface up, the ball away from its centre
    normals = np.vstack([np.repeat(np.array([[-1.0, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0]]), 400, axis=0),
                         np.tile([0, 0, 1.0], (400 + 300 + 100 + 200, 1)),
                         v / np.linalg.norm(v, axis=1, keepdims=True)])
    truth = np.r_[np.zeros(len(sides) + len(top), bool), np.ones(len(ring) + len(drape), bool),
                  np.zeros(len(skirt), bool), np.zeros(600, bool)]
    skirt_at = slice(len(sides) + len(top) + len(ring) + len(drape), len(pts) - 600)
    normal = R[:, 2]
    shift = np.array([0.3, -1.0, 2.0])
    plane = SupportPlane(normal, -float(normal @ shift), -normal, "plane", np.zeros(0, np.int64), 0, 0.01)
    # the box and the ball are two objects: each is tested with the ring and the drape selected with it
    box, cloth = len(sides) + len(top), len(ring) + len(drape) + len(skirt)
    in_skirt = np.zeros(len(pts), bool)
    in_skirt[skirt_at] = True
    for obj in (np.r_[np.ones(box, bool), np.ones(cloth, bool), np.zeros(600, bool)],
                np.r_[np.zeros(box, bool), np.ones(cloth, bool), np.ones(600, bool)]):
        world = pts[obj] @ R.T + shift
        plain = support_rim(world, plane, band=0.02, slab=0.1)
        oriented = support_rim(world, plane, band=0.02, slab=0.1, normals=normals[obj] @ R.T)
        if obj[0]:  # the box: the skirt lies within the band of its footprint, and only its normals tell
            np.testing.assert_array_equal(plain, truth[obj])
        else:  # the skirt lies outside the ball's footprint as well; the ball's belly (within the band) stays
            belly = (pts[obj][:, 2] < 0.02) & (np.linalg.norm(pts[obj][:, :2] - [0.8, 0.0], axis=1) < 0.1)
            assert belly.sum() > 5 and not oriented[belly].any()
            np.testing.assert_array_equal(plain, (truth | in_skirt)[obj])
        np.testing.assert_array_equal(oriented, (truth | in_skirt)[obj])
