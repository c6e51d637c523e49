"""Planar-based Gaussian training (paper §4.1.1): 3DGS with PGSR's flattening and depth-normal losses.

Restoration needs Gaussians lying flat on the surfaces: screened Poisson uses
their centres and shortest-axis normals, TSDF fusion their unbiased depth. So
on top of the 3DGS photometric loss we penalise the smallest scale
(λ_flat·‖min(s)‖₁) and tie the rendered normal map to the normals of the
unbiased depth map (PGSR's single-view term, down-weighted at image edges), and
learn a per-image affine exposure so lighting changes do not bend geometry.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import torch

from .. import log
from ..cameras import Camera, scene_extent
from ..devices import to_device
from ..errors import UserError
from ..gaussians import GaussianCloud
from ..io.dataset import Dataset
from ..render.helpers import camera_tensors, render_planar, render_sh, sh_colors
from ..render.losses import photometric_loss, psnr, ssim
from ..render.rasterize import rasterize
from ..runtime import adam
from ..workspace import PrepareFiles
from .config import PrepareConfig
from .densify import DensifyStrategy
from .init import cloud_from_points, random_points_in_frusta
from .triangulate import cached_triangulation

_PARAM_NAMES = ("means", "quats", "log_scales", "opacity_logits", "sh_dc", "sh_rest")
PHASES = ("render", "losses", "backward", "densify", "optimizer")


def initial_cloud(dataset: Dataset, config: PrepareConfig, workspace: Path | None = None) -> GaussianCloud:
    """The Gaussians training starts from; triangulated points are cached in the ``workspace`` folder.

    A posed capture without points gets triangulated ones under the default
    'points': they are the SfM points COLMAP would have given it, and random
    init trains far slower and worse (fox, 100 steps: 14.6 dB).
    """
    init = config.init
    if init == "points" and dataset.points is None:
        log.info(f"{dataset.root}: the dataset has no point cloud, so prepare triangulates one from its posed images "
                 "(--init random skips this)")
        init = "triangulate"
    if init == "points":
        return cloud_from_points(dataset.points, dataset.point_colors, config.sh_degree, flat=config.planar)
    if init == "triangulate":
        if workspace is None:
            raise UserError("--init triangulate needs a workspace folder to cache the points in")
        files = PrepareFiles(Path(workspace))
        points, colors = cached_triangulation(dataset, files.triangulated_ply, files.colmap, config.triangulate,
                                              config.seed)
        return cloud_from_points(points, colors, config.sh_degree, flat=config.planar)
    if config.init == "random":
        pts = random_points_in_frusta(dataset.cameras, config.random_init_count, config.seed)
        rng = np.random.default_rng(config.seed)
        return cloud_from_points(pts, rng.uniform(0, 255, (len(pts), 3)), config.sh_degree)
    raise UserError(f"--init must be 'points', 'triangulate' or 'random', got '{config.init}'")


def depth_normals(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Camera-frame normals ``[H, W, 3]`` of the surface given by a depth map ``[H, W, 1]``.

    Back-projects every pixel centre and crosses the central differences to its
    neighbours; the sign faces the camera, as the rendered normals do. Border
    pixels get zero normals.
    """
    h, w = depth.shape[:2]
    v, u = torch.meshgrid(torch.arange(h, device=depth.device), torch.arange(w, device=depth.device), indexing="ij")
    pix = torch.stack([u + 0.5, v + 0.5, torch.ones_like(u, dtype=torch.float32)], -1).float()
    points = (pix @ torch.linalg.inv(K).T) * depth
    dx = points[1:-1, 2:] - points[1:-1, :-2]
    dy = points[2:, 1:-1] - points[:-2, 1:-1]
    n = torch.nn.functional.normalize(torch.cross(dy, dx, dim=-1), dim=-1)
    return torch.nn.functional.pad(n.permute(2, 0, 1), (1, 1, 1, 1)).permute(1, 2, 0)


