"""The median Gaussian (transmittance crosses 0.5) of the Warp rasterizer against its reference twin,
and the median depth of :func:`render_planar` on a stack of semi-transparent planes."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from decoupled_gaussian.cameras import Camera
from decoupled_gaussian.gaussians import rotmat_to_quat
from decoupled_gaussian.render import rasterize, render_planar
from decoupled_gaussian.render import reference as ref
from test_render import NAMES, SIZES, make_scene


@pytest.mark.parametrize("seed,n,width,height", SIZES)
def test_median_ids_match_reference(seed, n, width, height):
    params, view, K, (su, sv) = make_scene(seed, n, width, height, channels=2)
    _, _, meta = rasterize(*[params[k].float() for k in NAMES], view.float(), K.float(), width, height)
    _, _, meta_r = ref.rasterize(*[params[k] for k in NAMES], view, K, width, height)
    ids, ids_r = meta["median_ids"].long(), meta_r["median_ids"]
    assert ids.shape == (height, width) and ids.dtype == torch.int64
    assert torch.equal(ids, ids_r)
    # both kinds of pixel occur, and the opaque stack's front Gaussian (α ≈ 0.99) is its median
    assert (ids == -1).any() and (ids >= 0).float().mean() > 0.2
    assert int(ids[sv, su]) == n - 4


def test_median_is_the_gaussian_that_takes_transmittance_below_half():
    """Three co-centred Gaussians α = 0.3, 0.3, 0.3 front to back: T = 0.7, 0.49, 0.343 → the second."""
    width = height = 16
    K = torch.tensor([[20.0, 0, 8], [0, 20.0, 8], [0, 0, 1]])
    means = torch.tensor([[0.0, 0, 1.0], [0, 0, 1.2], [0, 0, 1.4]])
    quats = torch.tensor([[1.0, 0, 0, 0]]).expand(3, 4)
    scales = torch.full((3, 3), 50.0)  # nearly constant α over the image
    opac = torch.full((3,), 0.3)
    _, _, meta = rasterize(means, quats, scales, opac, torch.ones(3, 1), torch.eye(4), K, width, height)
    assert (meta["median_ids"] == 1).all()
    _, _, meta = rasterize(means[:1], quats[:1], scales[:1], opac[:1], torch.ones(1, 1), torch.eye(4), K, width, height)
    assert (meta["median_ids"] == -1).all()  # T = 0.7 never drops below 0.5


def _plane_gaussian(normal: torch.Tensor, point: torch.Tensor, opacity: float):
    """One huge flattened Gaussian on the plane through ``point`` with ``normal``: α ≈ opacity everywhere."""
    e1 = torch.linalg.cross(normal, torch.tensor([0.0, 1.0, 0.0]))
    e1 = e1 / e1.norm()
    e2 = torch.linalg.cross(normal, e1)
    quat = rotmat_to_quat(torch.stack([e1, e2, normal], -1)[None])
    return point[None], quat, torch.tensor([[200.0, 200.0, 1e-6]]), torch.tensor([opacity])


def test_median_depth_of_two_semi_transparent_planes_is_the_front_one():
    width, height = 24, 20
    tilt = math.radians(25.0)
    front_n = torch.tensor([math.sin(tilt), 0.0, -math.cos(tilt)])
    front = _plane_gaussian(front_n, torch.tensor([0.0, 0.0, 1.0]), 0.6)
    back = _plane_gaussian(torch.tensor([0.0, 0.0, -1.0]), torch.tensor([0.0, 0.0, 2.0]), 0.9)
    means, quats, scales, opac = (torch.cat([a, b]) for a, b in zip(front, back))
    cam = Camera("c", 30.0, 30.0, width / 2, height / 2, width, height, np.eye(4))
    out = render_planar(means, quats, scales, opac, torch.zeros(2, 1), cam)
    v, u = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    rays = torch.stack([(u + 0.5 - cam.cx) / cam.fx, (v + 0.5 - cam.cy) / cam.fy, torch.ones(height, width)], -1)
    truth = float(front_n @ torch.tensor([0.0, 0.0, 1.0])) / (rays @ front_n)  # nᵀ(D·ray) = nᵀp
    assert (out.meta["median_ids"] == 0).all()
    torch.testing.assert_close(out.median_depth[..., 0], truth, rtol=1e-4, atol=0)
    # the blended unbiased depth goes through the front plane (T = 0.4) towards the back one
    assert ((out.depth[..., 0] - truth) / truth).min() > 0.1
    # alone, the back plane is its own median; a front plane too faint to halve T has none
    alone = render_planar(*back, torch.zeros(1, 1), cam)
    torch.testing.assert_close(alone.median_depth[..., 0], torch.full((height, width), 2.0), rtol=1e-4, atol=0)
    faint = render_planar(*_plane_gaussian(front_n, torch.tensor([0.0, 0.0, 1.0]), 0.3), torch.zeros(1, 1), cam)
    assert (faint.median_depth == 0).all() and (faint.meta["median_ids"] == -1).all()
