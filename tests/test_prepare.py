"""The prepare stage end to end on the analytic checker plane (tests/synthetic.py)."""
import json

import numpy as np
import pytest
import torch

from decoupled_gaussian import log
from decoupled_gaussian.errors import UserError
from decoupled_gaussian.io.ply import read_ply
from decoupled_gaussian.prepare import train as train_mod
from decoupled_gaussian.prepare.config import PrepareConfig
from decoupled_gaussian.prepare.densify import DensifyConfig
from decoupled_gaussian.prepare.stage import import_ply, prepare
from decoupled_gaussian.render.helpers import render_planar
from decoupled_gaussian.workspace import Workspace
from synthetic import plane_dataset, plane_depth


@pytest.fixture(scope="module")
def plane(tmp_path_factory):
    log.set_quiet(True)
    return plane_dataset(tmp_path_factory.mktemp("plane"), res=64, noise=0.03)


def depth_error(ws_path) -> float:
    """Median |unbiased depth − analytic plane depth| over the plane's pixels in every view."""
    ws = Workspace(ws_path)
    cloud = read_ply(ws.prepare.scene_ply)
    ds, _ = ws.dataset()
    errs = []
    for cam in ds.cameras:
        with torch.no_grad():
            out = render_planar(cloud.means, cloud.quats, cloud.scales, cloud.opacities, torch.zeros(len(cloud), 1),
                                cam)
        gt = plane_depth(cam)
        ok = np.isfinite(gt)
        errs.append(np.abs(out.depth[..., 0].numpy()[ok] - gt[ok]))
    return float(np.median(np.concatenate(errs)))


def tiny_config(**kw) -> PrepareConfig:
    return PrepareConfig(iterations=300, densify=DensifyConfig(max_gaussians=3000), **kw)


def test_training_raises_psnr_and_depth_regulariser_helps(plane, tmp_path):
    res = prepare(plane, tmp_path / "planar", tiny_config())
    m = res.metrics
    assert m["heldout_psnr"] >= m["init_heldout_psnr"] + 8.0
    assert m["flat_fraction"] >= 0.9
    report = json.loads((tmp_path / "planar" / "report.json").read_text())
    assert report["stages"][-1]["stage"] == "prepare" and report["stages"][-1]["config"]["iterations"] == 300
    cloud = read_ply(res.scene_ply)
    assert "normals" in cloud.extras
    # normals of the plane's Gaussians face the cameras (all above z = 0)
    assert float((cloud.extras["normals"][:, 2] > 0.5).float().mean()) > 0.8

    prepare(plane, tmp_path / "no_reg", tiny_config(lambda_normal=0.0))
    assert depth_error(tmp_path / "planar") < depth_error(tmp_path / "no_reg")


def test_interrupt_saves_checkpoint_and_resume_matches(plane, tmp_path, monkeypatch):
    cfg = PrepareConfig(iterations=30, resolution_scale=0.5)
    straight = read_ply(prepare(plane, tmp_path / "straight", cfg).scene_ply)

    real_step = train_mod.Trainer.train_step

    def interrupting(self):
        if self.step == 12:
            raise KeyboardInterrupt
        return real_step(self)

    monkeypatch.setattr(train_mod.Trainer, "train_step", interrupting)
    with pytest.raises(KeyboardInterrupt):
        prepare(plane, tmp_path / "resumed", PrepareConfig(iterations=30, resolution_scale=0.5))
    assert (tmp_path / "resumed" / "prepare" / "checkpoint.pt").exists()
    monkeypatch.setattr(train_mod.Trainer, "train_step", real_step)
    resumed = read_ply(prepare(plane, tmp_path / "resumed", PrepareConfig(iterations=30, resolution_scale=0.5),
                               resume=True).scene_ply)
    assert not (tmp_path / "resumed" / "prepare" / "checkpoint.pt").exists()
    assert len(resumed) == len(straight)
    torch.testing.assert_close(resumed.means, straight.means)


def test_import_ply_sets_up_a_workspace(plane, tmp_path):
    src = prepare(plane, tmp_path / "src", PrepareConfig(iterations=5, resolution_scale=0.5)).scene_ply
    res = import_ply(src, plane, tmp_path / "imported", PrepareConfig(resolution_scale=0.5), flatten_iterations=5)
    assert read_ply(res.scene_ply).means.shape == read_ply(src).means.shape
    assert json.loads((tmp_path / "imported" / "report.json").read_text())["stages"][-1]["stage"] == "import-ply"


def test_bad_inputs_are_user_errors(plane, tmp_path):
    with pytest.raises(UserError, match="resolution-scale"):
        prepare(plane, tmp_path / "w", PrepareConfig(resolution_scale=2.0))
    with pytest.raises(UserError, match="unknown key"):
        PrepareConfig.from_json({"iterations": 3, "lamda_flat": 1})
    with pytest.raises(UserError, match="checkpoint"):
        prepare(plane, tmp_path / "w2", PrepareConfig(iterations=3), resume=True)
