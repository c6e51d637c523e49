"""FID (decoupled_gaussian.bench.fid): the Fréchet distance against scipy's ``sqrtm`` and closed forms, the
Inception network built from a weights file in pytorch-fid's layout (random here: the real file is the
user's), the loader's checks, and the benchmark's FID and Motion-FID wiring."""
import numpy as np
import pytest
import scipy.linalg
import torch

from decoupled_gaussian.bench import fid as F
from decoupled_gaussian.bench import metrics as M
from decoupled_gaussian.errors import UserError

TORCHVISION_INCEPTION_V3_PARAMETERS = 27_161_264
"""torchvision's ``inception_v3`` (1000 classes, auxiliary head), as its weights' metadata gives it."""
AUX_HEAD_PARAMETERS = (768 * 128 + 2 * 128) + (128 * 768 * 25 + 2 * 768) + (768 * 1000 + 1000)
"""Its auxiliary head: 1×1 conv 768→128 and 5×5 conv 128→768 (each with batch norm), fc 768→1000."""
FC_PARAMETERS = 2048 * 1000 + 1000


def random_state(seed: int = 0, classes: int = 1008) -> dict:
    """A random state dict in the layout of pytorch-fid's file: the network's names, a 1008-class ``fc``
    and batch norm's ``num_batches_tracked``. He-scaled kernels and spread batch-norm statistics keep the
    activations alive through the 94 convolutions (torch's default initialisation fades them to ~1e-8)."""
    gen = torch.Generator().manual_seed(seed)
    state = {}
    for key, value in F.FIDInception().state_dict().items():
        if key.endswith("conv.weight"):
            fan_in = value[0].numel()
            state[key] = torch.randn(value.shape, generator=gen) * (2 / fan_in) ** 0.5
        elif key.endswith(("bn.weight", "bn.running_var")):
            state[key] = 0.5 + torch.rand(value.shape, generator=gen)
        elif key.endswith(("bn.bias", "bn.running_mean")):
            state[key] = 0.1 * torch.randn(value.shape, generator=gen)
        else:
            state[key] = value
    state["fc.weight"], state["fc.bias"] = torch.randn(classes, 2048, generator=gen), torch.zeros(classes)
    return state


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    path = tmp_path_factory.mktemp("fid") / "pt_inception-random.pth"
    torch.save(random_state(), path)
    return path


@pytest.fixture(scope="module")
def net(weights):
    return F.load_fid_inception(weights)


def _images(seed, n, h=48, w=64):
    gen = torch.Generator().manual_seed(seed)
    return [torch.rand(h, w, 3, generator=gen) for _ in range(n)]


def _scipy_frechet(a, b):
    """The textbook formula with scipy's matrix square root of the covariance product, whose imaginary
    rounding is dropped as pytorch-fid does (below 1e-3 on the diagonal; with fewer samples than dimensions
    the product is singular and it is ~1e-5 here)."""
    s1, s2 = np.cov(a, rowvar=False), np.cov(b, rowvar=False)
    root = scipy.linalg.sqrtm(s1 @ s2)
    assert np.abs(np.diagonal(np.asarray(root)).imag).max() < 1e-3
    diff = a.mean(0) - b.mean(0)
    return diff @ diff + np.trace(s1) + np.trace(s2) - 2 * np.trace(np.asarray(root).real)


def _gaussians(seed, n, dims=64):
    """Two sets of correlated Gaussian samples with different means and covariances."""
    rng = np.random.default_rng(seed)
    mix1, mix2 = rng.normal(size=(dims, dims)), rng.normal(size=(dims, dims)) * 0.7
    return rng.normal(size=(n, dims)) @ mix1, rng.normal(size=(n, dims)) @ mix2 + rng.normal(size=dims)


@pytest.mark.parametrize("n", [300, 40], ids=["more samples than dims", "fewer samples than dims"])
def test_the_distance_matches_scipys_sqrtm_and_is_symmetric(n):
    a, b = _gaussians(n, n)
    d = F.frechet_distance(a, b)
    assert d == pytest.approx(_scipy_frechet(a, b), rel=1e-6)
    assert F.frechet_distance(b, a) == pytest.approx(d, rel=1e-12)
    assert d > 100  # far from the trivial zero


@pytest.mark.parametrize("n", [300, 40])
def test_the_distance_of_known_gaussians(n):
    a, _ = _gaussians(3, n)
    trace = np.trace(np.cov(a, rowvar=False))
    shift = np.linspace(-1, 2, a.shape[1])
    assert F.frechet_distance(a, a) == pytest.approx(0, abs=1e-9 * trace)
    assert F.frechet_distance(a, a + shift) == pytest.approx(shift @ shift, rel=1e-9, abs=1e-9 * trace)
    # S2 = c² S1: Tr (S1 S2)^½ = c Tr S1, so the distance is (1 - c)² Tr S1
    scaled = a.mean(0) + 3 * (a - a.mean(0))
    assert F.frechet_distance(a, scaled) == pytest.approx(4 * trace, rel=1e-9)


