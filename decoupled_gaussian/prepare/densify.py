"""Adaptive density control as a strategy (3DGS §5.2): when to clone, split, prune, reset.

The strategy owns its hyperparameters (:class:`DensifyConfig`) and an explicit
state dict (accumulated screen-space gradients, visibility counts, max radii);
the training loop only calls :meth:`DensifyStrategy.step_post_backward`. The
edits themselves are the pure ops in :mod:`densify_ops`.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import torch

from .. import densify_ops as ops


@dataclass(frozen=True)
class DensifyConfig:
    """3DGS densification hyperparameters (defaults from the 3DGS paper's code release)."""

    grad_threshold: float = 0.0002
    """Mean norm of ∂L/∂(2D mean) in NDC units above which a Gaussian is densified."""
    percent_dense: float = 0.01
    """Gaussians whose largest scale is below this fraction of the scene extent are cloned, larger ones split."""
    start_iter: int = 500
    """First iteration at which densification runs."""
    stop_iter: int = 15_000
    """Last iteration at which densification runs."""
    interval: int = 100
    """Iterations between densification steps."""
    reset_every: int = 3000
    """Iterations between opacity resets while densifying (0 disables); never compressed for short runs."""
    prune_opacity: float = 0.005
    """Gaussians less opaque than this are removed."""
    max_screen_radius: float = 20.0
    """From ``size_prune_from`` on, Gaussians with a 2D radius above this many pixels are removed."""
    max_world_scale: float = 0.1
    """From ``size_prune_from`` on, Gaussians whose largest scale exceeds this fraction of the
    scene extent, or of their distance from the cameras' centre when that is larger, are removed. The
    distance term (not in 3DGS) keeps the background: a floor seen up to the horizon needs Gaussians
    as wide as a pixel is there, and pruning them by the extent alone left it empty."""
    max_gaussians: int = 200_000
    """Hard cap on the number of Gaussians (densification stops adding beyond it)."""
    size_prune_from: int | None = None
    """First step at which Gaussians too big on screen or in the world are removed; None: after the first
    opacity reset (3DGS: step 3000 of 30k)."""
    size_prune_share: float | None = None
    """In a run that never resets (every run under ~6000 steps), :meth:`for_iterations` starts the size prunes
    at this share of the densification window; 3DGS's own is (3000 − 500) / (15000 − 500) ≈ 0.17. None
    (default) keeps them for after a reset, so a short run never prunes for size (``docs/decisions.md``,
    "Size prunes in short runs")."""

    def for_iterations(self, iterations: int) -> "DensifyConfig":
        """3DGS's schedule cut to a run of ``iterations``, not compressed into it.

        Densification starts at step 500 (sooner only in runs under 5000 steps, at a tenth of the run) and
        stops at half the run (3DGS: 15k of 30k), with at least 15 rounds; the opacity reset keeps its
        3000-step period, so a run that stops densifying before step 3000 never resets. Compressing the
        whole 30k schedule instead put resets every 200–300 steps in a 2–3k run: every reset makes the
        scene transparent again, 200 steps cannot recover, and the held-out PSNR of bonsai fell to 11 dB
        (``docs/decisions.md``, "Short training schedules").
        """
        start = min(self.start_iter, max(1, iterations // 10))
        stop = min(self.stop_iter, iterations // 2)
        interval = max(20, min(self.interval, (stop - start) // 15)) if stop > start else self.interval
        prune_from = self.size_prune_from
        if prune_from is None and self.size_prune_share is not None and not (self.reset_every
                                                                              and self.reset_every <= stop):
            prune_from = start + round((stop - start) * self.size_prune_share)
        return replace(self, start_iter=start, stop_iter=stop, interval=interval, size_prune_from=prune_from)


class DensifyStrategy:
    def __init__(self, config: DensifyConfig, scene_extent: float, seed: int = 0, centre=None):
        self.config = config
        self.extent = scene_extent
        self.centre = None if centre is None else torch.as_tensor(centre, dtype=torch.float32)
        self.generator = torch.Generator().manual_seed(seed)

    def world_scale_limit(self, means: torch.Tensor) -> torch.Tensor:
        """[N] largest allowed scale: max_world_scale × max(extent, distance from the cameras' centre)."""
        reach = torch.full((means.shape[0],), self.extent, device=means.device)
        if self.centre is not None:
            reach = torch.maximum(reach, (means - self.centre.to(means.device)).norm(dim=-1))
        return self.config.max_world_scale * reach

    def init_state(self, n: int, device: torch.device | str = "cpu") -> dict:
        return {
            "grad_accum": torch.zeros(n, device=device),
            "count": torch.zeros(n, device=device),
            "max_radii": torch.zeros(n, device=device),
        }

    def accumulate(self, state: dict, means2d_grad: torch.Tensor, radii: torch.Tensor, width: int, height: int) -> None:
        """Add one view's screen-space gradient norms (converted to NDC) for visible Gaussians."""
        visible = radii > 0
        g = means2d_grad[visible] * torch.tensor([width / 2.0, height / 2.0], device=means2d_grad.device)
        state["grad_accum"][visible] += g.norm(dim=-1)
        state["count"][visible] += 1
        state["max_radii"][visible] = torch.maximum(state["max_radii"][visible], radii[visible].to(state["max_radii"]))

    def step_post_backward(self, params: ops.Params, optimizer: torch.optim.Optimizer, state: dict, step: int,
                           means2d_grad: torch.Tensor, radii: torch.Tensor, width: int, height: int) -> dict:
        """Call after ``loss.backward()`` at 1-based ``step``; returns the (possibly resized) state."""
        c = self.config
        if step > c.stop_iter:
            return state
        self.accumulate(state, means2d_grad, radii, width, height)
        if step >= c.start_iter and step % c.interval == 0:
            size_prune = step >= c.size_prune_from if c.size_prune_from is not None else \
                bool(c.reset_every) and step > c.reset_every
            state = self._densify_and_prune(params, optimizer, state, size_prune)
        if c.reset_every and step % c.reset_every == 0:
            ops.reset_opacity(params, optimizer, 0.01)
        return state

    def _densify_and_prune(self, params, optimizer, state, size_prune: bool) -> dict:
        c = self.config
        mean_grad = state["grad_accum"] / state["count"].clamp_min(1)
        big_grad = mean_grad >= c.grad_threshold
        room = c.max_gaussians - params["means"].shape[0]
        if room <= 0:
            big_grad[:] = False
        elif int(big_grad.sum()) > room:  # keep the strongest gradients within the cap
            idx = torch.topk(torch.where(big_grad, mean_grad, -1.0), room).indices
            big_grad = torch.zeros_like(big_grad)
            big_grad[idx] = True
        max_scale = torch.exp(params["log_scales"].detach()).max(dim=-1).values
        small = max_scale <= c.percent_dense * self.extent
        n0 = params["means"].shape[0]
        ops.duplicate(params, optimizer, big_grad & small)
        n1 = params["means"].shape[0]
        split_mask = torch.cat([big_grad & ~small, big_grad.new_zeros(n1 - n0)])
        ops.split(params, optimizer, split_mask, n=2, generator=self.generator)
        opac = torch.sigmoid(params["opacity_logits"].detach())
        max_scale = torch.exp(params["log_scales"].detach()).max(dim=-1).values
        prune = opac < c.prune_opacity
        if size_prune:
            prune |= max_scale > self.world_scale_limit(params["means"].detach())
            # radii are only known for the Gaussians that existed before this step; new ones are kept
            kept = torch.cat([state["max_radii"], state["max_radii"][big_grad & small]])[~split_mask]
            radii = torch.cat([kept, kept.new_zeros(params["means"].shape[0] - kept.shape[0])])
            prune |= radii > c.max_screen_radius
        if bool(prune.all()):
            prune[torch.argmax(opac)] = False  # never remove every Gaussian
        ops.remove(params, optimizer, prune)
        return self.init_state(params["means"].shape[0], params["means"].device)
