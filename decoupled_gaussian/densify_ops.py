"""Pure densification ops on per-Gaussian parameters and their Adam state.

Each op takes ``params`` (name -> ``nn.Parameter [N, ...]``, all with the same
N) and the ``optimizer`` that owns them (one param group per name), and
rewrites both consistently: new rows get zero Adam moments, removed rows lose
theirs. Keeping these separate from the strategy and the training loop lets
the tests check each op on its own (3DGS §5.2, gsplat's strategy ops).
Prepare's densification and restore's texture fits (which prune) both edit
their parameters with them, so they live here, below both stages.
"""
from __future__ import annotations

import math
from typing import Callable

import torch

from .gaussians import quat_to_rotmat

Params = dict[str, torch.nn.Parameter]


def rewrite(params: Params, optimizer: torch.optim.Optimizer, values: dict[str, torch.Tensor],
            moments: Callable[[str, str, torch.Tensor], torch.Tensor]) -> None:
    """Swap each parameter for ``values[name]`` and its Adam moments for ``moments(name, key, old)`` (``key``:
    ``exp_avg`` or ``exp_avg_sq``); the step count stays, one per tensor, and Adam's bias correction goes on
    from it."""
    for group in optimizer.param_groups:
        old = group["params"][0]
        name = group.get("name")
        if name not in values:
            continue
        new = torch.nn.Parameter(values[name].detach().contiguous(), requires_grad=old.requires_grad)
        state = optimizer.state.pop(old, None)
        if state:
            for key in ("exp_avg", "exp_avg_sq"):
                state[key] = moments(name, key, state[key]).contiguous()
            optimizer.state[new] = state
        group["params"][0] = new
        params[name] = new


def remove(params: Params, optimizer: torch.optim.Optimizer, mask: torch.Tensor) -> None:
    """Drop the Gaussians where ``mask [N]`` is True."""
    keep = ~mask
    rewrite(params, optimizer, {k: v[keep] for k, v in params.items()}, lambda name, key, m: m[keep])


def _append(params: Params, optimizer: torch.optim.Optimizer, rows: dict[str, torch.Tensor]) -> None:
    n_new = next(iter(rows.values())).shape[0]
    values = {k: torch.cat([v.detach(), rows[k]]) for k, v in params.items()}
    rewrite(params, optimizer, values, lambda name, key, m: torch.cat([m, m.new_zeros((n_new,) + m.shape[1:])]))


def duplicate(params: Params, optimizer: torch.optim.Optimizer, mask: torch.Tensor) -> None:
    """Clone the selected (small, under-reconstructed) Gaussians in place."""
    _append(params, optimizer, {k: v.detach()[mask] for k, v in params.items()})


def split(params: Params, optimizer: torch.optim.Optimizer, mask: torch.Tensor, n: int = 2,
          generator: torch.Generator | None = None) -> None:
    """Replace each selected (large) Gaussian by ``n`` samples of it, scales divided by 0.8·n."""
    sel = {k: v.detach()[mask] for k, v in params.items()}
    scales = torch.exp(sel["log_scales"])
    rot = quat_to_rotmat(sel["quats"])
    noise = torch.randn((n,) + scales.shape, generator=generator, dtype=scales.dtype).to(scales.device)
    offsets = torch.einsum("nij,knj->kni", rot, noise * scales[None])
    rows = {k: v.repeat((n,) + (1,) * (v.dim() - 1)) for k, v in sel.items()}
    rows["means"] = (sel["means"][None] + offsets).reshape(-1, 3)
    rows["log_scales"] = (sel["log_scales"] - math.log(0.8 * n)).repeat(n, 1)
    _append(params, optimizer, rows)
    remove(params, optimizer, torch.cat([mask, mask.new_zeros(rows["means"].shape[0])]))


def reset_opacity(params: Params, optimizer: torch.optim.Optimizer, value: float = 0.01) -> None:
    """Clamp opacities to at most ``value`` and clear their Adam moments (3DGS opacity reset)."""
    cap = math.log(value / (1 - value))
    clamped = torch.clamp_max(params["opacity_logits"].detach(), cap)
    rewrite(params, optimizer, {"opacity_logits": clamped}, lambda name, key, m: torch.zeros_like(m))
