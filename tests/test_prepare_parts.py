"""Unit tests of the prepare stage's pieces: losses, densification ops, init, normal votes."""
import math

import numpy as np
import pytest
import torch
from skimage.metrics import structural_similarity

from decoupled_gaussian import densify_ops as ops
from decoupled_gaussian.cameras import Camera, look_at
from decoupled_gaussian.gaussians import GaussianCloud
from decoupled_gaussian.normals import voted_normals
from decoupled_gaussian.prepare.densify import DensifyConfig, DensifyStrategy
from decoupled_gaussian.prepare.init import cloud_from_points, knn_scales, random_points_in_frusta
from decoupled_gaussian.render.losses import psnr, ssim


def test_ssim_matches_scikit_image():
    rng = np.random.default_rng(0)
    a = rng.uniform(size=(40, 48, 3)).astype(np.float64)
    b = np.clip(a + rng.normal(scale=0.1, size=a.shape), 0, 1)
    ours = float(ssim(torch.from_numpy(a), torch.from_numpy(b)))
    # skimage with the same Gaussian window; it crops the border, we zero-pad (as 3DGS), so compare loosely
    ref = structural_similarity(a, b, channel_axis=2, gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
                                data_range=1.0)
    assert ours == pytest.approx(ref, abs=0.02)
    assert float(ssim(torch.from_numpy(a), torch.from_numpy(a))) == pytest.approx(1.0, abs=1e-6)


def test_ssim_map_is_the_11x11_gaussian_window_with_zero_padding():
    """The separable blur is exactly the 2D window: against scipy's 2D correlation with the outer-product window
    and zero padding, per pixel and in float64 (the test above only bounds the mean, as skimage crops)."""
    from scipy.ndimage import correlate

    from decoupled_gaussian.render.losses import ssim_map

    rng = np.random.default_rng(1)
    a = rng.uniform(size=(23, 31, 3))
    b = np.clip(a + rng.normal(scale=0.2, size=a.shape), 0, 1)
    t = np.arange(11) - 5.0
    g = np.exp(-t**2 / (2 * 1.5**2))
    window = np.outer(g, g) / g.sum() ** 2

    def blur(img):
        return np.stack([correlate(img[..., c], window, mode="constant", cval=0.0) for c in range(3)], -1)

    mx, my = blur(a), blur(b)
    sxx, syy, sxy = blur(a * a) - mx**2, blur(b * b) - my**2, blur(a * b) - mx * my
    c1, c2 = 0.01**2, 0.03**2
    ref = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx**2 + my**2 + c1) * (sxx + syy + c2))
    ours = ssim_map(torch.from_numpy(a), torch.from_numpy(b)).numpy()
    assert np.abs(ours - ref).max() < 1e-10


def test_psnr_of_known_mse():
    a = torch.zeros(8, 8, 3)
    assert psnr(a, a + 0.1) == pytest.approx(20.0, abs=1e-4)


def make_params(n=6):
    g = torch.Generator().manual_seed(0)
    params = {
        "means": torch.nn.Parameter(torch.randn(n, 3, generator=g)),
        "quats": torch.nn.Parameter(torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=-1)),
        "log_scales": torch.nn.Parameter(torch.randn(n, 3, generator=g) - 3),
        "opacity_logits": torch.nn.Parameter(torch.randn(n, generator=g)),
        "sh_dc": torch.nn.Parameter(torch.randn(n, 1, 3, generator=g)),
    }
    opt = torch.optim.Adam([{"params": [p], "name": k, "lr": 0.01} for k, p in params.items()])
    loss = sum((p**2).sum() for p in params.values())
    loss.backward()
    opt.step()
    return params, opt


def test_ops_keep_adam_state_aligned():
    params, opt = make_params()
    old_avg = opt.state[params["means"]]["exp_avg"].clone()
    mask = torch.tensor([True, False, True, False, False, False])
    ops.duplicate(params, opt, mask)
    assert params["means"].shape[0] == 8
    st = opt.state[params["means"]]
    assert st["exp_avg"].shape == (8, 3)
    torch.testing.assert_close(st["exp_avg"][:6], old_avg)
    assert torch.all(st["exp_avg"][6:] == 0)
    torch.testing.assert_close(params["means"][6:], params["means"][[0, 2]])
    ops.remove(params, opt, torch.tensor([True] + [False] * 7))
    assert all(p.shape[0] == 7 for p in params.values())
    assert opt.state[params["sh_dc"]]["exp_avg_sq"].shape == (7, 1, 3)
    # the optimizer still steps the new tensors
    (params["means"] ** 2).sum().backward()
    before = params["means"].detach().clone()
    opt.step()
    assert not torch.equal(before, params["means"])


