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
