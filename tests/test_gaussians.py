import torch

from decoupled_gaussian.gaussians import GaussianCloud, quat_to_rotmat, rotmat_to_quat
from decoupled_gaussian.sh import eval_sh
from test_sh import random_rotation, unit


def random_cloud(n=50, degree=3, seed=0, dtype=torch.float64) -> GaussianCloud:
    g = torch.Generator().manual_seed(seed)
    return GaussianCloud(
        means=torch.randn((n, 3), generator=g, dtype=dtype),
        quats=torch.randn((n, 4), generator=g, dtype=dtype),
        log_scales=torch.randn((n, 3), generator=g, dtype=dtype) - 2,
        opacity_logits=torch.randn((n,), generator=g, dtype=dtype),
        sh=torch.randn((n, (degree + 1) ** 2, 3), generator=g, dtype=dtype),
        extras={"normals": torch.nn.functional.normalize(torch.randn((n, 3), generator=g, dtype=dtype), dim=-1),
                "label": torch.arange(n)},
    )


def test_covariance_of_transformed_cloud():
    cloud = random_cloud()
    gen = torch.Generator().manual_seed(1)
    rot = random_rotation(gen)
    t = torch.tensor([0.3, -1.0, 2.0], dtype=torch.float64)
    s = 1.7
    moved = cloud.transform(rot, t, s)
    torch.testing.assert_close(moved.covariances, s * s * rot @ cloud.covariances @ rot.T, atol=1e-10, rtol=1e-8)
    torch.testing.assert_close(moved.means, s * cloud.means @ rot.T + t)
    torch.testing.assert_close(moved.extras["normals"], cloud.extras["normals"] @ rot.T)
    assert torch.equal(moved.extras["label"], cloud.extras["label"])
    d = unit(gen, len(cloud))
    torch.testing.assert_close(eval_sh(moved.sh, d @ rot.T), eval_sh(cloud.sh, d), atol=1e-6, rtol=0)


def test_quaternion_round_trip_covers_all_pivots():
    gen = torch.Generator().manual_seed(3)
    rots = random_rotation(gen, 500)
    # include half-turns, where the w-pivot branch is singular
    flips = torch.tensor([[1.0, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=torch.float64)
    rots = torch.cat([rots, torch.diag_embed(flips)])
    torch.testing.assert_close(quat_to_rotmat(rotmat_to_quat(rots)), rots, atol=1e-10, rtol=0)


def test_subset_and_concat_pad_sh():
    a = random_cloud(10, degree=3, seed=1)
    b = random_cloud(5, degree=1, seed=2)
    both = GaussianCloud.concat([a, b])
    assert len(both) == 15 and both.sh_degree == 3
    assert torch.equal(both.sh[10:, 4:], torch.zeros(5, 12, 3, dtype=torch.float64))
    back = both.subset(torch.arange(10, 15))
    torch.testing.assert_close(back.sh[:, :4], b.sh)
    torch.testing.assert_close(back.extras["label"], b.extras["label"])


def test_without_extras_concatenates_with_a_cloud_from_another_source():
    a = random_cloud(10, seed=1)
    b = random_cloud(5, seed=2)
    b.extras.clear()
    bare = a.without_extras()
    assert bare.extras == {} and a.extras  # the input keeps its channels
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh"):
        assert getattr(bare, name) is getattr(a, name)
    assert len(GaussianCloud.concat([bare, b])) == 15


def test_activations():
    c = random_cloud()
    torch.testing.assert_close(c.opacities, 1 / (1 + torch.exp(-c.opacity_logits)))
    torch.testing.assert_close(c.scales, torch.exp(c.log_scales))