def edge_weight(image: torch.Tensor) -> torch.Tensor:
    """PGSR's (1 − ∇I)² weight ``[H, W]``: trust the depth-normal term away from image edges."""
    gray = image.mean(-1)
    gx = torch.zeros_like(gray)
    gy = torch.zeros_like(gray)
    gx[:, 1:-1] = (gray[:, 2:] - gray[:, :-2]).abs() / 2
    gy[1:-1] = (gray[2:] - gray[:-2]).abs() / 2
    grad = (gx + gy).clamp(0, 1)
    grad = grad / grad.max().clamp_min(1e-8)
    return (1 - grad) ** 2


def hold_exposure_gauge(exposure: torch.Tensor) -> None:
    """Shift the per-view exposures ``[V, 3, 4]`` so that their mean is the identity, in place.

    A brightness common to every photo can sit in the Gaussians' colours or in every view's exposure
    alike; the per-view regulariser barely tells the two apart (a 25 % gain costs 0.002), so the
    colours drifted and the held-out views, rendered without exposure, came out dark (bonsai: a
    global affine fit of the renders to the photos gained 1.1 dB). With the mean pinned, only how a
    view differs from the others stays in its exposure; the common part is the scene's colour.
    """
    exposure -= exposure.mean(0, keepdim=True) - torch.eye(3, 4, dtype=exposure.dtype, device=exposure.device)


class _PhaseClock:
    """Adds the time since the last lap to ``totals[phase]``."""

    def __init__(self, totals: dict):
        self.totals = totals
        self.t = time.perf_counter()

    def lap(self, phase: str) -> None:
        now = time.perf_counter()
        self.totals[phase] += now - self.t
        self.t = now