def test_fused_adam_matches_torchs_foreach_adam_through_prune_and_clone():
    from decoupled_gaussian.runtime import adam

    runs = []
    for make in (lambda groups: torch.optim.Adam(groups, eps=1e-15, foreach=True),
                 lambda groups: adam(groups, eps=1e-15)):
        params, _ = make_params(8)
        opt = make([{"params": [p], "name": k, "lr": 0.01} for k, p in params.items()])
        target = torch.linspace(-1, 1, 5)
        for step in range(12):
            loss = sum(((p - target[i]) ** 4).sum() for i, p in enumerate(params.values()))
            opt.zero_grad()
            loss.backward()
            opt.step()
            if step == 4:
                ops.remove(params, opt, torch.tensor([False, True] + [False] * 6))
            if step == 8:
                ops.duplicate(params, opt, torch.tensor([True] + [False] * 6))
        runs.append({k: v.detach() for k, v in params.items()})
    assert runs[1]["means"].shape[0] == 8
    for k in runs[0]:
        torch.testing.assert_close(runs[1][k], runs[0][k], rtol=1e-5, atol=1e-6)
    assert adam([{"params": [torch.nn.Parameter(torch.zeros(2))]}]).defaults["fused"]
    head = torch.nn.Linear(3, 2)
    assert len(adam([{"params": head.parameters()}]).param_groups[0]["params"]) == 2  # a generator, as segment passes


def test_split_samples_from_the_parent_gaussian():
    params, opt = make_params(1)
    with torch.no_grad():
        params["means"].zero_()
        params["log_scales"].copy_(torch.log(torch.tensor([[1.0, 0.1, 0.01]])))
        params["quats"].copy_(torch.tensor([[1.0, 0, 0, 0]]))
    n = 4000
    ops.split(params, opt, torch.tensor([True]), n=n, generator=torch.Generator().manual_seed(1))
    m = params["means"].detach()
    assert m.shape == (n, 3)
    np.testing.assert_allclose(m.std(0).numpy(), [1.0, 0.1, 0.01], rtol=0.05)
    torch.testing.assert_close(torch.exp(params["log_scales"][0]), torch.tensor([1.0, 0.1, 0.01]) / (0.8 * n))


def test_reset_opacity_caps_and_clears_state():
    params, opt = make_params()
    ops.reset_opacity(params, opt, 0.01)
    assert torch.sigmoid(params["opacity_logits"]).max() <= 0.01 + 1e-6
    assert torch.all(opt.state[params["opacity_logits"]]["exp_avg"] == 0)


def test_strategy_clones_small_and_splits_large_with_big_gradient():
    params, opt = make_params(4)
    with torch.no_grad():
        params["log_scales"].copy_(torch.log(torch.tensor([[0.001] * 3, [0.5] * 3, [0.001] * 3, [0.5] * 3])))
        params["opacity_logits"].fill_(2.0)
    cfg = DensifyConfig(start_iter=1, interval=1, stop_iter=10, reset_every=0, max_world_scale=10)
    strat = DensifyStrategy(cfg, scene_extent=1.0)
    state = strat.init_state(4)
    grad = torch.tensor([[1e-2, 0], [1e-2, 0], [0, 0], [0, 0]])  # only 0 (small) and 1 (large) exceed the threshold
    strat.step_post_backward(params, opt, state, 1, grad, torch.ones(4), 64, 64)
    assert params["means"].shape[0] == 4 + 1 + 1  # one clone, one split into two replacing its parent
    scales = torch.exp(params["log_scales"]).max(-1).values
    assert int((scales > 0.4).sum()) == 1  # the untouched large one only


