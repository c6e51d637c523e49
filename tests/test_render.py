"""The Warp rasterizer against its dense float64 PyTorch twin, finite differences and geometry."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from decoupled_gaussian import runtime
from decoupled_gaussian.cameras import Camera, look_at
from decoupled_gaussian.errors import UserError
from decoupled_gaussian.gaussians import rotmat_to_quat
from decoupled_gaussian.render import rasterize, render_planar, render_sh
from decoupled_gaussian.render import reference as ref
from decoupled_gaussian.runtime import kernel_threads_set
from decoupled_gaussian.sh import C0, C1
from decoupled_gaussian.warp_interop import SPLIT_MIN, WarpLauncher

NAMES = ("means", "quats", "scales", "opacities", "colors")


def _rigid(g: torch.Generator) -> torch.Tensor:
    q = torch.randn(1, 4, generator=g, dtype=torch.float64)
    from decoupled_gaussian.gaussians import quat_to_rotmat

    view = torch.eye(4, dtype=torch.float64)
    view[:3, :3] = quat_to_rotmat(q)[0]
    view[:3, 3] = torch.randn(3, generator=g, dtype=torch.float64)
    return view


def make_scene(seed: int, n: int, width: int, height: int, channels: int):
    """Random Gaussians placed by pixel target and depth, with every hard case present:
    tile- and image-border straddlers, off-frustum ones that hit the Jacobian clamp,
    ones behind the camera or nearer than ``near``, flattened ones (min scale 1e-6),
    and an opaque stack in front of everything that triggers early termination."""
    g = torch.Generator().manual_seed(seed)

    def rnd(*s):
        return torch.rand(*s, generator=g, dtype=torch.float64)

    f = 0.9 * width
    K = torch.tensor([[f, 0, width / 2 + 0.3], [0, 1.05 * f, height / 2 - 0.2], [0, 0, 1]], dtype=torch.float64)
    n_stack = 4
    n_rest = n - n_stack
    u = rnd(n_rest) * (width + 8) - 4
    v = rnd(n_rest) * (height + 8) - 4
    z = 1.5 + 2.5 * rnd(n_rest)
    sigma_px = 0.5 + 5.0 * rnd(n_rest, 3)
    k = 0
    for tile_x in range(16, width, 16):  # straddle vertical tile borders
        u[k : k + 3] = tile_x + rnd(3) - 0.5
        k += 3
    for tile_y in range(16, height, 16):  # and horizontal ones
        v[k : k + 3] = tile_y + rnd(3) - 0.5
        k += 3
    u[k : k + 3] = rnd(3) - 0.5  # straddle the image border
    v[k + 3 : k + 6] = height + rnd(3) - 0.5
    k += 6
    u[k : k + 2] = -0.25 * width  # beyond the widened frustum: clamped Jacobian, reaches in by its size
    sigma_px[k : k + 2] = width / 6
    k += 2
    z[k : k + 3] = -0.5 - rnd(3)  # behind the camera
    z[k + 3] = 0.005  # in front of the camera but nearer than `near`
    k += 4
    k += 6  # these six get a min world scale of 1e-6 below (flattened)
    assert k <= n_rest
    # opaque stack at one pixel centre, in front of everything else
    su, sv = width // 2 + 0.5, height // 2 + 0.5
    u = torch.cat([u, torch.full((n_stack,), su, dtype=torch.float64)])
    v = torch.cat([v, torch.full((n_stack,), sv, dtype=torch.float64)])
    z = torch.cat([z, 1.0 + 0.05 * torch.arange(n_stack, dtype=torch.float64)])
    sigma_px = torch.cat([sigma_px, torch.full((n_stack, 3), 3.0, dtype=torch.float64)])
    opac = 0.1 + 0.85 * rnd(n_rest)
    opac[0] = 0.996  # above the 0.99 clamp near its centre, like the stack's front Gaussian
    opac = torch.cat([opac, torch.tensor([0.995, 0.97, 0.98, 0.96], dtype=torch.float64)])
    cam = torch.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)
    scales = sigma_px * z.abs()[:, None] / f
    scales[k - 6 : k, 2] = 1e-6
    view = _rigid(g)
    means = (cam - view[:3, 3]) @ view[:3, :3]  # world = Rᵀ(cam − t)
    quats = torch.randn(n, 4, generator=g, dtype=torch.float64)
    colors = rnd(n, channels)
    params = {"means": means, "quats": quats, "scales": scales, "opacities": opac, "colors": colors}
    return params, view, K, (int(su), int(sv))


def _both(params, view, K, width, height, background=None):
    """Render with Warp (float32) and the reference (float64); leaves require grad."""
    ours = {k: v.float().requires_grad_() for k, v in params.items()}
    theirs = {k: v.clone().requires_grad_() for k, v in params.items()}
    bg32 = None if background is None else background.float()
    out = rasterize(*[ours[k] for k in NAMES], view.float(), K.float(), width, height, bg32)
    out_ref = ref.rasterize(*[theirs[k] for k in NAMES], view, K, width, height, background)
    return ours, out, theirs, out_ref


def _assert_grad_close(ours: torch.Tensor, theirs: torch.Tensor, name: str) -> None:
    """≤ 1e-4 relative, with the gradient's own scale as the floor for near-zero entries."""
    torch.testing.assert_close(ours.double(), theirs, rtol=1e-4, atol=1e-4 * float(theirs.abs().max()), msg=name)


