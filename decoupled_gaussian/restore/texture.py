"""Opacity and SH fine-tuning with fixed geometry, shared by the object (§4.2.3) and the scene patch (§4.2.4).

Only {σ_g, C_g} are parameters; means, rotations and scales stay as built.
Pruning goes through :func:`densify_ops.remove`, so the Adam moments
follow the Gaussians that remain.

:meth:`TextureParams.hold_out` sets Gaussians aside (the object's carving holds out those no training view
sees): they are neither rendered nor stepped, so their parameters and Adam moments stay as they were, the
sparse update of gsplat's selective Adam. In a dense step a Gaussian with no gradient would still move by its
old momentum, and every step would pay for it: G_O's interior is most of its Gaussians.
"""
from __future__ import annotations

import torch

from ..densify_ops import remove, rewrite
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

        self.held: dict | None = None  # the held-out rows (hold_out), with where they go back

    def __len__(self) -> int:
        """The Gaussians in the fit (without the held-out ones)."""
        return self.geometry["means"].shape[0]

    def total(self) -> int:
        """All Gaussians, held out or not."""
        return len(self) + (int(self.held["mask"].sum()) if self.held else 0)

    def hold_out(self, mask: torch.Tensor | None) -> None:
        """Set aside the Gaussians where ``mask`` (bool over all of them, :meth:`total`, in their original order)
        holds, and bring back any set aside before; None brings all back. Held-out rows keep their values and
        Adam moments untouched until they come back, in their original place."""
        self._restore()
        if mask is None or not bool(mask.any()):
            return
        rows = {name: t[mask] for name, t in {**self.geometry, **self.extras}.items()}
        values = {name: p.detach()[mask] for name, p in self.params.items()}
        moments = {}
        for group in self.optimizer.param_groups:
            p, name = group["params"][0], group["name"]
            state = self.optimizer.state.get(p)
            if state:
                moments[name] = {k: state[k][mask] for k in ("exp_avg", "exp_avg_sq")}
        self.held = {"mask": mask.clone(), "rows": rows, "values": values, "moments": moments}
        self._drop(mask)

    def _restore(self) -> None:
        """Put the held-out rows back between the others, in their original order."""
        if self.held is None:
            return
        held, mask = self.held, self.held["mask"]
        self.held = None

        def merged(fit: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
            full = fit.new_empty((len(mask),) + fit.shape[1:])
            full[~mask], full[mask] = fit, out
            return full

        self.geometry = {k: merged(v, held["rows"][k]) for k, v in self.geometry.items()}
        self.extras = {k: merged(v, held["rows"][k]) for k, v in self.extras.items()}

        def moments(name: str, key: str, m: torch.Tensor) -> torch.Tensor:
            out = held["moments"].get(name)  # none if held out before Adam's first step: its moments start at 0
            return merged(m, out[key] if out else m.new_zeros((int(mask.sum()),) + m.shape[1:]))

        rewrite(self.params, self.optimizer,
                {name: merged(p.detach(), held["values"][name]) for name, p in self.params.items()}, moments)

    def cloud(self) -> GaussianCloud:
        """The current cloud (differentiable in opacity and SH)."""
        p, g = self.params, self.geometry
        opacity = p["opacity_logits"] if "opacity_logits" in p else g["opacity_logits"]
        return GaussianCloud(g["means"], g["quats"], g["log_scales"], opacity,
                             torch.cat([p["sh_dc"], p["sh_rest"]], 1), dict(self.extras))

    def _drop(self, mask: torch.Tensor) -> None:
        """Take the rows where ``mask`` holds out of the fit: parameters, Adam moments, geometry and extras."""
        remove(self.params, self.optimizer, mask)
        keep = ~mask
        self.geometry = {k: v[keep] for k, v in self.geometry.items()}
        self.extras = {k: v[keep] for k, v in self.extras.items()}

    def prune(self, mask: torch.Tensor) -> int:
        """Remove the Gaussians where ``mask`` holds (over those in the fit; held-out ones stay); returns how many
        went."""
        n = int(mask.sum())
        if n:
            self._drop(mask)
            if self.held is not None:
                fit = ~self.held["mask"]
                survivors = torch.ones_like(fit)
                survivors[fit.nonzero()[:, 0][mask]] = False
                self.held["mask"] = self.held["mask"][survivors]
        return n

    def step(self, loss: torch.Tensor) -> None:
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
