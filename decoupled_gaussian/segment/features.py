"""Per-Gaussian affinity features (paper §4.1.2, after Gaussian Grouping and SAGA).

Each Gaussian g carries ξ_g ∈ R^32. The rasterizer α-blends them into ξ(p)
(paper eq. 1); one linear layer ζ maps ξ(p) to C class logits, trained by
softmax cross-entropy against multi-view 2D label maps with the geometry
frozen. Afterwards every feature is replaced by the mean over its K nearest
neighbours in 3D (local feature smoothing), which removes the isolated
mislabelled Gaussians that view-wise supervision leaves behind.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .. import log
from ..cameras import Camera
from ..errors import UserError
from ..gaussians import GaussianCloud
from ..render.helpers import camera_tensors
from ..render.rasterize import rasterize
from ..runtime import adam
from .config import SegmentConfig

IGNORE = -1  # label of pixels that supervise nothing


@dataclass
class AffinityModel:
    """Trained features and class head; ``classify`` and ``logits`` work on any ``[..., D]`` features."""

    features: torch.Tensor  # [N, D]
    weight: torch.Tensor  # [C, D] of ζ
    bias: torch.Tensor  # [C]
    final_loss: float = float("nan")

    @property
    def num_classes(self) -> int:
        return self.weight.shape[0]

    def logits(self, feats: torch.Tensor) -> torch.Tensor:
        return feats @ self.weight.T.to(feats) + self.bias.to(feats)

    def classify(self, feats: torch.Tensor) -> torch.Tensor:
        return self.logits(feats).argmax(-1)

    def head_json(self) -> dict:
        return {"weight": self.weight.tolist(), "bias": self.bias.tolist()}

    @classmethod
    def from_head_json(cls, features: torch.Tensor, data: dict) -> "AffinityModel":
        return cls(features, torch.tensor(data["weight"], dtype=torch.float32, device=features.device),
                   torch.tensor(data["bias"], dtype=torch.float32, device=features.device))


def render_features(cloud: GaussianCloud, features: torch.Tensor, camera: Camera) -> tuple[torch.Tensor, torch.Tensor]:
    """α-blended features ``[H, W, D]`` and alpha ``[H, W, 1]`` of ``camera``; differentiable in ``features`` only."""
    viewmat, K, w, h = camera_tensors(camera)  # on the host: the rasterizer reads the camera there
    image, alpha, _ = rasterize(cloud.means.detach(), cloud.quats.detach(), cloud.scales.detach(),
                                cloud.opacities.detach(), features, viewmat, K, w, h)
    return image, alpha


def _check_labels(cameras: list[Camera], labels: list[np.ndarray]) -> int:
    if len(cameras) != len(labels):
        raise ValueError(f"{len(cameras)} cameras but {len(labels)} label maps")
    top = 0
    for cam, lab in zip(cameras, labels):
        if lab.shape != (cam.height, cam.width):
            raise UserError(f"label map of view '{cam.name}' is {lab.shape[1]}x{lab.shape[0]}, "
                            f"the camera is {cam.width}x{cam.height}")
        top = max(top, int(lab.max(initial=0)))
    if top < 1:
        raise UserError("the label maps of the training views hold a single class: nothing to separate")
    return top + 1


def train_affinity(cloud: GaussianCloud, cameras: list[Camera], labels: list[np.ndarray],
                   config: SegmentConfig) -> AffinityModel:
    """Fit ξ_g and ζ to the label maps (``[H, W]`` ints, ``IGNORE`` = unsupervised) with the geometry frozen."""
    num_classes = _check_labels(cameras, labels)
    supervised = [i for i, lab in enumerate(labels) if (lab != IGNORE).any()]
    cameras, labels = [cameras[i] for i in supervised], [labels[i] for i in supervised]
    device = cloud.device
    gen = torch.Generator().manual_seed(config.seed)
    feats = (0.1 * torch.randn(len(cloud), config.feature_dim, generator=gen)).to(device).requires_grad_(True)
    head = torch.nn.Linear(config.feature_dim, num_classes).to(device)
    with torch.no_grad():
        head.weight.copy_(torch.randn(head.weight.shape, generator=gen) / config.feature_dim ** 0.5)
        head.bias.zero_()
    opt = adam([{"params": [feats], "lr": config.feature_lr}, {"params": head.parameters(), "lr": config.head_lr}])
    targets = [torch.as_tensor(lab, dtype=torch.long, device=device) for lab in labels]
    order = np.random.default_rng(config.seed)
    loss_value = float("nan")
    with log.Bar(config.feature_iterations, "affinity features") as bar:
        for step in range(config.feature_iterations):
            if step % len(cameras) == 0:
                perm = order.permutation(len(cameras))
            i = int(perm[step % len(cameras)])
            image, _ = render_features(cloud, feats, cameras[i])
            loss = torch.nn.functional.cross_entropy(head(image.reshape(-1, config.feature_dim)),
                                                     targets[i].reshape(-1), ignore_index=IGNORE)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if step % 10 == 9 or step == config.feature_iterations - 1:  # a read-back: every 10 steps, not each
                loss_value = float(loss.detach())
                bar.update(10 if step % 10 == 9 else step % 10 + 1, info=f"loss {loss_value:.3f}")
    return AffinityModel(feats.detach(), head.weight.detach().clone(), head.bias.detach().clone(), loss_value)


def smooth_features(means: torch.Tensor, features: torch.Tensor, k: int) -> torch.Tensor:
    """Mean feature over each Gaussian's ``k`` nearest centres, itself included (SAGA's local smoothing)."""
    from scipy.spatial import cKDTree

    if k <= 1 or len(means) < 2:
        return features.clone()
    pts = means.detach().cpu().numpy().astype(np.float64)
    _, idx = cKDTree(pts).query(pts, k=min(k, len(pts)))
    idx = torch.as_tensor(idx, dtype=torch.long, device=features.device)
    return features[idx].mean(dim=1)