def test_world_scale_prune_waits_for_the_reset_and_spares_the_far_background():
    """3DGS removes big Gaussians only after the first opacity reset; a far one may be as big as its distance allows."""
    params, opt = make_params(3)
    with torch.no_grad():
        params["means"].copy_(torch.tensor([[0.5, 0, 0], [0.6, 0, 0], [30.0, 0, 0]]))  # near, near, far (30 m)
        params["log_scales"].copy_(torch.log(torch.tensor([[0.01] * 3, [0.5] * 3, [2.0] * 3])))
        params["opacity_logits"].fill_(2.0)
    cfg = DensifyConfig(start_iter=1, interval=1, stop_iter=10, reset_every=5, max_world_scale=0.1)
    strat = DensifyStrategy(cfg, scene_extent=1.0, centre=[0.0, 0.0, 0.0])
    state = strat.init_state(3)
    none = torch.zeros(3, 2)
    state = strat.step_post_backward(params, opt, state, 1, none, torch.ones(3), 64, 64)
    assert params["means"].shape[0] == 3  # before the reset: nothing pruned for size
    state = strat.step_post_backward(params, opt, state, 6, none, torch.ones(3), 64, 64)
    # after it: 0.5 > 0.1·max(1, 0.6) goes; 2.0 ≤ 0.1·30 stays (the extent alone would remove it)
    np.testing.assert_allclose(params["means"][:, 0].detach().numpy(), [0.5, 30.0])
    assert strat.world_scale_limit(torch.tensor([[30.0, 0, 0]])).item() > 2.0 > 0.1 * strat.extent


def test_schedule_is_3dgs_cut_to_the_run():
    full = DensifyConfig().for_iterations(30_000)
    assert (full.start_iter, full.stop_iter, full.interval, full.reset_every) == (500, 15_000, 100, 3000)  # 3DGS
    c = DensifyConfig().for_iterations(4480)
    assert (c.start_iter, c.stop_iter, c.interval, c.reset_every) == (448, 2240, 100, 3000)  # no reset before 2240
    short = DensifyConfig().for_iterations(800)
    assert (short.start_iter, short.stop_iter, short.interval) == (80, 400, 21)  # 15 rounds
    # by default a run that never resets never prunes for size; with a share it starts there in the window
    assert full.size_prune_from is None and c.size_prune_from is None
    share = DensifyConfig(size_prune_share=2500 / 14500)
    assert share.for_iterations(30_000).size_prune_from is None  # 3DGS resets at 3000: after that, as 3DGS
    assert share.for_iterations(4480).size_prune_from == 448 + round((2240 - 448) * 2500 / 14500)
    assert share.for_iterations(800).size_prune_from == 80 + round(320 * 2500 / 14500)


def test_a_run_without_reset_prunes_for_size_from_size_prune_from():
    """Without a reset (every short run), a Gaussian too big in the world goes at ``size_prune_from``, not before."""
    params, opt = make_params(2)
    with torch.no_grad():
        params["means"].copy_(torch.tensor([[0.5, 0, 0], [0.6, 0, 0]]))
        params["log_scales"].copy_(torch.log(torch.tensor([[0.01] * 3, [0.5] * 3])))
        params["opacity_logits"].fill_(2.0)
    cfg = DensifyConfig(start_iter=1, interval=1, stop_iter=10, reset_every=3000, size_prune_from=4)
    strat = DensifyStrategy(cfg, scene_extent=1.0, centre=[0.0, 0.0, 0.0])
    state = strat.init_state(2)
    none = torch.zeros(2, 2)
    for step in (1, 2, 3):
        state = strat.step_post_backward(params, opt, state, step, none, torch.ones(2), 64, 64)
    assert params["means"].shape[0] == 2
    strat.step_post_backward(params, opt, state, 4, none, torch.ones(2), 64, 64)
    np.testing.assert_allclose(params["means"][:, 0].detach().numpy(), [0.5])


def test_knn_scales_of_a_grid():
    g = np.stack(np.meshgrid(*[np.arange(5.0)] * 3), -1).reshape(-1, 3) * 0.1
    s = knn_scales(g)
    assert np.median(s) == pytest.approx(0.1)


def test_random_init_lies_where_cameras_look():
    cams = [Camera(str(i), 50, 50, 32, 32, 64, 64, look_at([3 * math.cos(a), 3 * math.sin(a), 1], [0, 0, 0], [0, 0, 1]))
            for i, a in enumerate(np.linspace(0, 2 * math.pi, 8, endpoint=False))]
    pts = random_points_in_frusta(cams, 1000, seed=0)
    lo, hi = pts.min(0), pts.max(0)
    assert np.all(lo < 0) and np.all(hi > 0)
    assert cloud_from_points(pts, np.full((1000, 3), 128)).sh_degree == 3


