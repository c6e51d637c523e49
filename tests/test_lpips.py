"""Our LPIPS (decoupled_gaussian.bench.lpips) against the authors' ``lpips`` package with the same weights,
its ordering of blur and noise, and the loader's checks. The weights are the set-up's (``make setup``)."""
import pickle
import sys
import types

import numpy as np
import pytest
import torch

from conftest import SHARED
from decoupled_gaussian.bench import lpips as L
from decoupled_gaussian.bench.metrics import mean_lpips
from decoupled_gaussian.errors import UserError

TOLERANCE = 1e-5


def _torchvision_alexnet(pretrained=False):
    """torchvision's AlexNet feature layers, randomly initialised: what ``lpips`` slices its five stages from.

    The reference is built from this stand-in because the PyPI torchvision wheel needs a CUDA torch; the
    backbone weights are ours, loaded afterwards, so nothing is ever downloaded."""
    assert not pretrained
    nn = torch.nn
    return types.SimpleNamespace(features=nn.Sequential(
        nn.Conv2d(3, 64, kernel_size=11, stride=4, padding=2), nn.ReLU(inplace=True), nn.MaxPool2d(3, 2),
        nn.Conv2d(64, 192, kernel_size=5, padding=2), nn.ReLU(inplace=True), nn.MaxPool2d(3, 2),
        nn.Conv2d(192, 384, kernel_size=3, padding=1), nn.ReLU(inplace=True),
        nn.Conv2d(384, 256, kernel_size=3, padding=1), nn.ReLU(inplace=True),
        nn.Conv2d(256, 256, kernel_size=3, padding=1), nn.ReLU(inplace=True), nn.MaxPool2d(3, 2)))


@pytest.fixture(scope="module")
def ours():
    return L.load_lpips()


@pytest.fixture(scope="module")
def reference_package():
    """The authors' ``lpips`` module, imported with a ``torchvision.models`` that has only AlexNet."""
    models = types.ModuleType("torchvision.models")
    models.alexnet = _torchvision_alexnet
    stand_in = types.ModuleType("torchvision")
    stand_in.models = models
    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(sys.modules, "torchvision", stand_in)
        mp.setitem(sys.modules, "torchvision.models", models)
        for name in [n for n in sys.modules if n == "lpips" or n.startswith("lpips.")]:
            mp.delitem(sys.modules, name)
        import lpips
    return lpips


@pytest.fixture(scope="module")
def reference(reference_package, ours):
    """The authors' LPIPS (v0.1, AlexNet), backbone and heads random at first, then given our weights."""
    ref = reference_package.LPIPS(pretrained=False, net="alex", version="0.1", pnet_rand=True, verbose=False)
    # (lpips's slice, place in torchvision's AlexNet.features) of each convolution; the slices are the
    # places [0, 2), [2, 5), [5, 8), [8, 10) and [10, 12)
    places = [(1, 0), (2, 3), (3, 6), (4, 8), (5, 10)]
    weights = {}
    for i, (s, place) in enumerate(places):
        weights[f"net.slice{s}.{place}.weight"] = getattr(ours, f"weight{i}")
        weights[f"net.slice{s}.{place}.bias"] = getattr(ours, f"bias{i}")
        for name in (f"lin{i}", f"lins.{i}"):  # one head, listed under both names
            weights[f"{name}.model.1.weight"] = getattr(ours, f"head{i}")
    state = ref.state_dict()
    assert set(state) - set(weights) == {"scaling_layer.shift", "scaling_layer.scale"}
    ref.load_state_dict({**state, **weights}, strict=True)
    return ref.eval()


def _image(rng, h, w):
    return torch.from_numpy(rng.uniform(-1, 1, (1, 3, h, w)).astype(np.float32))


def _texture(h=96, w=128):
    """A synthetic photo stand-in in [-1, 1]: soft colour gradients, sinusoidal texture and sharp edges."""
    y, x = np.mgrid[0:h, 0:w] / max(h, w)
    r = 0.5 + 0.4 * np.sin(9 * x + 3 * y)
    g = 0.3 + 0.6 * y * (np.sin(23 * x * y) > 0)
    b = np.where((x - 0.5) ** 2 + (y - 0.4) ** 2 < 0.06, 0.9, 0.2 + 0.2 * np.cos(17 * y))
    return torch.from_numpy(np.stack([r, g, b])[None].astype(np.float32) * 2 - 1)


def _photo(name, folder, index):
    path = SHARED / "data" / name / folder
    files = sorted(path.glob("*.[jJ][pP][gG]")) if path.is_dir() else []
    if len(files) <= index:
        pytest.skip(f"../shared/data/{name}/{folder} is not available")
    import imageio.v3 as iio

    img = iio.imread(files[index])[..., :3].astype(np.float32) / 255
    return torch.from_numpy(img).permute(2, 0, 1)[None] * 2 - 1


def _blur(x, sigma):
    import cv2

    img = x[0].permute(1, 2, 0).numpy()
    return torch.from_numpy(cv2.GaussianBlur(img, (0, 0), sigma)).permute(2, 0, 1)[None]


def _pair(kind):
    rng = np.random.default_rng(7)
    if kind == "random 64x64":
        return _image(rng, 64, 64), _image(rng, 64, 64)
    if kind == "random 2x(81x120)":
        return torch.cat([_image(rng, 81, 120) for _ in range(2)]), torch.cat([_image(rng, 81, 120) for _ in range(2)])
    if kind == "synthetic texture vs its blur":
        x = _texture()
        return x, _blur(x, 1.5)
    if kind == "fox views 1 and 2":
        return _photo("fox", "images_4", 0), _photo("fox", "images_4", 1)
    if kind == "bonsai views 1 and 2":
        return _photo("bonsai", "images_2", 0), _photo("bonsai", "images_2", 1)
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", ["random 64x64", "random 2x(81x120)", "synthetic texture vs its blur",
                                  "fox views 1 and 2", "bonsai views 1 and 2"])