def test_a_distance_needs_two_samples_per_set():
    with pytest.raises(ValueError, match="at least two"):
        F.frechet_distance(np.zeros((1, 4)), np.zeros((5, 4)))
    assert F.fid(torch.nn.Identity(), _images(0, 1), _images(1, 3)) is None


def test_the_network_has_inception_v3s_pool3_layers():
    """Our layers hold exactly torchvision's Inception-v3 parameters less its auxiliary head and classifier
    (the TF graph differs in how it pools, not in its weights), and keep the TF graph's batch-norm epsilon."""
    net = F.FIDInception()
    count = sum(p.numel() for p in net.parameters())
    assert count == TORCHVISION_INCEPTION_V3_PARAMETERS - AUX_HEAD_PARAMETERS - FC_PARAMETERS
    assert {m.eps for m in net.modules() if isinstance(m, torch.nn.BatchNorm2d)} == {1e-3}


def test_the_pooling_branches_average_without_the_padding():
    ones = torch.ones(1, 1, 5, 5)
    assert torch.equal(F._avg_pool_same(ones), ones)  # torch's default would give 4/9 in the corners


def test_the_features_come_from_the_weights_file(net, weights):
    images = _images(0, 3)
    feats = F.features(net, images, batch=2)
    assert feats.shape == (3, F.FEATURES) and feats.dtype == np.float64
    assert np.isfinite(feats).all() and feats.std(0).mean() > 1e-3 * np.abs(feats).mean()
    same = F.FIDInception()
    same.load_state_dict({k: v for k, v in torch.load(weights).items() if not k.startswith("fc.")})
    with torch.no_grad():
        direct = same(torch.stack([i.permute(2, 0, 1) for i in images])).numpy()
    np.testing.assert_allclose(feats, direct, rtol=1e-5, atol=1e-6 * np.abs(direct).max())
    other = F.features(F.load_fid_inception(_saved(weights.parent, random_state(seed=1))), images)
    assert np.abs(other - feats).max() > 0.1 * np.abs(feats).max()  # other weights, other features


def test_fid_of_an_image_set_with_itself_is_zero_and_with_another_is_not(net):
    images = _images(0, 4)
    darker = [0.5 * img for img in images]
    other = F.fid(net, images, darker)
    assert other > 0 and abs(F.fid(net, images, images)) < 1e-6 * other


def _saved(folder, state, name="state.pth"):
    path = folder / name
    torch.save(state, path)
    return path


def test_a_wrong_or_missing_weights_file_names_the_flag(tmp_path):
    with pytest.raises(UserError, match="--fid-weights .*missing.pth: file not found"):
        F.load_fid_inception(tmp_path / "missing.pth")
    (tmp_path / "junk.pth").write_text("not weights")
    with pytest.raises(UserError, match="--fid-weights .*not a PyTorch state dict"):
        F.load_fid_inception(tmp_path / "junk.pth")
    with pytest.raises(UserError, match="--fid-weights .*holds a Tensor"):
        F.load_fid_inception(_saved(tmp_path, torch.zeros(3)))
    state = random_state()
    del state["Mixed_7c.branch_pool.bn.running_var"]
    with pytest.raises(UserError, match="--fid-weights .*lacks Mixed_7c.branch_pool.bn.running_var"):
        F.load_fid_inception(_saved(tmp_path, state))
    state = random_state()
    state["Conv2d_1a_3x3.conv.weight"] = torch.zeros(32, 3, 5, 5)
    with pytest.raises(UserError, match="--fid-weights .*wrongly shaped Conv2d_1a_3x3.conv.weight"):
        F.load_fid_inception(_saved(tmp_path, state))
    with pytest.raises(UserError, match="--fid-weights .*unknown features.0.weight"):  # another network's file
        F.load_fid_inception(_saved(tmp_path, {**random_state(), "features.0.weight": torch.zeros(1)}))


class MeanColour(torch.nn.Module):
    """A stand-in feature network: each image's mean colour and its square (fast, and exact to reason on)."""

    def forward(self, x):
        m = x.mean((2, 3))
        return torch.cat([m, m ** 2], 1)


def test_masked_fid_keeps_the_truth_outside_the_region():
    truths = _images(0, 3, 8, 8)
    renders = [t.clone() for t in truths]
    for r in renders:
        r[4:] = 1 - r[4:]  # wrong below row 4 only
    top, bottom = torch.zeros(8, 8, dtype=torch.bool), torch.zeros(8, 8, dtype=torch.bool)
    top[:4], bottom[4:] = True, True
    net = MeanColour()
    assert M.masked_fid(net, renders, truths, [top] * 3) == pytest.approx(0, abs=1e-12)
    whole = M.masked_fid(net, renders, truths)
    assert M.masked_fid(net, renders, truths, [bottom] * 3) == pytest.approx(whole, rel=1e-9)
    assert whole > 1e-3