class Trainer:
    """Owns the parameters, optimisers, densification state and schedule of one prepare run.

    Everything a step touches lives on ``device`` (default: the cloud's): the parameters and their Adam state,
    the exposures, the densification statistics, the training images. The view order's generator stays on the
    host, where the order is read.
    """

    def __init__(self, cloud: GaussianCloud, cameras: list[Camera], images: list[torch.Tensor],
                 config: PrepareConfig, densify: bool = True, device: torch.device | str | None = None):
        config = self.config = config.with_dataset_defaults({})  # as given once prepare() filled them
        self.device = dev = cloud.means.device if device is None else torch.device(device)
        self.cameras = cameras
        self.images = [to_device(im, dev) for im in images]
        self.extent = scene_extent(cameras)
        sh = cloud.sh
        self.params = {
            "means": cloud.means, "quats": cloud.quats, "log_scales": cloud.log_scales,
            "opacity_logits": cloud.opacity_logits, "sh_dc": sh[:, :1], "sh_rest": sh[:, 1:],
        }
        self.params = {k: torch.nn.Parameter(v.detach().to(dev, torch.float32).clone().contiguous())
                       for k, v in self.params.items()}
        lrs = {"means": config.lr_means * self.extent, "quats": config.lr_quats, "log_scales": config.lr_scales,
               "opacity_logits": config.lr_opacity, "sh_dc": config.lr_sh_dc, "sh_rest": config.lr_sh_rest}
        self.optimizer = adam([{"params": [self.params[k]], "name": k, "lr": lrs[k]} for k in _PARAM_NAMES], eps=1e-15)
        self.identity_exposure = torch.eye(3, 4, device=dev)
        self.exposure = torch.nn.Parameter(self.identity_exposure.repeat(len(cameras), 1, 1))
        self.exposure_opt = adam([{"params": [self.exposure]}], lr=config.lr_exposure)
        self.densify_config = config.densify.for_iterations(config.iterations)
        centre = np.stack([c.center for c in cameras]).mean(0)
        self.strategy = DensifyStrategy(self.densify_config, self.extent, config.seed, centre) if densify else None
        self.densify_state = self.strategy.init_state(cloud.means.shape[0], dev) if densify else None
        self.generator = torch.Generator().manual_seed(config.seed)
        self.order: list[int] = []
        self.step = 0
        self.background = torch.tensor(config.background, dtype=torch.float32, device=dev)
        self.phase_s = {phase: 0.0 for phase in PHASES}
        """Seconds spent in each phase of train_step so far (benchmarks/bench_prepare.py splits a step with it)."""

    @property
    def sh_degree(self) -> int:
        every = self.config.sh_up_every or max(1, min(1000, self.config.iterations // 6))
        return min(self.config.sh_degree, self.step // every)

    def cloud(self) -> GaussianCloud:
        p = {k: v.detach() for k, v in self.params.items()}
        return GaussianCloud(p["means"], p["quats"], p["log_scales"], p["opacity_logits"],
                             torch.cat([p["sh_dc"], p["sh_rest"]], 1))

    def render(self, camera: Camera, degree: int | None = None, planar: bool = True):
        """The training render of ``camera``: :func:`render_planar`'s maps, or with ``planar`` False (before the
        depth-normal loss starts) colours alone as ``(image, meta)``, which rasterizes 3 channels instead of 7."""
        p = self.params
        viewmat = camera_tensors(camera)[0]
        colors = sh_colors(p["means"], p["sh_dc"], p["sh_rest"], viewmat, degree)
        scales, opacities = torch.exp(p["log_scales"]), torch.sigmoid(p["opacity_logits"])
        if planar:
            return render_planar(p["means"], p["quats"], scales, opacities, colors, camera, self.background)
        _, K, width, height = camera_tensors(camera)
        image, _, meta = rasterize(p["means"], p["quats"], scales, opacities, colors, viewmat, K, width, height,
                                   self.background)
        return image, meta

    def _lr_schedule(self) -> None:
        c = self.config
        t = min(1.0, self.step / max(1, c.iterations))
        lr = math.exp((1 - t) * math.log(c.lr_means * self.extent) + t * math.log(c.lr_means_final * self.extent))
        for g in self.optimizer.param_groups:
            if g["name"] == "means":
                g["lr"] = lr

    def next_view(self) -> int:
        if not self.order:
            self.order = torch.randperm(len(self.cameras), generator=self.generator).tolist()
        return self.order.pop()

    def train_step(self) -> dict:
        """One optimisation step on one view; returns its loss terms."""
        c = self.config
        self.step += 1
        self._lr_schedule()
        i = self.next_view()
        cam, target = self.cameras[i], self.images[i]
        clock = _PhaseClock(self.phase_s)
        normal_loss = c.planar and self.step >= int(c.normal_from_fraction * c.iterations)
        out = self.render(cam, self.sh_degree, planar=normal_loss)
        image, meta = (out.image, out.meta) if normal_loss else out
        clock.lap("render")
        if c.exposure:
            a = self.exposure[i]
            image = image @ a[:, :3].T + a[:, 3]
        loss = photometric_loss(image, target, c.lambda_dssim)
        terms = {"photo": float(loss.detach())}
        if c.exposure:
            reg = c.lambda_exposure * ((self.exposure[i] - self.identity_exposure) ** 2).sum()
            loss = loss + reg
        if c.planar and self.step >= c.flat_from:
            flat = c.lambda_flat * torch.exp(self.params["log_scales"]).min(dim=-1).values.mean()
            loss = loss + flat
            terms["flat"] = float(flat.detach())
        if normal_loss:
            K = to_device(torch.as_tensor(cam.K, dtype=torch.float32), self.device)
            n_depth = depth_normals(out.depth, K)
            n_render = torch.nn.functional.normalize(out.normal, dim=-1)
            valid = (out.depth[..., 0] > 0) & (n_depth.abs().sum(-1) > 0)
            w = edge_weight(target) * valid
            normal = c.lambda_normal * (w * (n_depth - n_render).abs().sum(-1)).sum() / valid.sum().clamp_min(1)
            loss = loss + normal
            terms["normal"] = float(normal.detach())
        clock.lap("losses")
        loss.backward()
        clock.lap("backward")
        if self.strategy is not None:
            means2d = meta["means2d"]
            grad = means2d.grad if means2d.grad is not None else torch.zeros_like(means2d)
            self.densify_state = self.strategy.step_post_backward(
                self.params, self.optimizer, self.densify_state, self.step, grad, meta["radii"], cam.width,
                cam.height)
        clock.lap("densify")
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)
        if c.exposure:
            self.exposure_opt.step()
            self.exposure_opt.zero_grad(set_to_none=True)
            with torch.no_grad():  # the gauge: see hold_exposure_gauge
                hold_exposure_gauge(self.exposure)
        with torch.no_grad():
            self.params["quats"].div_(self.params["quats"].norm(dim=-1, keepdim=True).clamp_min(1e-12))
        clock.lap("optimizer")
        terms["psnr"] = psnr(image.detach().clamp(0, 1), target)
        terms["loss"] = float(loss.detach())
        return terms

    def state_dict(self) -> dict:
        return {
            "step": self.step, "params": {k: v.detach() for k, v in self.params.items()},
            "optimizer": self.optimizer.state_dict(), "exposure": self.exposure.detach(),
            "exposure_opt": self.exposure_opt.state_dict(), "densify_state": self.densify_state,
            "generator": self.generator.get_state(), "order": list(self.order),
            "split_generator": self.strategy.generator.get_state() if self.strategy else None,
        }

    def load_state_dict(self, state: dict) -> None:
        self.step = state["step"]
        self.params = {k: torch.nn.Parameter(v.to(self.device).clone()) for k, v in state["params"].items()}
        for g in self.optimizer.param_groups:
            g["params"] = [self.params[g["name"]]]
        self.optimizer.load_state_dict(state["optimizer"])
        with torch.no_grad():
            self.exposure.copy_(state["exposure"])
        self.exposure_opt.load_state_dict(state["exposure_opt"])
        self.densify_state = state["densify_state"]
        if self.densify_state is not None:
            self.densify_state = {k: v.to(self.device) if isinstance(v, torch.Tensor) else v
                                  for k, v in self.densify_state.items()}
        self.generator.set_state(state["generator"])
        self.order = list(state["order"])
        if self.strategy is not None and state["split_generator"] is not None:
            self.strategy.generator.set_state(state["split_generator"])


@torch.no_grad()
def evaluate(cloud: GaussianCloud, cameras: list[Camera], images: list[torch.Tensor], background: torch.Tensor) -> dict:
    """Mean PSNR/SSIM of plain renders (no exposure transform) against ``images``, on the cloud's device."""
    if not cameras:
        return {"psnr": None, "ssim": None, "views": 0}
    ps, ss = [], []
    background = None if background is None else to_device(background, cloud.device)
    for cam, target in zip(cameras, images):
        img = render_sh(cloud.means, cloud.quats, cloud.scales, cloud.opacities, cloud.sh, cam,
                        background=background)[0].clamp(0, 1)
        target = to_device(target, img.device)
        ps.append(psnr(img, target))
        ss.append(float(ssim(img, target)))
    return {"psnr": float(np.mean(ps)), "ssim": float(np.mean(ss)), "views": len(cameras)}


def run_training(trainer: Trainer, description: str = "prepare") -> dict:
    """Run the remaining steps with a progress bar (the caller decides what an interrupt saves)."""
    c = trainer.config
    t0 = time.time()
    with log.Bar(c.iterations, description, completed=trainer.step) as bar:
        while trainer.step < c.iterations:
            terms = trainer.train_step()
            if trainer.step % 10 == 0 or trainer.step == c.iterations:
                bar.update(10 if trainer.step % 10 == 0 else trainer.step % 10,
                           info=f"loss {terms['loss']:.4f}  PSNR {terms['psnr']:.2f}  "
                           f"N {trainer.params['means'].shape[0]}")
    return {"train_s": time.time() - t0}
