"""The click masks' plane prior (segment/masks.py) on a sphere resting on a plane of the *same colour*.

Colour alone cannot separate the two, as the fox cannot be told from its
wallpaper by colour; height above the plane can. Truth is analytic: a pixel
shows the sphere when its ray passes within the radius of the centre.
"""
import math
from dataclasses import replace

import cv2
import numpy as np
import pytest
import torch

from decoupled_gaussian.cameras import camera_up
from decoupled_gaussian.errors import UserError
from decoupled_gaussian.gaussians import GaussianCloud, rotmat_to_quat
from decoupled_gaussian.render.helpers import camera_tensors
from decoupled_gaussian.render.rasterize import rasterize
from decoupled_gaussian.segment.config import SegmentConfig
from decoupled_gaussian.segment.masks import (
    ClickGrabCut,
    PlanePrior,
    SegmentInputs,
    backproject,
    click_ball,
    drop_unlabelled,
    fit_plane_prior,
    masks_left_out,
    negative_regions,
    plane_trimap,
    render_labels,
)
from decoupled_gaussian.segment.select import Click
from decoupled_gaussian.sh import rgb_to_sh0
from decoupled_gaussian.support import ransac_plane
from synthetic import checker_plane_gaussians, ring_cameras
from synthetic_objects import SPHERE_CENTRE, SPHERE_RADIUS, click_on_object, sphere_gaussians

COLOUR = np.array([0.75, 0.55, 0.35])
N_SPHERE = 1500


@pytest.fixture(scope="module")
def same_colour_scene():
    """Sphere on a plane, every Gaussian the same colour up to shared noise; images rendered from them
    (the sphere's Gaussians come last)."""
    pm, pq, ps, po, _ = checker_plane_gaussians(cells=40)
    sm, sq, ss = sphere_gaussians(N_SPHERE)
    means, quats, scales = torch.cat([pm, sm]), torch.cat([pq, sq]), torch.cat([ps, ss])
    opac = torch.cat([po, torch.full((len(sm),), 0.95)])
    rng = np.random.default_rng(0)
    rgb = torch.tensor(COLOUR + rng.normal(0, 0.04, (len(means), 3)), dtype=torch.float32).clamp(0, 1)
    cams = ring_cameras(6, 96, radius=2.0, height=1.4, fov_deg=50.0)
    images = []
    for cam in cams:
        viewmat, K, w, h = camera_tensors(cam)
        with torch.no_grad():
            img, _, _ = rasterize(means, quats, scales, opac, rgb, viewmat, K, w, h)
        images.append(img.clamp(0, 1))
    cloud = GaussianCloud(means, quats, torch.log(scales), torch.logit(opac), rgb_to_sh0(rgb)[:, None, :])
    return cloud, cams, images


def sphere_silhouette(cam) -> np.ndarray:
    """``[H, W]`` bool: pixels whose ray passes within the sphere's radius of its centre (analytic)."""
    v, u = np.mgrid[0 : cam.height, 0 : cam.width]
    rays = np.stack([(u + 0.5 - cam.cx) / cam.fx, (v + 0.5 - cam.cy) / cam.fy, np.ones(u.shape)], -1)
    rays = rays @ cam.camera_to_world[:3, :3].T
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    to_centre = SPHERE_CENTRE - cam.center
    along = rays @ to_centre
    return np.linalg.norm(to_centre) ** 2 - along ** 2 <= SPHERE_RADIUS ** 2


def sphere_coverage(cloud, cam) -> np.ndarray:
    """``[H, W]`` bool: where the sphere's own Gaussians alone reach opacity 0.5, the object as the images show it.

    At 96 px the splats blur the silhouette by about a pixel, so this is what a mask can match; the
    analytic silhouette checks it.
    """
    obj = cloud.subset(torch.arange(len(cloud)) >= len(cloud) - N_SPHERE)
    viewmat, K, w, h = camera_tensors(cam)
    with torch.no_grad():
        _, alpha, _ = rasterize(obj.means, obj.quats, obj.scales, obj.opacities, torch.ones(len(obj), 1),
                                viewmat, K, w, h)
    truth = alpha[..., 0].numpy() >= 0.5
    sil = sphere_silhouette(cam)
    assert (truth & sil).sum() == sil.sum() and truth.sum() < 1.5 * sil.sum()  # the analytic disc, a pixel wider
    return truth


