"""FID (Heusel et al., NeurIPS 2017): the Fréchet distance of two image sets' Inception pool3 features.

The paper's Table 3 reports FID beside PSNR and LPIPS, and Motion-FID (FID over colourised optical flow)
for the interaction. FID is only comparable with other papers' when the features are the standard ones:
those of the TensorFlow ``inception-2015-12-05`` graph, which pytorch-fid and torch-fidelity port to torch.
That graph is not torchvision's Inception-v3: its pooling branches average without counting the padding,
and the last block pools its branch by max, not by mean. :class:`FIDInception` is that network, written
here; images are resized to 299×299 (bilinear) and mapped to [-1, 1] as pytorch-fid does.

No package here ships those weights and a run never downloads anything, so the user supplies the file
(``--fid-weights PATH``): pytorch-fid's ``pt_inception-2015-12-05-6726825d.pth``, a state dict in
torchvision's Inception-v3 names (``Conv2d_1a_3x3.conv.weight``, ``Mixed_5b.branch1x1.bn.running_mean``,
…). Without it the FID columns read n/a.
"""
from __future__ import annotations

import pickle
import zipfile
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..errors import UserError

FEATURES = 2048
"""The pool3 feature size."""
INPUT_SIDE = 299
BN_EPS = 1e-3
"""The TF graph's batch-norm epsilon (torch's default is 1e-5)."""
IGNORED_KEYS = ("fc.", "AuxLogits.")
"""Parts of a full Inception-v3 state dict that pool3 does not use: the classifier and the auxiliary head."""


class BasicConv(torch.nn.Module):
    """Convolution without bias, batch norm (eval statistics), ReLU."""

    def __init__(self, channels_in: int, channels_out: int, kernel, stride=1, padding=0):
        super().__init__()
        self.conv = torch.nn.Conv2d(channels_in, channels_out, kernel, stride, padding, bias=False)
        self.bn = torch.nn.BatchNorm2d(channels_out, eps=BN_EPS)

    def forward(self, x):
        return F.relu(self.bn(self.conv(x)))


def _avg_pool_same(x):
    """The TF graph's 3×3 stride-1 average pool: the padding does not count in the mean."""
    return F.avg_pool2d(x, 3, stride=1, padding=1, count_include_pad=False)


class BlockA(torch.nn.Module):
    """35×35 block: 1×1, 5×5, double 3×3 and pooled branches."""

    def __init__(self, channels: int, pool_features: int):
        super().__init__()
        self.branch1x1 = BasicConv(channels, 64, 1)
        self.branch5x5_1 = BasicConv(channels, 48, 1)
        self.branch5x5_2 = BasicConv(48, 64, 5, padding=2)
        self.branch3x3dbl_1 = BasicConv(channels, 64, 1)
        self.branch3x3dbl_2 = BasicConv(64, 96, 3, padding=1)
        self.branch3x3dbl_3 = BasicConv(96, 96, 3, padding=1)
        self.branch_pool = BasicConv(channels, pool_features, 1)

    def forward(self, x):
        return torch.cat([self.branch1x1(x), self.branch5x5_2(self.branch5x5_1(x)),
                          self.branch3x3dbl_3(self.branch3x3dbl_2(self.branch3x3dbl_1(x))),
                          self.branch_pool(_avg_pool_same(x))], 1)


class BlockB(torch.nn.Module):
    """35×35 → 17×17 reduction."""

    def __init__(self, channels: int):
        super().__init__()
        self.branch3x3 = BasicConv(channels, 384, 3, stride=2)
        self.branch3x3dbl_1 = BasicConv(channels, 64, 1)
        self.branch3x3dbl_2 = BasicConv(64, 96, 3, padding=1)
        self.branch3x3dbl_3 = BasicConv(96, 96, 3, stride=2)

    def forward(self, x):
        return torch.cat([self.branch3x3(x), self.branch3x3dbl_3(self.branch3x3dbl_2(self.branch3x3dbl_1(x))),
                          F.max_pool2d(x, 3, stride=2)], 1)


class BlockC(torch.nn.Module):
    """17×17 block: factorised 7×7 branches of ``mid`` channels."""

    def __init__(self, channels: int, mid: int):
        super().__init__()
        self.branch1x1 = BasicConv(channels, 192, 1)
        self.branch7x7_1 = BasicConv(channels, mid, 1)
        self.branch7x7_2 = BasicConv(mid, mid, (1, 7), padding=(0, 3))
        self.branch7x7_3 = BasicConv(mid, 192, (7, 1), padding=(3, 0))
        self.branch7x7dbl_1 = BasicConv(channels, mid, 1)
        self.branch7x7dbl_2 = BasicConv(mid, mid, (7, 1), padding=(3, 0))
        self.branch7x7dbl_3 = BasicConv(mid, mid, (1, 7), padding=(0, 3))
        self.branch7x7dbl_4 = BasicConv(mid, mid, (7, 1), padding=(3, 0))
        self.branch7x7dbl_5 = BasicConv(mid, 192, (1, 7), padding=(0, 3))
        self.branch_pool = BasicConv(channels, 192, 1)

    def forward(self, x):
        dbl = x
        for i in range(1, 6):
            dbl = getattr(self, f"branch7x7dbl_{i}")(dbl)
        return torch.cat([self.branch1x1(x), self.branch7x7_3(self.branch7x7_2(self.branch7x7_1(x))), dbl,
                          self.branch_pool(_avg_pool_same(x))], 1)