def test_normal_vote_points_towards_the_cameras():
    # a flat patch in the z=0 plane, seen from above: normals must be +z whatever the initial sign
    n = 50
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-0.5, 0.5, (n, 2)), np.zeros(n)].astype(np.float32)
    cloud = cloud_from_points(pts, np.full((n, 3), 100))
    q = torch.tensor([0.0, 1.0, 0.0, 0.0]).repeat(n, 1)  # 180° about x flips the axes' signs
    q[: n // 2] = torch.tensor([1.0, 0, 0, 0])
    cloud = GaussianCloud(cloud.means, q, torch.log(torch.tensor([0.05, 0.05, 0.001])).repeat(n, 1),
                          cloud.opacity_logits, cloud.sh)
    cams = [Camera(str(i), 50, 50, 32, 32, 64, 64, look_at([2 * math.cos(a), 2 * math.sin(a), 2], [0, 0, 0], [0, 0, 1]))
            for i, a in enumerate(np.linspace(0, 2 * math.pi, 6, endpoint=False))]
    normals = voted_normals(cloud, cams)
    torch.testing.assert_close(normals, torch.tensor([0.0, 0, 1]).repeat(n, 1), atol=1e-6, rtol=0)


def test_training_background_is_the_last_prepare_runs(tmp_path):
    """Later stages render over the colour the Gaussians were trained over (white sky of benchmark scenes)."""
    from decoupled_gaussian.workspace import Workspace

    ws = Workspace(tmp_path)
    assert ws.background().tolist() == [0.0, 0.0, 0.0]  # nothing recorded: black, as 3DGS
    ws.append_report("prepare", {"background": [1.0, 1.0, 1.0]}, {}, {})
    ws.append_report("segment", {"background": [0.5, 0.5, 0.5]}, {}, {})  # not a training stage
    assert ws.background().tolist() == [1.0, 1.0, 1.0]
    ws.append_report("import-ply", {"background": [0.0, 0.25, 0.0]}, {}, {})
    assert ws.background().tolist() == [0.0, 0.25, 0.0]


def test_exposures_keep_a_mean_of_identity_while_each_view_adapts(tmp_path):
    """A view photographed 30 % darker keeps that in its own exposure; the views' mean stays the identity."""
    from decoupled_gaussian.io.images import load_images
    from decoupled_gaussian.io.load import load_dataset
    from decoupled_gaussian.prepare.config import PrepareConfig
    from decoupled_gaussian.prepare.train import Trainer, initial_cloud
    from synthetic import plane_dataset

    ds = load_dataset(plane_dataset(tmp_path / "plane", n_views=6, res=32))
    images = load_images(ds.cameras)
    images[0] = images[0] * 0.7
    config = PrepareConfig(iterations=60, exposure=True, background=(0.0, 0.0, 0.0), lr_exposure=0.01)
    trainer = Trainer(initial_cloud(ds, config), ds.cameras, images, config, densify=False)
    for _ in range(60):
        trainer.train_step()
    e = trainer.exposure.detach()
    torch.testing.assert_close(e.mean(0), torch.eye(3, 4), atol=1e-5, rtol=0)
    gains = e[:, :, :3].diagonal(dim1=1, dim2=2).mean(1)
    assert gains[0] < gains[1:].min() - 0.05  # the dark view's exposure darkens


def test_colour_only_render_trains_as_the_planar_render_before_the_normal_loss(tmp_path):
    """Before the depth-normal loss starts, the trainer rasterizes 3 channels instead of 7: the image and every
    parameter's gradient of the photometric loss are those of the planar render's colour channels."""
    from decoupled_gaussian.io.images import load_images
    from decoupled_gaussian.io.load import load_dataset
    from decoupled_gaussian.prepare.config import PrepareConfig
    from decoupled_gaussian.prepare.train import Trainer, initial_cloud
    from decoupled_gaussian.render.losses import photometric_loss
    from synthetic import plane_dataset

    ds = load_dataset(plane_dataset(tmp_path / "plane", n_views=4, res=32))
    images = load_images(ds.cameras)
    config = PrepareConfig(iterations=10, background=(0.1, 0.2, 0.3))
    trainer = Trainer(initial_cloud(ds, config), ds.cameras, images, config, densify=False)
    grads = []
    for planar in (True, False):
        out = trainer.render(ds.cameras[1], None, planar=planar)
        image, meta = (out.image, out.meta) if planar else out
        photometric_loss(image, images[1], config.lambda_dssim).backward()
        grads.append({k: v.grad.clone() for k, v in trainer.params.items() if v.grad is not None}
                     | {"image": image.detach(), "means2d": meta["means2d"].grad.clone()})
        trainer.optimizer.zero_grad(set_to_none=True)
    assert grads[0].keys() == grads[1].keys() and {"means", "quats", "log_scales", "opacity_logits"} <= grads[0].keys()
    for k in grads[0]:
        scale = grads[0][k].abs().max()
        assert scale > 0, k
        torch.testing.assert_close(grads[1][k], grads[0][k], atol=1e-5 * float(scale), rtol=0, msg=k)