def _ious(maps, cloud, cams):
    out = []
    for m, cam in zip(maps, cams):
        truth = sphere_coverage(cloud, cam)
        out.append((truth & (m > 0)).sum() / max((truth | (m > 0)).sum(), 1))
    return np.array(out)


def test_plane_prior_recovers_a_sphere_the_colour_of_its_plane(same_colour_scene):
    cloud, cams, images = same_colour_scene
    click = Click(0, *click_on_object(cams[0]))
    on = ClickGrabCut([click])
    with_prior = _ious(on.label_maps(SegmentInputs(cloud, cams, images, SegmentConfig())), cloud, cams)
    without = _ious(ClickGrabCut([click]).label_maps(SegmentInputs(cloud, cams, images,
                                                                    SegmentConfig(plane_prior=False))), cloud, cams)
    # A one-pixel rim is a fifth of a 22-px disc: 0.8 is a mask that matches up to about that rim.
    assert with_prior.min() > 0.75 and with_prior.mean() > 0.8, with_prior
    assert without.mean() < 0.3, without  # colour alone loses the sphere in the plane
    assert on.plane is not None and abs(on.plane.normal[2]) > math.cos(math.radians(2.0))
    assert abs(on.plane.offset) < 0.01


def test_fitted_plane_and_click_height_match_the_scene(same_colour_scene):
    cloud, cams, _ = same_colour_scene
    cam = cams[3]
    r = render_labels(cloud, torch.zeros(len(cloud)), cam)
    click = Click(3, *click_on_object(cam))
    rough = sphere_silhouette(cam)  # the colour-only mask would be wider; any rough object mask will do
    cfg = SegmentConfig()
    plane = fit_plane_prior(r, cam, [click], rough, cfg, extent=2.2)
    assert plane.normal[2] > math.cos(math.radians(2.0))  # z up: the cameras are above the plane
    # The click sees the sphere's front surface: height between the centre's and the top's (0.22 .. 0.44).
    surface = backproject(r.median_depth, cam)[int(click.y), int(click.x)]
    assert abs(plane.click_height - surface[2]) < 0.02 and 0.1 < plane.click_height < 2 * SPHERE_RADIUS
    assert plane.tolerance == pytest.approx(cfg.plane_tolerance * plane.click_height)


def test_a_click_on_the_plane_itself_turns_the_prior_off(same_colour_scene):
    cloud, cams, _ = same_colour_scene
    cam = cams[0]
    r = render_labels(cloud, torch.zeros(len(cloud)), cam)
    rough = np.zeros((cam.height, cam.width), bool)
    rough[:4, :4] = True
    assert fit_plane_prior(r, cam, [Click(0, 4.5, 60.5)], rough, SegmentConfig(), extent=2.2) is None