class BlockD(torch.nn.Module):
    """17×17 → 8×8 reduction."""

    def __init__(self, channels: int):
        super().__init__()
        self.branch3x3_1 = BasicConv(channels, 192, 1)
        self.branch3x3_2 = BasicConv(192, 320, 3, stride=2)
        self.branch7x7x3_1 = BasicConv(channels, 192, 1)
        self.branch7x7x3_2 = BasicConv(192, 192, (1, 7), padding=(0, 3))
        self.branch7x7x3_3 = BasicConv(192, 192, (7, 1), padding=(3, 0))
        self.branch7x7x3_4 = BasicConv(192, 192, 3, stride=2)

    def forward(self, x):
        seven = x
        for i in range(1, 5):
            seven = getattr(self, f"branch7x7x3_{i}")(seven)
        return torch.cat([self.branch3x3_2(self.branch3x3_1(x)), seven, F.max_pool2d(x, 3, stride=2)], 1)


class BlockE(torch.nn.Module):
    """8×8 block with split 1×3 / 3×1 outputs; the graph's last one pools its branch by max (``max_pool``)."""

    def __init__(self, channels: int, max_pool: bool):
        super().__init__()
        self.max_pool = max_pool
        self.branch1x1 = BasicConv(channels, 320, 1)
        self.branch3x3_1 = BasicConv(channels, 384, 1)
        self.branch3x3_2a = BasicConv(384, 384, (1, 3), padding=(0, 1))
        self.branch3x3_2b = BasicConv(384, 384, (3, 1), padding=(1, 0))
        self.branch3x3dbl_1 = BasicConv(channels, 448, 1)
        self.branch3x3dbl_2 = BasicConv(448, 384, 3, padding=1)
        self.branch3x3dbl_3a = BasicConv(384, 384, (1, 3), padding=(0, 1))
        self.branch3x3dbl_3b = BasicConv(384, 384, (3, 1), padding=(1, 0))
        self.branch_pool = BasicConv(channels, 192, 1)

    def forward(self, x):
        three = self.branch3x3_1(x)
        dbl = self.branch3x3dbl_2(self.branch3x3dbl_1(x))
        pooled = F.max_pool2d(x, 3, stride=1, padding=1) if self.max_pool else _avg_pool_same(x)
        return torch.cat([self.branch1x1(x), self.branch3x3_2a(three), self.branch3x3_2b(three),
                          self.branch3x3dbl_3a(dbl), self.branch3x3dbl_3b(dbl), self.branch_pool(pooled)], 1)


class FIDInception(torch.nn.Module):
    """``net(x)``: the pool3 features ``[N, 2048]`` of images ``[N, 3, H, W]`` in [0, 1]."""

    def __init__(self):
        super().__init__()
        self.Conv2d_1a_3x3 = BasicConv(3, 32, 3, stride=2)
        self.Conv2d_2a_3x3 = BasicConv(32, 32, 3)
        self.Conv2d_2b_3x3 = BasicConv(32, 64, 3, padding=1)
        self.Conv2d_3b_1x1 = BasicConv(64, 80, 1)
        self.Conv2d_4a_3x3 = BasicConv(80, 192, 3)
        self.Mixed_5b, self.Mixed_5c, self.Mixed_5d = BlockA(192, 32), BlockA(256, 64), BlockA(288, 64)
        self.Mixed_6a = BlockB(288)
        self.Mixed_6b, self.Mixed_6c, self.Mixed_6d, self.Mixed_6e = (BlockC(768, mid) for mid in (128, 160, 160, 192))
        self.Mixed_7a = BlockD(768)
        self.Mixed_7b, self.Mixed_7c = BlockE(1280, max_pool=False), BlockE(2048, max_pool=True)
        self.eval()

    def forward(self, x):
        x = F.interpolate(x, size=(INPUT_SIDE, INPUT_SIDE), mode="bilinear", align_corners=False) * 2 - 1
        x = self.Conv2d_2b_3x3(self.Conv2d_2a_3x3(self.Conv2d_1a_3x3(x)))
        x = self.Conv2d_4a_3x3(self.Conv2d_3b_1x1(F.max_pool2d(x, 3, stride=2)))
        x = F.max_pool2d(x, 3, stride=2)
        for name in ("5b", "5c", "5d", "6a", "6b", "6c", "6d", "6e", "7a", "7b", "7c"):
            x = getattr(self, f"Mixed_{name}")(x)
        return x.mean((2, 3))