def test_ours_gives_the_reference_packages_distances(ours, reference, kind):
    x, y = _pair(kind)
    with torch.no_grad():
        d, d_ref = ours(x, y), reference(x, y)
    assert d.shape == d_ref.shape == (len(x), 1, 1, 1)
    assert (d > 0.01).all(), d.flatten()  # different images: not a trivial match of two zeros
    assert float((d - d_ref).abs().max()) < TOLERANCE, (d.flatten(), d_ref.flatten())


def test_the_heads_are_the_authors_v0_1_alexnet_heads(ours, reference_package):
    """The heads the source package ships are, bit for bit, the ones the authors' package ships."""
    from pathlib import Path

    shipped = torch.load(Path(reference_package.__file__).parent / "weights" / "v0.1" / "alex.pth",
                         map_location="cpu")
    for i in range(len(L.STAGES)):
        assert torch.equal(shipped[f"lin{i}.model.1.weight"], getattr(ours, f"head{i}"))


@pytest.mark.parametrize("source", ["synthetic", "fox"])
def test_more_blur_or_more_noise_is_farther_and_an_image_is_at_zero_from_itself(ours, source):
    x = _texture() if source == "synthetic" else _photo("fox", "images_4", 0)
    gen = torch.Generator().manual_seed(0)
    noise = torch.randn(x.shape, generator=gen)
    with torch.no_grad():
        blurred = [float(ours(x, _blur(x, s))) for s in (0.5, 1.0, 2.0, 4.0)]
        noisy = [float(ours(x, (x + 2 * s * noise).clamp(-1, 1))) for s in (0.02, 0.05, 0.1, 0.2)]
        assert float(ours(x, x)) == pytest.approx(0.0, abs=1e-6)
        assert float(ours(x, _blur(x, 2.0))) == pytest.approx(float(ours(_blur(x, 2.0), x)), abs=1e-6)
    assert blurred == sorted(blurred) and len(set(blurred)) == 4, blurred
    assert noisy == sorted(noisy) and len(set(noisy)) == 4, noisy
    assert 0 < blurred[0] and noisy[-1] < 1.5, (blurred, noisy)


def test_mean_lpips_takes_images_in_0_1_and_keeps_the_truth_outside_the_region(tmp_path):
    class MeanSquare(torch.nn.Module):  # a stand-in network with LPIPS's call signature
        def forward(self, x, y):
            return ((x - y) ** 2).mean()

    path = tmp_path / "lpips.pt"
    torch.jit.script(MeanSquare()).save(str(path))
    net = L.load_lpips(path)
    a, b = torch.zeros(4, 4, 3), torch.full((4, 4, 3), 0.5)
    assert mean_lpips(net, [a], [b]) == pytest.approx(1.0)  # images go to [-1, 1]: a gap of 1
    mask = torch.zeros(4, 4, dtype=torch.bool)
    mask[:2] = True  # outside the region the render is replaced by the truth
    assert mean_lpips(net, [a], [b], [mask]) == pytest.approx(0.5)


def test_the_loader_names_the_fix_for_each_bad_file(tmp_path, monkeypatch):
    with pytest.raises(UserError, match="lpips-weights"):
        L.load_lpips(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_text("not a network")
    with pytest.raises(UserError, match="not a pickle"):
        L.load_lpips(tmp_path / "junk.pt")
    (tmp_path / "code.ckpt").write_bytes(pickle.dumps(print))  # a pickle that would call a function
    with pytest.raises(UserError, match="builtins.print"):
        L.load_lpips(tmp_path / "code.ckpt")
    (tmp_path / "vgg.ckpt").write_bytes(pickle.dumps({"VGG16_0": {}}))
    with pytest.raises(UserError, match="AlexNet"):
        L.load_lpips(tmp_path / "vgg.ckpt")

    default = tmp_path / "weights" / "lpips_alexnet.ckpt"
    monkeypatch.setattr(L, "DEFAULT_WEIGHTS", default)
    with pytest.raises(UserError, match=r"make setup.*--no-lpips"):
        L.load_lpips(default)
    default.parent.mkdir()
    default.write_bytes(pickle.dumps({"AlexNet_0": {}}))
    with pytest.raises(UserError, match="not the pinned file"):
        L.load_lpips(default)


def test_too_small_an_image_is_a_user_error(ours):
    with pytest.raises(UserError, match="at least 31"):
        ours(torch.zeros(1, 3, 30, 64), torch.zeros(1, 3, 30, 64))
    assert float(ours(torch.zeros(1, 3, 31, 31), torch.ones(1, 3, 31, 31))) > 0


def test_the_table_names_the_lpips_network_or_says_it_was_turned_off():
    from decoupled_gaussian.bench.report import markdown

    results = {"suite": "s", "cases": {}, "mean": {}, "reference": {}, "errors": {}, "wall_s": 1.0}
    assert "LPIPS: n/a, turned off" in markdown({**results, "lpips": None})
    measured = markdown({**results, "lpips": {"weights": "w.ckpt", "sha256": L.WEIGHTS_SHA256}})
    assert f"w.ckpt (SHA-256 {L.WEIGHTS_SHA256[:12]}" in measured


def test_the_cli_takes_either_another_network_or_no_lpips(capsys):
    from decoupled_gaussian.cli import main

    with pytest.raises(SystemExit):
        main(["bench", "run", "suite.json", "out", "--no-lpips", "--lpips-weights", "net.pt"])
    assert "not allowed with" in capsys.readouterr().err