def test_plane_trimap_verdicts():
    h, w = 40, 40
    plane = PlanePrior(np.array([0.0, 0.0, 1.0]), 0.0, tolerance=0.1, click_height=1.0, inliers=0, candidates=0)
    heights = np.zeros((h, w))
    heights[10:20, 10:20] = 1.0  # the object, well off the plane
    heights[20:22, 10:20] = 0.05  # its contact rim, on the plane
    edges = np.zeros((h, w), bool)
    seed = np.full((h, w), cv2.GC_PR_BGD, np.uint8)
    seed[10:20, 10:20] = cv2.GC_PR_FGD
    cfg = SegmentConfig(plane_margin=3 / 40)
    out = plane_trimap(seed, heights, edges, plane, cfg)
    assert (out[10:20, 10:20] == cv2.GC_FGD).all()  # geometry decides: high and reached without an edge
    assert (out[20:22, 10:20] == cv2.GC_PR_BGD).all()  # the rim within the margin is left to GrabCut
    assert out[35, 35] == cv2.GC_BGD and out[5, 15] == cv2.GC_BGD and out[8, 15] == cv2.GC_PR_BGD  # 3-px margin
    edges[15, :] = True  # a depth edge across the object: beyond it nothing is reached, nothing is certain
    seed[16:20, 10:20] = cv2.GC_PR_BGD
    out = plane_trimap(seed, heights, edges, plane, cfg)
    assert (out[10:15, 10:20] == cv2.GC_FGD).all() and (out[16:20, 10:20] == cv2.GC_PR_BGD).all()
    edges[15, :] = False
    seed[16:20, 10:20] = cv2.GC_PR_FGD
    # A rendered mask that covers part of the object grows over the rest of its off-plane region.
    rendered = np.zeros((h, w), bool)
    rendered[10:14, 10:20] = True
    seed2 = np.full((h, w), cv2.GC_PR_BGD, np.uint8)
    seed2[rendered] = cv2.GC_PR_FGD
    reach = np.ones((h, w), bool)
    reach[18:] = False  # the lifted object's ball ends there
    out = plane_trimap(seed2, heights, edges, plane, cfg, rendered, reach)
    assert (out[10:18, 10:20] == cv2.GC_FGD).all() and (out[18:20, 10:20] == cv2.GC_PR_BGD).all()


def test_negative_click_marks_its_whole_region_but_never_the_clicked_one():
    labels = np.zeros((30, 30), np.int32)
    labels[2:10, 2:10] = 1  # the clicked object
    labels[15:25, 15:25] = 2  # a second thing the user rejects
    labels[12:14, :] = 0  # an edge
    region = negative_regions(labels, [Click(0, 5.5, 5.5)], [Click(0, 20.5, 20.5), Click(0, 3.5, 3.5)])
    assert region[15:25, 15:25].all() and not region[2:10, 2:10].any() and region.sum() == 100


def test_ransac_plane_faces_the_cameras():
    rng = np.random.default_rng(1)
    pts = np.c_[rng.uniform(-1, 1, (500, 2)), rng.normal(0, 0.002, 500)]
    for centre in ([0.0, 0.0, 3.0], [0.0, 0.0, -3.0]):
        normal, offset, inliers = ransac_plane(pts, np.array(centre), 0.01, 200, 0)
        assert np.sign(normal[2]) == np.sign(centre[2]) and abs(offset) < 0.01 and len(inliers) > 450


def test_plane_prior_config_is_checked():
    with pytest.raises(UserError, match="plane_tolerance"):
        SegmentConfig(plane_tolerance=0.5, plane_certain_height=0.2).validate()
    with pytest.raises(UserError, match="plane_margin"):
        SegmentConfig(plane_margin=-0.1).validate()


def test_label_veto_drops_visible_gaussians_the_masks_leave_out_and_keeps_hidden_ones(same_colour_scene):
    cloud, cams, images = same_colour_scene
    source = ClickGrabCut([Click(0, *click_on_object(cams[0]))])
    source.label_maps(SegmentInputs(cloud, cams, images, SegmentConfig()))
    means = cloud.means.numpy()
    sphere = np.arange(len(cloud)) >= len(cloud) - N_SPHERE
    far_plane = ~sphere & (np.linalg.norm(means[:, :2] - SPHERE_CENTRE[:2], axis=1) > 2 * SPHERE_RADIUS)
    under = ~sphere & (np.linalg.norm(means[:, :2] - SPHERE_CENTRE[:2], axis=1) < 0.3 * SPHERE_RADIUS)
    assert source.unlabelled[far_plane].mean() > 0.9  # seen, never in a mask
    assert source.unlabelled[sphere].mean() < 0.05 and not source.unlabelled[under].any()  # hidden under it
    everything = torch.ones(len(cloud), dtype=torch.bool)
    kept = drop_unlabelled(everything, source)
    assert torch.equal(kept, torch.as_tensor(~source.unlabelled))
    assert torch.equal(drop_unlabelled(everything, MaskDirLike()), everything)  # sources without it: unchanged


