import json
import subprocess
import sys

import pytest

from decoupled_gaussian.cli import build_parser, main
from decoupled_gaussian.io.atomic import atomic_write
from decoupled_gaussian.workspace import Workspace


def test_every_subcommand_has_help_with_an_example(capsys):
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert {"info", "demo", "run", "prepare", "segment", "decouple", "simulate", "make-scene"} <= set(sub.choices)
    for name, p in sub.choices.items():
        text = p.format_help()
        assert "example" in text, name
        assert p.description, name



def test_help_loads_no_numerical_library():
    """dgs --help and dgs STAGE --help build every parser; they must not pay for torch, Warp, SciPy or Open3D
    (seconds), so a stage's heavy modules load only when it runs. A fresh interpreter sees what they import."""
    code = ("import sys\n"
            "from decoupled_gaussian.cli import build_parser\n"
            "sub = next(a for a in build_parser()._actions if a.dest == 'command')\n"
            "for p in sub.choices.values():\n"
            "    p.format_help()\n"
            "print(' '.join(m for m in ('torch', 'warp', 'scipy', 'open3d', 'cv2') if m in sys.modules))\n")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split() == []

def test_user_error_is_one_line_exit_2(tmp_path, capsys):
    assert main(["--quiet", "info", str(tmp_path / "missing.ply")]) == 2
    err = capsys.readouterr().err.strip()
    assert "missing.ply" in err and len(err.splitlines()) == 1


def test_user_errors_and_warnings_print_brackets_as_written(tmp_path, capsys):
    from decoupled_gaussian import log

    odd = tmp_path / "scan[/x]" / "[view]" / "missing.ply"
    assert main(["--quiet", "info", str(odd)]) == 2
    assert str(odd) in capsys.readouterr().err  # rich markup would crash on [/x] and swallow [view]
    log.warn("pip install 'decoupled-gaussian[view]'")
    assert "decoupled-gaussian[view]" in capsys.readouterr().err
    quiet = log.is_quiet()
    log.set_quiet(False)
    try:
        log.info(f"wrote {odd}")  # progress messages too: a workspace under scan[/x] once raised MarkupError here
        log.info(f"segment: reusing {odd}", "dim")
    finally:
        log.set_quiet(quiet)
    err = capsys.readouterr().err
    assert f"wrote {odd}" in err and f"segment: reusing {odd}" in err


def test_atomic_write_keeps_old_file_on_failure(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_write(target, "w") as f:
            f.write("half")
            raise RuntimeError("crash mid-write")
    assert target.read_text() == "old"
    assert list(tmp_path.iterdir()) == [target]  # no temp file left behind


def test_report_appends_stages(tmp_path):
    ws = Workspace(tmp_path / "ws")
    ws.append_report("prepare", {"iterations": 3}, {"total_s": 1.5}, {"psnr": 30.0})
    ws.append_report("segment", {}, {}, {})
    report = json.loads(ws.report_path.read_text())
    assert [s["stage"] for s in report["stages"]] == ["prepare", "segment"]
    assert report["stages"][0]["metrics"]["psnr"] == 30.0



def _cloud(n: int, extras: dict | None = None):
    import torch

    from decoupled_gaussian.gaussians import GaussianCloud

    g = torch.Generator().manual_seed(n)
    return GaussianCloud(torch.randn(n, 3, generator=g), torch.randn(n, 4, generator=g),
                         torch.randn(n, 3, generator=g), torch.randn(n, generator=g), torch.randn(n, 1, 3, generator=g),
                         extras or {})


def test_restored_clouds_read_back_with_their_interior_points(tmp_path):
    """G_O's interior Gaussians are its interior points (the .npy beside it is not added twice); without the flag
    the .npy's points are; a missing output names the stage to run."""
    import numpy as np
    import torch

    from decoupled_gaussian.errors import UserError
    from decoupled_gaussian.io.ply import write_ply

    files = Workspace(tmp_path).restore
    with pytest.raises(UserError, match="run dgs decouple"):
        files.read()
    files.dir.mkdir()
    obj, scene = _cloud(5, {"interior": torch.tensor([0, 0, 1, 1, 0], dtype=torch.float32)}), _cloud(7)
    write_ply(files.object_ply, obj)
    write_ply(files.scene_ply, scene)
    np.save(files.interior, np.ones((2, 3), np.float32))
    flagged = files.read()
    assert flagged.interior is None and "interior" not in flagged.object.extras
    assert torch.allclose(flagged.object.means, obj.means) and torch.allclose(flagged.scene.means, scene.means)
    write_ply(files.object_ply, _cloud(5))
    assert torch.equal(files.read().interior, torch.ones(2, 3))
    files.interior.unlink()
    assert files.read().interior is None  # --no-dense: the Gaussians alone

def test_workspace_paths_are_the_layout_existing_workspaces_have(tmp_path):
    """Renaming a file here would orphan every workspace already on disk, so the layout is spelled out once more."""
    ws = Workspace(tmp_path)
    seg, res, sim = ws.segment, ws.restore, ws.simulate
    layout = [
        (ws.report_path, "report.json"), (ws.prepare.info, "workspace.json"),
        (ws.prepare.scene_ply, "gaussians/scene.ply"), (ws.prepare.triangulated_ply, "gaussians/triangulated.ply"),
        (ws.prepare.colmap, "prepare/colmap"), (ws.prepare.checkpoint, "prepare/checkpoint.pt"),
        (seg.features_ply, "segment/features.ply"), (seg.object_ply, "segment/object.ply"),
        (seg.scene_ply, "segment/scene.ply"), (seg.head, "segment/head.json"), (seg.masks, "segment/masks"),
        (seg.click_masks, "segment/click_masks"), (seg.support_json, "segment/support.json"),
        (seg.contact_sheet, "segment/contact_sheet.png"),
        (res.object_ply, "restore/object.ply"), (res.interior, "restore/object_interior.npy"),
        (res.scene_ply, "restore/scene.ply"), (res.patch_ply, "restore/patch.ply"),
        (res.proxy_points_ply, "restore/proxy_points.ply"), (res.scene_poisson_ply, "restore/scene_poisson.ply"),
        (res.object_poisson_ply, "restore/object_poisson.ply"), (res.scene_patch_ply, "restore/scene_patch.ply"),
        (sim.video, "simulate/simulation.mp4"), (sim.contact_sheet, "simulate/contact_sheet.png"),
        (sim.summary, "simulate/simulation.json"), (sim.frame_ply(3), "simulate/frames/frame_0003.ply"),
        (sim.config, "simulate/sim.json"), (ws.view.config, "view/sim.json"),
        (ws.view.simulate.frame_ply(12), "view/simulate/frames/frame_0012.ply"),
    ]
    assert [p.relative_to(tmp_path).as_posix() for p, _ in layout] == [name for _, name in layout]


def test_cuda_device_without_cuda_is_a_user_error(tmp_path, capsys):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    assert main(["segment", str(tmp_path), "--click", "0:1,1", "--device", "cuda"]) == 2
    err = capsys.readouterr().err
    assert "--device cuda" in err and "Traceback" not in err


def test_atomic_write_gives_the_usual_permissions(tmp_path):
    """mkstemp's 0600 must not leak into outputs: others can read report.json like any file made with open()."""
    import os

    with atomic_write(tmp_path / "a.json", "w") as f:
        f.write("{}")
    with open(tmp_path / "b.json", "w") as f:
        f.write("{}")
    assert os.stat(tmp_path / "a.json").st_mode & 0o777 == os.stat(tmp_path / "b.json").st_mode & 0o777
