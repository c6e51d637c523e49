import math

import pytest
import torch

from decoupled_gaussian.sh import eval_sh, num_coeffs, rotate_sh, sh_basis


def random_rotation(gen: torch.Generator, n: int | None = None) -> torch.Tensor:
    q = torch.randn((n or 1, 4), generator=gen, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    r = torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1).reshape(-1, 3, 3)
    return r if n else r[0]


def unit(gen, n):
    d = torch.randn((n, 3), generator=gen, dtype=torch.float64)
    return d / d.norm(dim=-1, keepdim=True)


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_rotated_coefficients_evaluate_at_rotated_directions(degree):
    gen = torch.Generator().manual_seed(degree)
    for _ in range(5):
        rot = random_rotation(gen)
        sh = torch.randn((64, num_coeffs(degree), 3), generator=gen, dtype=torch.float64)
        d = unit(gen, 64)
        rotated = rotate_sh(sh, rot)
        torch.testing.assert_close(eval_sh(rotated, d @ rot.T), eval_sh(sh, d), atol=1e-6, rtol=0)


def test_per_gaussian_rotations():
    gen = torch.Generator().manual_seed(7)
    rots = random_rotation(gen, 32)
    sh = torch.randn((32, 16, 3), generator=gen, dtype=torch.float64)
    d = unit(gen, 32)
    rotated = rotate_sh(sh, rots)
    torch.testing.assert_close(eval_sh(rotated, torch.einsum("nij,nj->ni", rots, d)), eval_sh(sh, d), atol=1e-6, rtol=0)


def test_per_gaussian_rotations_in_chunks_skipping_dc_only_gaussians():
    gen = torch.Generator().manual_seed(8)
    rots = random_rotation(gen, 40)
    sh = torch.randn((40, 16, 3), generator=gen, dtype=torch.float64)
    sh[::3, 1:] = 0  # interior Gaussians: colour only
    d = unit(gen, 40)
    rotated = rotate_sh(sh, rots, chunk=7)
    torch.testing.assert_close(eval_sh(rotated, torch.einsum("nij,nj->ni", rots, d)), eval_sh(sh, d), atol=1e-6, rtol=0)
    torch.testing.assert_close(rotated[::3], sh[::3], atol=0, rtol=0)
    torch.testing.assert_close(rotated, rotate_sh(sh, rots), atol=1e-12, rtol=0)


def test_basis_is_orthonormal_real_sh():
    """Monte-Carlo check against the definition: ∫ Y_i Y_j dΩ = δ_ij for the 16 basis functions."""
    gen = torch.Generator().manual_seed(0)
    d = unit(gen, 400_000)
    y = sh_basis(d, 3)
    gram = (y.T @ y) * (4 * math.pi / d.shape[0])
    torch.testing.assert_close(gram, torch.eye(16, dtype=torch.float64), atol=0.02, rtol=0)


def test_known_values_match_3dgs_convention():
    # Degree-1 basis in 3DGS is (-C1 y, C1 z, -C1 x): a coefficient on index 3 lights up -x.
    sh = torch.zeros((1, 4, 3), dtype=torch.float64)
    sh[0, 3, 0] = 1.0
    val = eval_sh(sh, torch.tensor([[-1.0, 0.0, 0.0]], dtype=torch.float64))
    assert val[0, 0].item() == pytest.approx(0.4886025119029199)


def test_dc_colour_round_trips_and_matches_degree_zero_evaluation():
    """sh0_to_rgb inverts rgb_to_sh0, and is what sh_to_rgb renders for a DC-only coefficient."""
    from decoupled_gaussian.sh import rgb_to_sh0, sh0_to_rgb, sh_to_rgb

    rgb = torch.rand((20, 3), generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    torch.testing.assert_close(sh0_to_rgb(rgb_to_sh0(rgb)), rgb)
    dirs = unit(torch.Generator().manual_seed(1), 20)
    torch.testing.assert_close(sh_to_rgb(rgb_to_sh0(rgb)[:, None], dirs, 0), rgb)


@pytest.mark.parametrize("stored, active", [(3, 3), (3, 2), (3, 0), (1, 1), (0, 0)])
def test_warp_sh_colours_and_their_gradients_match_the_torch_reference(stored, active):
    """``render.sh_colors`` (Warp kernels, hand-written backward) against ``sh.sh_to_rgb`` through torch's
    autograd: colours, and the gradients of a random loss to the means (through the view direction), the DC
    and the rest coefficients, the inactive degrees' included (zero); some colours clamped at 0."""
    from decoupled_gaussian.render.helpers import camera_center, sh_colors
    from decoupled_gaussian.sh import sh_to_rgb

    g = torch.Generator().manual_seed(stored * 10 + active)
    n, k = 300, (stored + 1) ** 2
    means = torch.randn(n, 3, generator=g)
    sh = torch.randn(n, k, 3, generator=g) * 0.6
    viewmat = torch.eye(4)
    viewmat[:3, 3] = torch.tensor([0.3, -0.2, 4.0])
    weights = torch.randn(n, 3, generator=g)

    def run(fn):
        m = means.clone().requires_grad_()
        dc = sh[:, :1].clone().requires_grad_()
        rest = sh[:, 1:].clone().requires_grad_()
        colors = fn(m, dc, rest)
        (colors * weights).sum().backward()
        return colors.detach(), m.grad, dc.grad, rest.grad

    def reference(m, dc, rest):
        dirs = m - camera_center(viewmat)
        dirs = dirs / dirs.norm(dim=-1, keepdim=True)
        return sh_to_rgb(torch.cat([dc, rest], 1), dirs, active)

    ours = run(lambda m, dc, rest: sh_colors(m, dc, rest, viewmat, active))
    ref = run(reference)
    assert (ref[0] == 0).any() and (ref[0] > 0).any()
    for name, a, b in zip(("colours", "means", "dc", "rest"), ours, ref):
        b = torch.zeros_like(a) if b is None else b  # torch leaves what degree 0 does not use without a gradient
        assert a.shape == b.shape, name
        assert torch.allclose(a, b, atol=2e-5, rtol=1e-5), (name, float((a - b).abs().max()))