SIZES = [(0, 64, 48, 32), (1, 40, 16, 16), (2, 64, 33, 20)]


@pytest.mark.parametrize("seed,n,width,height", SIZES)
def test_forward_matches_dense_reference(seed, n, width, height):
    params, view, K, (su, sv) = make_scene(seed, n, width, height, channels=3)
    bg = torch.tensor([0.2, 0.5, 0.9], dtype=torch.float64)
    _, (image, alpha, meta), _, (image_r, alpha_r, meta_r) = _both(params, view, K, width, height, bg)
    assert image.shape == (height, width, 3) and alpha.shape == (height, width, 1)
    torch.testing.assert_close(image.double(), image_r.detach(), rtol=0, atol=1e-5)
    torch.testing.assert_close(alpha.double(), alpha_r.detach(), rtol=0, atol=1e-5)
    torch.testing.assert_close(meta["depth"].double(), meta_r["depth"].detach(), rtol=0, atol=1e-5 * 4)
    assert torch.equal(meta["radii"].long(), meta_r["radii"])
    assert torch.equal(meta["n_touched"].long(), meta_r["n_touched"])
    live = meta_r["radii"] > 0
    torch.testing.assert_close(meta["means2d"][live].double(), meta_r["means2d"][live].detach(), rtol=0, atol=1e-4)
    # the scene really exercises the hard cases
    z_cam = params["means"] @ view[:3, :3].T[:, 2] + view[2, 3]
    assert (meta["radii"][z_cam < 0.01] == 0).all() and (z_cam < 0).sum() >= 3
    assert meta["n_touched"][sv, su] == 2, "the opaque stack should stop after two Gaussians (T < 1e-4 at the third)"
    assert 0 < int(live.sum()) < n


@pytest.mark.parametrize("seed,n,width,height", SIZES)
@pytest.mark.parametrize("channels", [1, 7, 35])
def test_gradients_match_reference_autograd(seed, n, width, height, channels):
    params, view, K, _ = make_scene(seed, n, width, height, channels)
    bg = torch.linspace(0.1, 0.9, channels, dtype=torch.float64)
    ours, (image, alpha, meta), theirs, (image_r, alpha_r, meta_r) = _both(params, view, K, width, height, bg)
    g = torch.Generator().manual_seed(seed + 100)
    cot = [torch.randn(t.shape, generator=g, dtype=torch.float64) for t in (image_r, alpha_r, meta_r["depth"])]
    loss = sum((o.double() * c).sum() for o, c in zip((image, alpha, meta["depth"]), cot))
    loss.backward()
    loss_r = sum((o * c).sum() for o, c in zip((image_r, alpha_r, meta_r["depth"]), cot))
    grads_r = torch.autograd.grad(loss_r, [theirs[k] for k in NAMES] + [meta_r["means2d"]])
    for name, gr in zip(NAMES, grads_r):
        _assert_grad_close(ours[name].grad, gr, name)
    _assert_grad_close(meta["means2d"].grad, grads_r[-1], "means2d")
    assert ours["means"].grad.abs().max() > 0 and ours["quats"].grad.abs().max() > 0