def test_flow_images_colour_direction_by_hue_and_length_by_value():
    flow = np.zeros((1, 4, 2), np.float32)
    flow[0, 0], flow[0, 1], flow[0, 2] = (2, 0), (0, 2), (1, 0)  # right, down (image y), half as long
    img = M.flow_image(flow, scale=2.0).numpy()
    np.testing.assert_allclose(img[0], [[1, 0, 0], [0.5, 1, 0], [0.5, 0, 0], [0, 0, 0]], atol=1e-5)


def _video(shift_per_frame, frames=4, size=48):
    """A textured square moving right by ``shift_per_frame`` px a frame: ``[1, T, H, W, 3]`` uint8."""
    rng = np.random.default_rng(0)
    texture = (rng.uniform(0, 255, (16, 16, 3))).astype(np.uint8)
    out = np.zeros((1, frames, size, size, 3), np.uint8)
    for t in range(frames):
        x = 8 + round(t * shift_per_frame)
        out[0, t, 16:32, x:x + 16] = texture
    return out


def test_motion_fid_is_zero_for_the_same_motion_and_grows_with_a_wrong_one():
    net = MeanColour()
    truth = _video(2)
    assert M.motion_fid(net, truth, truth) == pytest.approx(0, abs=1e-12)
    assert 0 < M.motion_fid(net, _video(1), truth) < M.motion_fid(net, _video(0), truth)


def test_the_interaction_stage_reports_fid_and_motion_fid(tmp_path):
    from decoupled_gaussian.bench.runner import interaction_metrics

    for name, video in (("drop", _video(1)), ("gt", _video(2))):
        (tmp_path / name).mkdir()
        np.save(tmp_path / name / "frames.npy", video)
        pts = np.random.default_rng(0).normal(size=(20, 3))
        np.save(tmp_path / name / "start.npy", pts)
        np.save(tmp_path / name / "end.npy", pts)
    without = interaction_metrics(tmp_path / "drop", tmp_path / "gt")
    assert "sim_fid" not in without and "sim_motion_fid" not in without
    net = MeanColour()
    out = interaction_metrics(tmp_path / "drop", tmp_path / "gt", fid=net)
    frames = [torch.from_numpy(f.astype(np.float32) / 255) for f in _video(1)[0]]
    gt = [torch.from_numpy(f.astype(np.float32) / 255) for f in _video(2)[0]]
    assert out["sim_fid"] == pytest.approx(F.fid(net, frames, gt), rel=1e-9) and out["sim_fid"] > 0
    assert out["sim_motion_fid"] == pytest.approx(M.motion_fid(net, _video(1), _video(2)), rel=1e-9)


def test_the_table_reads_n_a_without_the_weights_and_says_why():
    from decoupled_gaussian.bench.report import markdown

    row = {"object_psnr": 20.0, "object_fid": None, "sim_fid": None, "sim_motion_fid": None}
    results = {"suite": "s", "cases": {}, "mean": {"ours": row}, "reference": {}, "errors": {}, "wall_s": 1.0,
               "lpips": None, "fid": None}
    table = markdown(results)
    assert "FID, Motion-FID: n/a, no Inception weights given (--fid-weights" in table
    assert "| Motion-FID ↓ |" in table and "| **Ours** | 20.00 | n/a | n/a | n/a |" in table
    row = {**row, "object_fid": 12.345, "sim_motion_fid": 3.21}
    table = markdown({**results, "mean": {"ours": row}, "fid": {"weights": "pt.pth", "sha256": "ab" * 32}})
    assert "weights pt.pth (SHA-256 abababababab…)" in table
    assert "| **Ours** | 20.00 | n/a | n/a | 12.35 |" in table and "| n/a | n/a | 3.21 |" in table


def test_the_suite_refuses_a_bad_weights_file_before_any_work(tmp_path):
    from decoupled_gaussian.bench.runner import run_suite

    with pytest.raises(UserError, match="--fid-weights .*file not found"):
        run_suite("benchmarks/suites/smoke.json", tmp_path / "out", lpips_weights=None,
                  fid_weights=tmp_path / "missing.pth")
    assert not (tmp_path / "out").exists()


def test_the_cli_passes_the_weights_to_the_suite(monkeypatch, tmp_path):
    from decoupled_gaussian.bench import runner
    from decoupled_gaussian.cli import main

    seen = {}

    def fake_run_suite(suite, out, workers, ray, lpips, only, fid_weights, device="cpu", rerun=()):
        seen.update(lpips=lpips, fid=fid_weights, device=device, rerun=rerun)
        return {"suite": "s", "cases": {}, "mean": {}, "reference": {}, "errors": {}, "lpips": None, "fid": None}

    monkeypatch.setattr(runner, "run_suite", fake_run_suite)
    assert main(["bench", "run", "suite.json", str(tmp_path), "--no-lpips", "--fid-weights", "w.pth"]) == 0
    assert seen["lpips"] is None and str(seen["fid"]) == "w.pth" and seen["device"] == "cpu" and seen["rerun"] == ()