class MaskDirLike:
    name = "masks"


def test_a_mask_folders_labels_drop_what_they_leave_out_like_the_click_masks(same_colour_scene):
    """Label maps from files (the analytic silhouettes) know nothing of the Gaussians, so the selection's veto
    and reach come from the maps themselves: the plane they never cover goes, and so does a far cluster the
    features took for the object (hidden from every view by nothing, so the veto alone does not catch the
    ones no view sees), while the sphere and its hidden underside stay."""
    cloud, cams, images = same_colour_scene
    far = torch.tensor(SPHERE_CENTRE, dtype=torch.float32) + torch.tensor([0.0, 0.0, 6.0])
    floaters = GaussianCloud(far + 0.02 * torch.randn(40, 3, generator=torch.Generator().manual_seed(0)),
                             cloud.quats[:40], cloud.log_scales[:40], cloud.opacity_logits[:40], cloud.sh[:40])
    scene = GaussianCloud.concat([cloud, floaters])
    labels = [sphere_silhouette(cam).astype(np.int64) for cam in cams]
    out = masks_left_out(SegmentInputs(scene, cams, images, SegmentConfig()), labels, 1)
    means = cloud.means.numpy()
    sphere = np.arange(len(cloud)) >= len(cloud) - N_SPHERE
    far_plane = ~sphere & (np.linalg.norm(means[:, :2] - SPHERE_CENTRE[:2], axis=1) > 2 * SPHERE_RADIUS)
    under = ~sphere & (np.linalg.norm(means[:, :2] - SPHERE_CENTRE[:2], axis=1) < 0.3 * SPHERE_RADIUS)
    assert out[len(cloud):].all()  # the far cluster: beyond the masks' reach
    assert out[:len(cloud)][far_plane].mean() > 0.9
    assert out[:len(cloud)][sphere].mean() < 0.05 and not out[:len(cloud)][under].any()
    everything = torch.ones(len(scene), dtype=torch.bool)
    kept = drop_unlabelled(everything, MaskDirLike(), SegmentInputs(scene, cams, images, SegmentConfig()), labels, 1)
    assert torch.equal(kept, torch.as_tensor(~out))


def test_camera_up_is_the_orbits_up_and_none_when_views_disagree():
    cams = ring_cameras(8, 32, radius=2.0, height=1.4)
    assert np.degrees(np.arccos(camera_up(cams) @ [0.0, 0.0, 1.0])) < 0.5
    mixed = cams[:4] + [replace(c, world_to_camera=np.diag([1.0, -1.0, -1.0, 1.0]) @ c.world_to_camera)
                        for c in cams[4:]]  # half of them upside down
    assert camera_up(mixed) is None


@pytest.fixture(scope="module")
def draped_table_scene():
    """The sphere on a small table top (z = 0, 1.2 wide) whose front is a cloth falling 1.2 below it, seen from
    a camera a little above the top: the cloth's face is the view's largest plane, as a draped skirt is
    from bonsai's low views."""
    tm, tq, ts, to, _ = checker_plane_gaussians(cells=30, half=0.6)
    cm, _, cs, co, _ = checker_plane_gaussians(cells=40, half=0.6)
    cm = torch.stack([torch.full_like(cm[:, 0], 0.6), cm[:, 0], 0.5 * (cm[:, 1] - 0.6) * 2], 1)  # x = 0.6 face
    cq = torch.tensor([[math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0]]).expand(len(cm), 4)
    sm, sq, ss = sphere_gaussians(N_SPHERE)
    means, quats, scales = torch.cat([tm, cm, sm]), torch.cat([tq, cq, sq]), torch.cat([ts, cs, ss])
    opac = torch.full((len(means),), 0.95)
    cloud = GaussianCloud(means, quats, torch.log(scales), torch.logit(opac),
                          rgb_to_sh0(torch.full((len(means), 3), 0.5))[:, None, :])
    return cloud, ring_cameras(6, 96, radius=2.0, height=0.5, fov_deg=50.0)


