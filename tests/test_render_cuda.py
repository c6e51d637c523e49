"""The CUDA path against the CPU one: the rasterizer (Warp-CUDA vs Warp-CPU, gsplat vs ours), the MPM substep
(CUDA graphs vs CPU), the trainer's steps and the renders; skipped without CUDA (scripts/gpu_check.sh runs them)."""
from __future__ import annotations

import pytest
import torch

from decoupled_gaussian.render import rasterize
from test_render import NAMES, make_scene

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


def _render(params, view, K, width, height, device):
    leaves = {k: v.float().to(device).requires_grad_() for k, v in params.items()}
    image, alpha, meta = rasterize(*[leaves[k] for k in NAMES], view.float().to(device), K.float().to(device),
                                   width, height)
    g = torch.Generator().manual_seed(1)
    cot = torch.randn(image.shape, generator=g).to(device)
    ((image * cot).sum() + alpha.sum() + meta["depth"].sum()).backward()
    grads = {k: leaves[k].grad.cpu() for k in NAMES}
    grads["means2d"] = meta["means2d"].grad.cpu()
    return image.detach().cpu(), alpha.detach().cpu(), meta, grads


@pytest.mark.parametrize("channels", [3, 35])
def test_cuda_matches_cpu(channels):
    params, view, K, _ = make_scene(0, 64, 48, 32, channels)
    image_c, alpha_c, meta_c, grads_c = _render(params, view, K, 48, 32, "cpu")
    image_g, alpha_g, meta_g, grads_g = _render(params, view, K, 48, 32, "cuda")
    torch.testing.assert_close(image_g, image_c, rtol=0, atol=1e-5)
    torch.testing.assert_close(alpha_g, alpha_c, rtol=0, atol=1e-5)
    assert torch.equal(meta_g["n_touched"].cpu(), meta_c["n_touched"])
    assert torch.equal(meta_g["radii"].cpu(), meta_c["radii"])
    for name, g in grads_c.items():  # atomics sum in another order on the GPU
        torch.testing.assert_close(grads_g[name], g, rtol=1e-4, atol=1e-4 * float(g.abs().max()), msg=name)


def test_gsplat_agrees_with_ours():
    """gsplat clamps α at 0.999 and sizes footprints slightly differently, so the scene
    keeps opacities ≤ 0.9 and the comparison allows small differences in far tails."""
    pytest.importorskip("gsplat")
    params, view, K, _ = make_scene(1, 64, 48, 32, 3)
    params["opacities"] = params["opacities"].clamp_max(0.9)
    p = [params[k].float().to("cuda").requires_grad_() for k in NAMES]
    image, alpha, meta = rasterize(*p, view.float(), K.float(), 48, 32)
    ours_grad = torch.autograd.grad(image.sum(), p[4])[0]
    q = [t.detach().clone().requires_grad_() for t in p]
    g_image, g_alpha, g_meta = rasterize(*q, view.float(), K.float(), 48, 32, backend="gsplat")
    g_image.sum().backward()
    assert (g_image - image).abs().mean() < 5e-3
    assert (g_alpha - alpha).abs().mean() < 5e-3
    assert (g_meta["depth"] - meta["depth"]).abs().mean() < 5e-2 * float(meta["depth"].abs().max())
    assert g_meta["means2d"].grad is not None and g_meta["means2d"].grad.shape == (64, 2)
    assert (q[4].grad - ours_grad).abs().mean() < 5e-3  # ∂image/∂colour is the blend weight, in both


def test_renders_take_device_clouds_and_host_cameras():
    """render_sh and render_planar on CUDA Gaussians give the CPU's images (cameras stay on the host)."""
    from decoupled_gaussian.render.helpers import render_planar, render_sh
    from synthetic import checker_plane_gaussians, ring_cameras

    means, quats, scales, opacities, rgb = checker_plane_gaussians(cells=24)
    sh = torch.zeros(len(means), 4, 3)
    sh[:, 0] = (rgb - 0.5) / 0.28209479177387814
    cam = ring_cameras(3, 40)[1]
    out = {}
    for dev in ("cpu", "cuda"):
        t = [x.float().to(dev) for x in (means, quats, scales, opacities, sh)]
        image = render_sh(*t, cam, background=torch.tensor([0.2, 0.3, 0.4]))[0]
        planar = render_planar(*t[:4], rgb.float().to(dev), cam)
        out[dev] = (image.cpu(), planar.depth.cpu(), planar.normal.cpu())
    for a, b in zip(out["cpu"], out["cuda"]):
        torch.testing.assert_close(b, a, rtol=0, atol=1e-4)


