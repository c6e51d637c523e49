"""One --device through every command and stage (issue 23), checked on the CPU.

Without a GPU these check what the CPU can: every computing command takes the flag and hands it to its stage, a
bad or absent device is one line, each stage runs with the device passed explicitly, and the hot modules move
nothing to the host beyond the places ``decoupled_gaussian/devices.py`` lists. tests/test_render_cuda.py and
scripts/gpu_check.sh run the CUDA side.
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import torch

import decoupled_gaussian
from decoupled_gaussian import demo
from decoupled_gaussian.cli import build_parser, main
from decoupled_gaussian.devices import parse_device
from decoupled_gaussian.errors import UserError

PACKAGE = Path(decoupled_gaussian.__file__).parent

HOT = ["render/autograd.py", "render/helpers.py", "render/kernels.py", "render/losses.py", "render/rasterize.py",
       "render/gsplat_backend.py", "warp_interop.py", "prepare/train.py", "prepare/densify.py", "densify_ops.py",
       "simulate/solver.py", "simulate/kinematics.py", "simulate/materials.py", "segment/features.py",
       "restore/texture.py", "restore/object.py", "runtime.py", "sh.py", "gaussians.py"]
"""The modules whose code runs every step of a loop: training, carving and texture steps, substeps, renders."""

HOST = re.compile(r"\.cpu\(\)|\.numpy\(\)|\.item\(\)|\.tolist\(\)|torch\.device\(\s*[\"']cpu[\"']\s*\)")

ALLOWED = {
    ("render/rasterize.py", "v = viewmat.detach().double().cpu().tolist()"): "camera constants, host tensors",
    ("render/rasterize.py", "k = K.detach().double().cpu().tolist()"): "camera constants, host tensors",
    ("render/helpers.py", "centre = tuple(float(v) for v in camera_center(viewmat.detach().double().cpu()))"):
        "camera constants, host tensors",
    ("prepare/train.py", "self.order = torch.randperm(len(self.cameras), generator=self.generator).tolist()"):
        "the view order, drawn on the host",
    ("simulate/solver.py", "for oid in torch.unique(self.obj).tolist():"): "object masses, once at set-up",
    ("simulate/solver.py", "code, first = self.status.tolist()  # the one read back of these substeps"):
        "the error check, once a frame",
    ("segment/features.py", 'return {"weight": self.weight.tolist(), "bias": self.bias.tolist()}'):
        "the head written to JSON",
    ("segment/features.py", "pts = means.detach().cpu().numpy().astype(np.float64)"): "SciPy cKDTree, once",
    ("restore/object.py", "points = means.detach().cpu().double().numpy()"): "camera projection, once",
    ("restore/object.py",
     "grown = (F.max_pool2d(mask.float()[None, None], 2 * tolerance + 1, 1, tolerance)[0, 0] > 0).cpu().numpy()"):
        "the masks' hull, once a view",
}
"""(module, line): why it may read the host. Each is also listed by kind in devices.py."""


def test_hot_modules_move_nothing_to_the_host_but_the_listed_places():
    found = set()
    for name in HOT:
        for line in (PACKAGE / name).read_text().splitlines():
            if HOST.search(line):
                found.add((name, line.strip()))
    assert found - ALLOWED.keys() == set(), "a host copy in a hot module: remove it, or list it here and in devices.py"
    assert ALLOWED.keys() - found == set(), "an allowed host copy is gone: drop it from ALLOWED"


def test_the_lint_sees_a_host_copy():
    assert HOST.search("x = t.cpu()") and HOST.search("torch.device('cpu')") and HOST.search("a.numpy()")
    assert not HOST.search("x = t.to(device)")


COMMANDS = {
    "prepare": ["prepare", "ds", "ws"], "import-ply": ["import-ply", "a.ply", "ds", "ws"],
    "segment": ["segment", "ws", "--click", "0:1,1"], "decouple": ["decouple", "ws"],
    "simulate": ["simulate", "ws", "--config", "c.json"], "view": ["view", "ws"], "demo": ["demo"],
    "run": ["run", "ds", "out", "--click", "0:1,1"], "bench run": ["bench", "run", "suite.json", "out"],
}


@pytest.mark.parametrize("command", COMMANDS)
def test_every_computing_command_takes_a_device(command):
    parser = build_parser()
    assert parser.parse_args(COMMANDS[command]).device == "cpu"
    assert parser.parse_args(COMMANDS[command] + ["--device", "cuda:1"]).device == "cuda:1"


@pytest.mark.parametrize("device, message", [("gpu", "expected cpu, cuda or cuda:N"), ("cuda:x", "expected cpu"),
                                             ("cuda:64", "cuda:64")])
def test_a_device_that_is_not_there_is_one_line(tmp_path, capsys, device, message):
    assert main(["prepare", str(tmp_path / "nothing"), str(tmp_path / "ws"), "--device", device]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "ws").exists()  # refused before anything ran


def test_parse_device():
    assert parse_device("cpu") == torch.device("cpu") and parse_device(None) == torch.device("cpu")
    if not torch.cuda.is_available():
        with pytest.raises(UserError, match="no CUDA device"):
            parse_device("cuda")


def _spy(calls: dict, name: str, done: Path | None = None):
    def run(*args, **kwargs):
        calls[name] = kwargs.get("device")
        if done is not None:
            done.parent.mkdir(parents=True, exist_ok=True)
            done.touch()
            return None
        raise UserError(f"{name} reached")
    return run


def test_the_commands_hand_their_device_to_the_stage(tmp_path, monkeypatch, capsys):
    """The CLI to the stage functions: each records the device it was given and stops the command."""
    from decoupled_gaussian.bench import runner
    from decoupled_gaussian.prepare import stage as prepare_stage

    calls: dict = {}
    monkeypatch.setattr(prepare_stage, "prepare", _spy(calls, "prepare"))
    monkeypatch.setattr(prepare_stage, "import_ply", _spy(calls, "import-ply"))
    monkeypatch.setattr(demo, "run_demo", lambda *a, **k: _spy(calls, "demo")(device=a[4]))
    monkeypatch.setattr(runner, "run_suite", lambda *a, **k: _spy(calls, "bench")(device=a[7]))
    config = tmp_path / "prepare.json"
    config.write_text("{}")
    assert main(["prepare", str(tmp_path), str(tmp_path / "ws"), "--config", str(config), "--device", "cpu"]) == 2
    assert main(["import-ply", "a.ply", str(tmp_path), str(tmp_path / "ws"), "--config", str(config),
                 "--device", "cpu"]) == 2
    assert main(["demo", str(tmp_path / "demo"), "--device", "cpu"]) == 2
    assert main(["bench", "run", "suite.json", str(tmp_path / "b"), "--no-lpips", "--device", "cpu"]) == 2
    assert calls == {"prepare": "cpu", "import-ply": "cpu", "demo": "cpu", "bench": "cpu"}


def test_the_pipeline_hands_its_device_to_every_stage(tmp_path, monkeypatch):
    """``dgs run``/``dgs demo``'s pipeline gives each stage the one device (the stages are recorded, not run)."""
    from decoupled_gaussian.workspace import Workspace

    ws = Workspace(tmp_path / "ws", writable=True)
    calls: dict = {}
    monkeypatch.setattr(demo, "prepare", _spy(calls, "prepare", ws.prepare.scene_ply))
    monkeypatch.setattr(demo, "segment", _spy(calls, "segment", ws.segment.object_ply))
    monkeypatch.setattr(demo, "decouple_workspace", _spy(calls, "decouple", ws.restore.object_ply))
    monkeypatch.setattr(demo, "simulate_stage", _spy(calls, "simulate", ws.simulate.summary))
    sim = {"material": "jelly", "E": 2e4, "nu": 0.3, "density": 200, "n_grid": 16, "substep_dt": 1e-3,
           "frame_dt": 0.01, "frame_num": 1}
    demo.run_pipeline(tmp_path / "data", ws.root, demo.RunSize.tiny(), demo.StageTimer(), lambda w: ([], []),
                      sim_config=sim, device="cpu")
    assert calls == {"prepare": "cpu", "segment": "cpu", "decouple": "cpu", "simulate": "cpu"}


CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device (scripts/gpu_check.sh)")


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=CUDA)])
def test_each_stage_runs_with_the_device_passed_explicitly(tmp_path, device):
    """prepare, segment, decouple and simulate on the tests' tiny scenes, each given the device explicitly."""
    from decoupled_gaussian import log
    from decoupled_gaussian.io.ply import read_ply, write_ply
    from decoupled_gaussian.prepare.config import PrepareConfig
    from decoupled_gaussian.prepare.stage import prepare
    from decoupled_gaussian.restore.stage import decouple_workspace
    from decoupled_gaussian.segment.config import SegmentConfig
    from decoupled_gaussian.segment.masks import MaskDir
    from decoupled_gaussian.segment.select import Click
    from decoupled_gaussian.segment.stage import segment
    from decoupled_gaussian.simulate.config import parse_config
    from decoupled_gaussian.simulate.stage import simulate_stage
    from decoupled_gaussian.simulate.video import RenderOptions
    from synthetic_objects import click_on_object, object_scene
    from synthetic_restore import ball_on_plane, write_workspace
    from test_restore_stage import TINY
    from test_simulate_stage import base_config, cloud_at, lattice

    log.set_quiet(True)
    scene = object_scene(tmp_path / "objects", n_views=4, res=32, sphere_points=200)
    result = prepare(scene.dataset, tmp_path / "prepared", PrepareConfig(iterations=4, test_every=4, init="random",
                                                                             random_init_count=500), device=device)
    assert len(read_ply(result.scene_ply)) > 0 and result.metrics["heldout_views"] == 1

    x, y = click_on_object(scene.cameras[0])
    seg = segment(scene.workspace, MaskDir(scene.dataset / "masks"), SegmentConfig(feature_iterations=4),
                  [Click(0, x, y)], device=device)
    assert 0 < int(seg.selection.mask.sum()) < len(scene.cloud)

    ws = write_workspace(tmp_path / "restore", ball_on_plane(views=4, res=32))
    out = decouple_workspace(ws, TINY, test_every=0, device=device)
    assert len(out.result.object) > 0
    entry = json.loads((ws / "report.json").read_text())["stages"][-1]
    assert entry["stage"] == "decouple" and entry["config"]["device"] == device

    write_ply(tmp_path / "obj.ply", cloud_at(lattice((-0.1, 0.0, -0.1), (0.1, 0.2, 0.1), 0.05), seed=1))
    res = simulate_stage(parse_config(base_config(frame_num=1)), out=tmp_path / "sim", objects=[tmp_path / "obj.ply"],
                         render=RenderOptions(width=16, height=16), device=device)
    assert res.video.exists() and res.n_frames == 2


def test_gsplat_backend_is_one_line_without_gsplat():
    try:
        import gsplat  # noqa: F401
        pytest.skip("gsplat is installed here: tests/test_render_cuda.py compares it")
    except ImportError:
        pass
    from decoupled_gaussian.render import rasterize

    n = 4
    K = torch.tensor([[20.0, 0, 8], [0, 20.0, 8], [0, 0, 1]])
    args = (torch.rand(n, 3) + torch.tensor([0, 0, 2.0]), torch.tensor([[1.0, 0, 0, 0]] * n), torch.full((n, 3), 0.1),
            torch.full((n,), 0.5), torch.rand(n, 3), torch.eye(4), K, 16, 16)
    with pytest.raises(UserError, match="needs the gsplat package") as e:
        rasterize(*args, backend="gsplat")
    assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="backend 'tiles'"):
        rasterize(*args, backend="tiles")
    image, alpha, meta = rasterize(*args, backend="warp")
    assert image.shape == (16, 16, 3) and float(alpha.max()) > 0