def test_plane_prior_takes_the_level_table_top_over_a_larger_draped_side(draped_table_scene):
    cloud, cams = draped_table_scene
    cam = cams[0]  # at +x, facing the cloth
    r = render_labels(cloud, torch.zeros(len(cloud)), cam)
    click, rough = Click(0, *click_on_object(cam)), sphere_silhouette(cam)
    level = fit_plane_prior(r, cam, [click], rough, SegmentConfig(), 2.2, up=camera_up(cams))
    assert level is not None and level.normal[2] > math.cos(math.radians(2.0)) and abs(level.offset) < 0.01
    # without the cameras' up the dominant plane is the cloth, and the click (in front of it) is not above it
    assert fit_plane_prior(r, cam, [click], rough, SegmentConfig(), 2.2) is None


def test_a_level_plane_too_small_to_be_a_surface_gives_way_to_the_dominant_one(draped_table_scene):
    cloud, cams = draped_table_scene
    cam = cams[0]
    r = render_labels(cloud, torch.zeros(len(cloud)), cam)
    click, rough = Click(0, *click_on_object(cam)), sphere_silhouette(cam)
    # the table top is well under 90 % of the surface searched: at that minimum fraction it counts as a ledge,
    # and the dominant plane (the cloth, which the click is not above) is all that is left
    cfg = SegmentConfig(plane_level_min_fraction=0.9)
    assert fit_plane_prior(r, cam, [click], rough, cfg, 2.2, up=camera_up(cams)) is None


def flat_face(cells: int, size: tuple[float, float], rotation, centre):
    """A grey rectangle of flat Gaussians, ``size`` (w, h), turned by ``rotation`` (its normal the last column)."""
    m, _, s, _, _ = checker_plane_gaussians(cells=cells, half=0.5)
    rotation = torch.tensor(rotation, dtype=torch.float32)
    m = (m * torch.tensor([size[0], size[1], 0.0])) @ rotation.T + torch.tensor(centre, dtype=torch.float32)
    return m, rotmat_to_quat(rotation[None]).expand(len(m), 4), s * torch.tensor([size[0], size[1], 1.0])


def test_the_level_plane_is_looked_for_below_the_click_not_on_the_objects_top():
    """A box (0.4 high, 1.1 wide) on a table hardly wider, clicked on its side, with a rough mask of the click's
    disc only (bonsai's rough GrabCut mask was 34 px): the box's top is the larger level surface in the search,
    and the click lies below it, so taking it turned the prior off. The table under the click is the plane."""
    table, box, height = 0.7, 0.55, 0.4
    to_x, to_y = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], [[1, 0, 0], [0, 0, 1], [0, -1, 0]]
    faces = [flat_face(40, (2 * table, 2 * table), np.eye(3), [0, 0, 0]),
             flat_face(24, (2 * box, 2 * box), np.eye(3), [0, 0, height])]
    faces += [flat_face(24, (height, 2 * box), r, c) for r, c in
              ((to_x, [box, 0, height / 2]), (to_x, [-box, 0, height / 2]),
               (to_y, [0, box, height / 2]), (to_y, [0, -box, height / 2]))]
    means, quats, scales = (torch.cat([f[k] for f in faces]) for k in range(3))
    cloud = GaussianCloud(means, quats, torch.log(scales), torch.logit(torch.full((len(means),), 0.95)),
                          rgb_to_sh0(torch.full((len(means), 3), 0.5))[:, None, :])
    cams = ring_cameras(6, 96, radius=2.0, height=1.4, fov_deg=50.0)
    cam = cams[0]  # at +x, above the table: the box's +x side faces it
    r = render_labels(cloud, torch.zeros(len(cloud)), cam)
    uv, _ = cam.project(np.array([[box, 0.0, 0.4 * height]]))
    click = Click(0, float(uv[0, 0]), float(uv[0, 1]))
    v, u = np.mgrid[0:cam.height, 0:cam.width]
    rough = (u + 0.5 - click.x) ** 2 + (v + 0.5 - click.y) ** 2 <= 12 ** 2
    plane = fit_plane_prior(r, cam, [click], rough, SegmentConfig(), 2.2, up=camera_up(cams))
    assert plane is not None and plane.normal[2] > math.cos(math.radians(1.0)) and abs(plane.offset) < 0.01
    assert plane.click_height == pytest.approx(0.4 * height, abs=0.01)