def test_channel_count_does_not_change_alpha_or_geometry():
    params, view, K, _ = make_scene(3, 64, 48, 32, channels=35)
    outs = {}
    for c in (1, 3, 7, 35):
        p = dict(params, colors=params["colors"][:, :c])
        with torch.no_grad():
            image, alpha, meta = rasterize(*[p[k].float() for k in NAMES], view.float(), K.float(), 48, 32)
            image_r, _, _ = ref.rasterize(*[p[k] for k in NAMES], view, K, 48, 32)
        torch.testing.assert_close(image.double(), image_r, rtol=0, atol=1e-5)
        outs[c] = (image, alpha, meta["n_touched"])
    for c in (1, 3, 7):
        assert torch.equal(outs[c][1], outs[35][1]) and torch.equal(outs[c][2], outs[35][2])
        assert torch.equal(outs[c][0], outs[35][0][..., :c])


def _smooth_scene(dtype):
    """Five wide, semi-transparent Gaussians covering a 16x16 image: no pixel is near
    the 1/255, 0.99 or early-stop thresholds, so the render is smooth in every input."""
    g = torch.Generator().manual_seed(7)
    n = 5
    K = torch.tensor([[20.0, 0, 8], [0, 20, 8], [0, 0, 1]], dtype=dtype)
    view = torch.eye(4, dtype=dtype)
    z = 2.0 + torch.rand(n, generator=g, dtype=dtype)
    uv = 4 + 8 * torch.rand(n, 2, generator=g, dtype=dtype)
    means = torch.cat([(uv - 8) / 20 * z[:, None], z[:, None]], -1)
    params = {
        "means": means,
        "quats": torch.randn(n, 4, generator=g, dtype=dtype),
        "scales": (6 + 4 * torch.rand(n, 3, generator=g, dtype=dtype)) * z[:, None] / 20,
        "opacities": 0.3 + 0.3 * torch.rand(n, generator=g, dtype=dtype),
        "colors": torch.rand(n, 2, generator=g, dtype=dtype),
    }
    return params, view, K


def test_reference_gradients_match_finite_differences_float64():
    params, view, K = _smooth_scene(torch.float64)
    inputs = tuple(params[k].clone().requires_grad_() for k in NAMES)
    g = torch.Generator().manual_seed(3)
    cot = [torch.randn(16, 16, c, generator=g, dtype=torch.float64) for c in (2, 1, 1)]

    def fn(*x):  # one random projection of every output: FD of each input entry, one backward
        image, alpha, meta = ref.rasterize(*x, view, K, 16, 16)
        return sum((o * c).sum() for o, c in zip((image, alpha, meta["depth"]), cot))

    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-5)


def test_warp_gradients_match_finite_differences():
    """Directional central differences of the float32 Warp render, summed in float64."""
    params, view, K = _smooth_scene(torch.float64)
    g = torch.Generator().manual_seed(11)
    cot = torch.randn(16, 16, 2, generator=g, dtype=torch.float64)

    def loss(p):
        image, alpha, meta = rasterize(*[p[k].float() for k in NAMES], view.float(), K.float(), 16, 16)
        return (image.double() * cot).sum() + alpha.double().sum() + meta["depth"].double().sum()

    leaves = {k: v.float().requires_grad_() for k, v in params.items()}
    loss(leaves).backward()
    h = 1e-3
    for name in NAMES:
        direction = torch.randn(params[name].shape, generator=g, dtype=torch.float64)
        plus = loss({**params, name: params[name] + h * direction})
        minus = loss({**params, name: params[name] - h * direction})
        fd = float((plus - minus) / (2 * h))
        analytic = float((leaves[name].grad.double() * direction).sum())
        assert abs(fd - analytic) <= 2e-3 * max(abs(analytic), 1.0), (name, fd, analytic)