def _jelly(device: str, n: int = 4000, capture: bool | None = None):
    from decoupled_gaussian.simulate import boundary as bc
    from decoupled_gaussian.simulate.materials import Material
    from decoupled_gaussian.simulate.solver import MPMSolver, Particles, SolverOptions

    gen = torch.Generator().manual_seed(0)
    x = 0.35 + 0.3 * torch.rand(n, 3, generator=gen)
    bcs = [bc.BoundingBox(), bc.ParticleImpulse(force=(0, 0, 1e-3), point=(0.5, 0.5, 0.5), size=(0.1, 0.1, 0.1),
                                                num_dt=5, start_time=0.002),
           bc.SceneDirichlet(points=torch.tensor([[0.5, 0.5, 0.3]]), velocity=(0.0, 0.0, 0.0))]
    return MPMSolver(Particles(x=x.to(device), vol=torch.full((n,), 0.3 ** 3 / n, device=device)),
                     [Material("jelly", E=2e5, nu=0.3, density=200.0)], bcs,
                     SolverOptions(n_grid=32, dt=1e-4, sort_every=30), device=device, capture=capture)


def test_mpm_on_cuda_with_graphs_follows_the_cpu():
    """100 substeps in frames of 40 (graphs of 20, 10, ... between re-sorts and the impulse's check): CUDA's
    atomics add in another order, so positions agree to float32 noise, not bit for bit."""
    cpu, graphs, plain = _jelly("cpu"), _jelly("cuda"), _jelly("cuda", capture=False)
    assert graphs.capture and not plain.capture
    for frame in (1, 2, 3):
        for s in (cpu, graphs, plain):
            s.step(40, frame=frame)
    assert graphs._graphs and int(graphs.counter[0]) == graphs.substep == 120
    x = cpu.in_input_order(cpu.x)
    for s in (graphs, plain):
        torch.testing.assert_close(s.in_input_order(s.x).cpu(), x, rtol=0, atol=1e-5)
    start = _jelly("cpu")
    assert float((x - start.in_input_order(start.x)).abs().max()) > 1e-4  # and the run moved them


def test_trainer_steps_on_cuda_follow_the_cpu(tmp_path):
    """A few prepare steps (planar losses, exposure, densification statistics) on CUDA: the losses track the
    CPU's, and every parameter and the Adam state are on the GPU."""
    from decoupled_gaussian.io.images import load_images
    from decoupled_gaussian.io.load import load_dataset
    from decoupled_gaussian.prepare.config import PrepareConfig
    from decoupled_gaussian.prepare.train import Trainer, initial_cloud
    from synthetic import plane_dataset

    ds = load_dataset(plane_dataset(tmp_path / "plane", n_views=4, res=32))
    config = PrepareConfig(iterations=10, normal_from_fraction=0.0, exposure=True)
    losses = {}
    for dev in ("cpu", "cuda"):
        trainer = Trainer(initial_cloud(ds, config), ds.cameras, load_images(ds.cameras), config, device=dev)
        losses[dev] = [trainer.train_step()["loss"] for _ in range(6)]
        if dev == "cuda":
            assert all(p.is_cuda for p in trainer.params.values()) and trainer.exposure.is_cuda
            assert all(t.is_cuda for st in trainer.optimizer.state.values() for t in st.values()
                       if isinstance(t, torch.Tensor) and t.dim() > 0)
    assert max(abs(a - b) for a, b in zip(losses["cpu"], losses["cuda"])) < 1e-3 * max(losses["cpu"])