def test_the_click_balls_radius_is_the_objects_width_though_the_mask_shows_the_wall_behind():
    """A sphere 2.5 units in front of a wall, its mask the silhouette grown by 3 px (as a canopy's mask holds
    gaps onto the wall): the mask's surface points reach the wall, its lateral radius stays the sphere's."""
    sm, sq, ss = sphere_gaussians(N_SPHERE)
    wm, wq, ws = flat_face(40, (3.0, 3.0), [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], [SPHERE_CENTRE[0] - 2.5, 0, 0.2])
    means, quats, scales = torch.cat([sm, wm]), torch.cat([sq, wq]), torch.cat([ss, ws])
    cloud = GaussianCloud(means, quats, torch.log(scales), torch.logit(torch.full((len(means),), 0.95)),
                          rgb_to_sh0(torch.full((len(means), 3), 0.5))[:, None, :])
    cam = ring_cameras(6, 96, radius=2.0, height=0.3, fov_deg=50.0)[0]  # at +x, the wall behind the sphere
    r = render_labels(cloud, torch.zeros(len(cloud)), cam)
    mask = cv2.dilate(sphere_silhouette(cam).astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    centre, radius = click_ball(mask, r, cam)
    assert np.linalg.norm(centre - SPHERE_CENTRE) < SPHERE_RADIUS  # on the surface the view sees
    grown = SPHERE_RADIUS + 3 * np.linalg.norm(SPHERE_CENTRE - cam.center) / cam.fx  # 3 px at the sphere
    assert SPHERE_RADIUS * 0.8 < radius < grown
    # measured in 3D, the same mask reaches the wall: the radius the lift's reach used to come from
    v, u = np.nonzero(mask & (r.median_depth > 0))
    in_3d = np.linalg.norm(cam.backproject(u, v, r.median_depth[v, u]) - centre, axis=-1)
    assert np.percentile(in_3d, 95) > 2.0


def test_gaussians_under_the_plane_or_far_from_the_masks_object_are_never_the_object(same_colour_scene):
    cloud, cams, images = same_colour_scene
    under = torch.tensor([[0.1, -0.1, -0.3], [0.5, 0.4, -0.6], [SPHERE_CENTRE[0], SPHERE_CENTRE[1], -0.1],
                          [3.0, 3.0, 2.0]], dtype=torch.float32)  # three under the plane, a floater far above
    k = len(under)
    extended = GaussianCloud(torch.cat([cloud.means, under]), torch.cat([cloud.quats, cloud.quats[:k]]),
                             torch.cat([cloud.log_scales, cloud.log_scales[-k:]]),
                             torch.cat([cloud.opacity_logits, cloud.opacity_logits[-k:]]),
                             torch.cat([cloud.sh, cloud.sh[-k:]]))
    source = ClickGrabCut([Click(0, *click_on_object(cams[0]))])
    source.label_maps(SegmentInputs(extended, cams, images, SegmentConfig(label_veto=0.0)))
    assert source.plane is not None and source.unlabelled[-k:].all()  # hidden below the table or far: out
    sphere = slice(len(cloud) - N_SPHERE, len(cloud))
    assert not source.unlabelled[sphere].any()  # the sphere touches the plane but never goes under it