def test_culled_gaussians_have_zero_gradient_and_radius():
    params, view, K, _ = make_scene(4, 48, 32, 32, channels=3)
    leaves = {k: v.float().requires_grad_() for k, v in params.items()}
    image, alpha, meta = rasterize(*[leaves[k] for k in NAMES], view.float(), K.float(), 32, 32)
    (image.sum() + alpha.sum()).backward()
    culled = meta["radii"] == 0
    assert culled.any()
    for name in NAMES:
        assert (leaves[name].grad[culled] == 0).all(), name


# Above SPLIT_MIN pixels and Gaussians, so that every per-pixel and per-Gaussian kernel runs split on the CPU
SPLIT_SCENE = dict(seed=5, n=5000, width=96, height=64, channels=7)


def _render_with_threads(threads: int, params, view, K, cotangents):
    """Outputs and gradients of one render with ``threads`` CPU kernel threads."""
    w, h = SPLIT_SCENE["width"], SPLIT_SCENE["height"]
    with kernel_threads_set(threads):
        assert WarpLauncher("cpu").parts(w * h) == threads
        leaves = {k: v.float().requires_grad_() for k, v in params.items()}
        image, alpha, meta = rasterize(*[leaves[k] for k in NAMES], view.float(), K.float(), w, h)
        sum((o * c).sum() for o, c in zip((image, alpha, meta["depth"]), cotangents)).backward()
    outputs = [image, alpha, meta["depth"], meta["radii"], meta["n_touched"], meta["median_ids"], meta["means2d"]]
    return [o.detach() for o in outputs], [leaves[k].grad for k in NAMES] + [meta["means2d"].grad]


@pytest.fixture(scope="module")
def split_scene():
    assert SPLIT_SCENE["n"] >= SPLIT_MIN and SPLIT_SCENE["width"] * SPLIT_SCENE["height"] >= SPLIT_MIN
    params, view, K, _ = make_scene(**SPLIT_SCENE)
    w, h, c = SPLIT_SCENE["width"], SPLIT_SCENE["height"], SPLIT_SCENE["channels"]
    g = torch.Generator().manual_seed(7)
    cotangents = [torch.randn(h, w, k, generator=g) for k in (c, 1, 1)]
    return params, view, K, cotangents, _render_with_threads(1, params, view, K, cotangents)


@pytest.mark.parametrize("threads", [2, 3])
def test_split_forward_is_bit_identical_to_one_thread(split_scene, threads):
    params, view, K, cotangents, (single, _) = split_scene
    split, _ = _render_with_threads(threads, params, view, K, cotangents)
    for name, a, b in zip(("image", "alpha", "depth", "radii", "n_touched", "median_ids", "means2d"), single, split):
        assert torch.equal(a, b), name
    assert (single[4] > 0).float().mean() > 0.5, "most pixels should see Gaussians"


@pytest.mark.parametrize("threads", [2, 3])
def test_split_backward_matches_one_thread_and_repeats_bit_for_bit(split_scene, threads):
    """Per-thread sums differ from one thread's only in the order of float32 additions, and the order is
    fixed: the same inputs give the same bits every run."""
    params, view, K, cotangents, (_, single) = split_scene
    _, split = _render_with_threads(threads, params, view, K, cotangents)
    _, again = _render_with_threads(threads, params, view, K, cotangents)
    for name, a, b, c in zip((*NAMES, "means2d"), single, split, again):
        assert torch.equal(b, c), f"{name}: two runs with {threads} threads differ"
        torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-5 * float(a.abs().max()), msg=name)
        assert a.abs().max() > 0, name


def test_split_backward_parts_capped_by_memory_are_those_of_fewer_threads(split_scene, monkeypatch):
    """With room for one extra [N, …] gradient buffer, three threads split the backward in two parts, which
    must be exactly the two-thread split: which pixels go to which part depends on the part count alone."""
    from decoupled_gaussian.render import autograd

    params, view, K, cotangents, _ = split_scene
    _, two = _render_with_threads(2, params, view, K, cotangents)
    groups = (SPLIT_SCENE["channels"] + 3) // 4
    monkeypatch.setattr(autograd, "GRADIENT_PARTS_BYTES", 4 * SPLIT_SCENE["n"] * (7 + 4 * groups))
    _, capped = _render_with_threads(3, params, view, K, cotangents)
    for name, a, b in zip((*NAMES, "means2d"), two, capped):
        assert torch.equal(a, b), name