def load_fid_inception(path: str | Path) -> FIDInception:
    """The FID network with the weights in ``path`` (pytorch-fid's state dict layout, module doc).

    Every pool3 tensor must be there in its shape; the classifier, the auxiliary head and batch norm's
    ``num_batches_tracked`` may be there or not; anything else means it is not this network's file."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"--fid-weights {path}: file not found")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, pickle.UnpicklingError, EOFError, ValueError, zipfile.BadZipFile) as e:
        raise UserError(f"--fid-weights {path}: not a PyTorch state dict ({str(e).splitlines()[0]})") from None
    if not isinstance(state, dict):
        raise UserError(f"--fid-weights {path}: holds a {type(state).__name__}, not a state dict")
    net = FIDInception()
    expected = {k: v.shape for k, v in net.state_dict().items() if not k.endswith("num_batches_tracked")}
    given = {k: v for k, v in state.items() if not k.startswith(IGNORED_KEYS) and not k.endswith("num_batches_tracked")}
    missing = sorted(set(expected) - set(given))
    unknown = sorted(set(given) - set(expected))
    wrong = sorted(k for k in set(expected) & set(given)
                   if not isinstance(given[k], torch.Tensor) or given[k].shape != expected[k])
    for problem, keys in (("lacks", missing), ("has the unknown", unknown), ("has a wrongly shaped", wrong)):
        if keys:
            raise UserError(f"--fid-weights {path}: not pytorch-fid's pt_inception-2015-12-05 state dict: it "
                            f"{problem} {keys[0]} (and {len(keys) - 1} more)")
    net.load_state_dict({k: v.float() for k, v in given.items()}, strict=False)
    return net


def features(net: torch.nn.Module, images, batch: int = 16) -> np.ndarray:
    """Pool3 features ``[N, 2048]`` (float64) of ``[H, W, 3]`` images in [0, 1], ``batch`` at a time."""
    out = []
    with torch.no_grad():
        for i in range(0, len(images), batch):
            x = torch.stack([img.permute(2, 0, 1) for img in images[i:i + batch]]).float()
            out.append(net(x).double().numpy())
    return np.concatenate(out) if out else np.zeros((0, FEATURES))


def _covariance_factor(feats: np.ndarray) -> np.ndarray:
    """A matrix ``F`` with ``F Fᵀ`` the (unbiased) covariance of features ``[N, D]``: the centred features
    themselves, ``[D, N]``, when there are at most D of them, else the covariance's symmetric root ``[D, D]``."""
    centred = feats - feats.mean(0)
    if len(feats) <= feats.shape[1]:
        return centred.T / np.sqrt(len(feats) - 1)
    w, v = np.linalg.eigh(centred.T @ centred / (len(feats) - 1))
    return v * np.sqrt(np.clip(w, 0, None))


def frechet_distance(feats1: np.ndarray, feats2: np.ndarray) -> float:
    """``||mu1 - mu2||² + Tr(S1 + S2 - 2 (S1 S2)^½)``: the Fréchet distance of the Gaussians fitted to two
    feature sets ``[N, D]`` (means and unbiased covariances), N >= 2 each.

    With ``S1 = F1 F1ᵀ`` and ``S2 = F2 F2ᵀ``, the eigenvalues of ``S1 S2`` are the squared singular values
    of ``F1ᵀ F2``, so ``Tr (S1 S2)^½`` is that matrix's nuclear norm: exact, real and cheap, where
    ``scipy.linalg.sqrtm`` of the D×D product is slow (over two minutes at D = 2048 on our CPU) and, for
    fewer images than dimensions, the square root of a singular matrix, which pytorch-fid nudges with an
    epsilon and strips of an imaginary part (docs/decisions.md, 2026-12-16 "FID")."""
    if min(len(feats1), len(feats2)) < 2:
        raise ValueError("the Fréchet distance needs at least two feature vectors per set")
    f1, f2 = _covariance_factor(feats1), _covariance_factor(feats2)
    diff = feats1.mean(0) - feats2.mean(0)
    cross = np.linalg.svd(f1.T @ f2, compute_uv=False).sum()
    return float(diff @ diff + (f1 ** 2).sum() + (f2 ** 2).sum() - 2 * cross)


def fid(net: torch.nn.Module, images, references) -> float | None:
    """FID of two image sets (``[H, W, 3]`` in [0, 1]); None when either has fewer than two images, whose
    covariance is not defined."""
    if min(len(images), len(references)) < 2:
        return None
    return frechet_distance(features(net, images), features(net, references))
