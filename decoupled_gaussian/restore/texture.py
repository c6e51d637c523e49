"""Opacity and SH fine-tuning with fixed geometry, shared by the object (§4.2.3) and the scene patch (§4.2.4).

Only {σ_g, C_g} are parameters; means, rotations and scales stay as built.
Pruning goes through :func:`densify_ops.remove`, so the Adam moments
follow the Gaussians that remain.
"""
from __future__ import annotations

import torch

from ..densify_ops import remove
from ..gaussians import GaussianCloud
from ..runtime import adam
from .config import DecoupleConfig


class TextureParams:
    """The trainable texture of a cloud: opacity logits (unless ``train_opacity`` is False), SH DC, higher SH
    bands."""

    def __init__(self, cloud: GaussianCloud, config: DecoupleConfig, train_opacity: bool = True):
        self.geometry = {"means": cloud.means.detach(), "quats": cloud.quats.detach(),
                         "log_scales": cloud.log_scales.detach()}
        self.extras = {k: v.detach() for k, v in cloud.extras.items()}
        opacity = {"opacity_logits": torch.nn.Parameter(cloud.opacity_logits.detach().clone())} if train_opacity else {}
        if not train_opacity:
            self.geometry["opacity_logits"] = cloud.opacity_logits.detach()
        self.params = {
            **opacity,
            "sh_dc": torch.nn.Parameter(cloud.sh[:, :1].detach().clone()),
            "sh_rest": torch.nn.Parameter(cloud.sh[:, 1:].detach().clone()),
        }
        lrs = {"opacity_logits": config.lr_opacity, "sh_dc": config.lr_sh_dc, "sh_rest": config.lr_sh_rest}
        self.optimizer = adam([{"params": [p], "lr": lrs[k], "name": k} for k, p in self.params.items()], eps=1e-15)

    def __len__(self) -> int:
        return self.geometry["means"].shape[0]

    def cloud(self) -> GaussianCloud:
        """The current cloud (differentiable in opacity and SH)."""
        p, g = self.params, self.geometry
        opacity = p["opacity_logits"] if "opacity_logits" in p else g["opacity_logits"]
        return GaussianCloud(g["means"], g["quats"], g["log_scales"], opacity,
                             torch.cat([p["sh_dc"], p["sh_rest"]], 1), dict(self.extras))

    def prune(self, mask: torch.Tensor) -> int:
        """Remove the Gaussians where ``mask`` holds; returns how many went."""
        n = int(mask.sum())
        if n:
            remove(self.params, self.optimizer, mask)
            keep = ~mask
            self.geometry = {k: v[keep] for k, v in self.geometry.items()}
            self.extras = {k: v[keep] for k, v in self.extras.items()}
        return n

    def step(self, loss: torch.Tensor) -> None:
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