def test_split_render_in_a_forked_child_after_the_parent_split(split_scene):
    """A forked child has none of its parent's pool threads: its split launches must start their own, not wait
    on threads that do not exist there (tests/fault_driver.py forks dgs runs)."""
    import os
    import time

    params, view, K, cotangents, (single, _) = split_scene
    _render_with_threads(2, params, view, K, cotangents)  # the parent's pool exists now
    pid = os.fork()
    if pid == 0:
        try:
            outputs, _ = _render_with_threads(2, params, view, K, cotangents)
            os._exit(0 if torch.equal(outputs[0], single[0]) else 1)
        finally:
            os._exit(2)
    deadline = time.monotonic() + 60
    while (done := os.waitpid(pid, os.WNOHANG))[0] == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    if done[0] == 0:
        os.kill(pid, 9)
        os.waitpid(pid, 0)
        pytest.fail("the forked child's split render hung")
    assert os.waitstatus_to_exitcode(done[1]) == 0


def test_thread_count_comes_from_dgs_threads(monkeypatch):
    monkeypatch.setattr(runtime, "_kernel_threads", None)
    monkeypatch.setenv("DGS_THREADS", "3")
    assert runtime.kernel_threads() == 3
    monkeypatch.setattr(runtime, "_kernel_threads", None)
    monkeypatch.setenv("DGS_THREADS", "two")
    with pytest.raises(UserError, match="DGS_THREADS='two'"):
        runtime.kernel_threads()


def test_bad_shapes_are_rejected():
    params, view, K, _ = make_scene(0, 24, 16, 16, channels=3)
    p = [params[k].float() for k in NAMES]
    with pytest.raises(ValueError, match="quats"):
        rasterize(p[0], p[1][:, :3], *p[2:], view.float(), K.float(), 16, 16)
    with pytest.raises(ValueError, match="background"):
        rasterize(*p, view.float(), K.float(), 16, 16, background=torch.zeros(4))


def _camera(eye, target, width, height, f) -> Camera:
    w2c = look_at(np.asarray(eye, float), np.asarray(target, float), np.array([0.0, 0.0, 1.0]))
    return Camera("test", f, f, width / 2, height / 2, width, height, w2c)


def test_render_sh_uses_direction_from_camera_centre():
    g = torch.Generator().manual_seed(5)
    n = 6
    means = 0.3 * torch.randn(n, 3, generator=g)
    quats, scales = torch.randn(n, 4, generator=g), torch.full((n, 3), 0.2)
    opac = torch.full((n,), 0.6)
    sh = 0.5 * torch.randn(n, 4, 3, generator=g)  # degree 1: view-dependent
    for eye in ([3.0, 0.0, 0.5], [0.0, -3.0, 1.0]):
        cam = _camera(eye, [0, 0, 0], 24, 20, 30.0)
        image, alpha, _ = render_sh(means, quats, scales, opac, sh, cam)
        d = means.double() - torch.as_tensor(cam.center)  # independent of render's own centre formula
        d = d / d.norm(dim=-1, keepdim=True)
        x, y, zc = d[:, :1], d[:, 1:2], d[:, 2:]
        raw = C0 * sh[:, 0] - C1 * y * sh[:, 1] + C1 * zc * sh[:, 2] - C1 * x * sh[:, 3]
        rgb = torch.clamp_min(raw + 0.5, 0).float()
        viewmat = torch.as_tensor(cam.world_to_camera, dtype=torch.float32)
        K = torch.as_tensor(cam.K, dtype=torch.float32)
        expected, _, _ = rasterize(means, quats, scales, opac, rgb, viewmat, K, 24, 20)
        torch.testing.assert_close(image, expected, rtol=0, atol=1e-6)
        assert alpha.max() > 0.5


def _oblique_plane(width: int, height: int):
    """A textured plane of flattened Gaussians tilted 50° away from a camera at the origin."""
    g = torch.Generator().manual_seed(9)
    tilt = math.radians(50.0)
    normal = torch.tensor([0.0, -math.sin(tilt), -math.cos(tilt)], dtype=torch.float64)  # faces the camera
    e1 = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    e2 = torch.linalg.cross(normal, e1)
    origin = torch.tensor([0.0, 0.0, 3.0], dtype=torch.float64)
    a, b = torch.meshgrid(
        torch.arange(-2.7, 2.71, 0.15, dtype=torch.float64), torch.arange(-1.7, 4.11, 0.15, dtype=torch.float64),
        indexing="ij"
    )
    means = origin + a.reshape(-1, 1) * e1 + b.reshape(-1, 1) * e2
    n = means.shape[0]
    angle = 2 * math.pi * torch.rand(n, generator=g, dtype=torch.float64)  # random in-plane rotation
    c, sn = torch.cos(angle)[:, None], torch.sin(angle)[:, None]
    axis1, axis2 = c * e1 + sn * e2, -sn * e1 + c * e2
    rot = torch.stack([axis1, axis2, normal.expand(n, 3)], -1)  # columns: in-plane, in-plane, normal
    quats = rotmat_to_quat(rot).float()
    scales = torch.tensor([0.12, 0.12, 1e-6]).expand(n, 3).clone()
    colors = torch.rand(n, 3, generator=g)  # texture
    cam = Camera("plane", 40.0, 40.0, width / 2, height / 2, width, height, np.eye(4))
    plane_offset = float(normal @ origin)  # nᵀX = nᵀo on the plane
    return means.float(), quats, scales, torch.full((n,), 0.8), colors, cam, normal, plane_offset


def test_unbiased_depth_of_oblique_plane_matches_ray_plane_intersection():
    width, height = 32, 32
    means, quats, scales, opac, colors, cam, normal, offset = _oblique_plane(width, height)
    out = render_planar(means, quats, scales, opac, colors, cam)
    v, u = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    rays = torch.stack([(u + 0.5 - cam.cx) / cam.fx, (v + 0.5 - cam.cy) / cam.fy, torch.ones(height, width)], -1)
    truth = offset / (rays.double() @ normal)  # D with D·ray on the plane; ray z = 1 so D is camera z
    covered = out.alpha[..., 0] > 0.5
    assert covered.float().mean() > 0.9
    rel = (out.depth[..., 0].double() - truth).abs() / truth
    assert rel[covered].max() < 0.005
    # the blended z of the same pass is biased where the plane is steep; D is not
    blended = out.meta["depth"][..., 0].double() / out.alpha[..., 0].double()
    assert ((blended - truth).abs() / truth)[covered].max() > rel[covered].max()
    # normals face the camera and equal the plane's
    n_unit = out.normal / out.normal.norm(dim=-1, keepdim=True)
    torch.testing.assert_close(n_unit[covered].double(), normal.expand(int(covered.sum()), 3), atol=1e-4, rtol=0)
    assert out.image.shape == (height, width, 3) and out.distance.shape == (height, width, 1)


@pytest.mark.parametrize("n", [0, 3])
def test_empty_or_fully_culled_scene_renders_background(n):
    K = torch.tensor([[20.0, 0, 8], [0, 20, 8], [0, 0, 1]])
    means = torch.tensor([[0.0, 0.0, -1.0]]).repeat(n, 1)  # all behind the camera
    leaves = [means, torch.randn(n, 4), torch.full((n, 3), 0.1), torch.full((n,), 0.5), torch.rand(n, 2)]
    leaves = [t.requires_grad_() for t in leaves]
    bg = torch.tensor([0.25, 0.75])
    image, alpha, meta = rasterize(*leaves, torch.eye(4), K, 20, 12, bg)
    assert torch.equal(image, bg.expand(12, 20, 2)) and (alpha == 0).all() and (meta["n_touched"] == 0).all()
    image.sum().backward()
    assert all(t.grad is not None and (t.grad == 0).all() for t in leaves)
