"""`dgs demo` end to end at a tiny size: every stage runs and every output exists."""
import json
import shutil
from dataclasses import asdict

import imageio.v2 as imageio

from decoupled_gaussian.cli import main
from decoupled_gaussian.presets import SCENE_ONLY, RunSize


def test_tiny_demo_writes_every_output_and_reuses_stages(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["--quiet", "demo", str(out), "--tiny"]) == 0
    printed = capsys.readouterr().out
    assert "demo finished" in printed and "held-out PSNR" in printed
    for name in ("demo.mp4", "contact_sheet.png", "report.json"):
        assert (out / name).stat().st_size > 0, name
    frames = [f for f in imageio.get_reader(str(out / "demo.mp4"))]  # list() would ask len(): inf
    assert len(frames) == RunSize.tiny().frames + 1  # frame 0 is the initial state
    report = json.loads((out / "report.json").read_text())
    assert set(report["stage_s"]) == {"scene", "prepare", "segment", "decouple", "simulate"}
    assert "vs ground truth" in printed
    # the benchmark's metrics against the (anti-aliased) ground truth; the comments give what the tiny demo measures
    restored, raw = report["vs_ground_truth"]["restored"], report["vs_ground_truth"]["raw"]
    assert restored["scene_psnr_mask"] > 28 and restored["scene_psnr_full"] > 27  # 36.3 and 35.3 dB
    assert restored["scene_psnr_mask"] > raw["scene_psnr_mask"] + 3  # the hole filled: 26.6 dB raw (segmented)
    assert restored["scene_ssim_mask"] > 0.85 and raw["scene_ssim_mask"] < 0.88  # 0.97 and 0.83
    assert restored["scene_cd"] < raw["scene_cd"] / 3  # 2.7 and 24.8 ‰ of the scene extent
    # the object alone: restored 21.1 dB, SSIM 0.83, Chamfer 6.8 ‰; raw 23.8 dB, 0.90, 9.0 ‰
    for m, (psnr, ssim, cd) in ((restored, (17, 0.75, 12)), (raw, (19, 0.85, 14))):
        assert m["object_psnr"] > psnr and m["object_ssim"] > ssim and m["object_cd"] < cd
    ws = out / "workspace"
    for f in ("gaussians/scene.ply", "segment/object.ply", "segment/support.json", "restore/object.ply",
              "restore/object_interior.npy", "restore/scene.ply"):
        assert (ws / f).exists(), f
    # a rerun reuses every finished stage
    assert main(["--quiet", "demo", str(out), "--tiny"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert all(t == 0.0 for t in report["stage_s"].values())

    # `dgs run` on the same scene as a capture: the user's click, tiny stage sizes from --settings,
    # prepare reused from the demo's workspace (its outputs copied in), every later stage redone
    run = tmp_path / "run"
    shutil.copytree(ws / "gaussians", run / "workspace" / "gaussians")
    for part in ("workspace.json", "report.json"):
        shutil.copyfile(ws / part, run / "workspace" / part)
    seg = [e for e in json.loads((ws / "report.json").read_text())["stages"] if e["stage"] == "segment"][-1]
    view, x, y = seg["metrics"]["clicks"][0]
    settings = tmp_path / "tiny.json"
    tiny = {k: v for k, v in asdict(RunSize.tiny()).items() if k not in SCENE_ONLY}
    settings.write_text(json.dumps(tiny))
    assert main(["--quiet", "run", str(out / "scene"), str(run), "--click", f"{view}:{x},{y}",
                 "--settings", str(settings)]) == 0
    report = json.loads((run / "report.json").read_text())
    assert report["stage_s"]["prepare"] == 0.0 and report["stage_s"]["simulate"] > 0
    assert {k: report["size"][k] for k in tiny} == tiny
    frames = [f for f in imageio.get_reader(str(run / "demo.mp4"))]
    assert len(frames) == RunSize.tiny().frames + 1


def test_run_settings_errors_name_the_file_and_key(tmp_path, capsys):
    bad = tmp_path / "s.json"
    for text, expected in (('{"object_iteration": 5}', "object_iteration"), ('{"resolution": 32}', "resolution"),
                           ("{", "cannot read")):
        bad.write_text(text)
        assert main(["--quiet", "run", str(tmp_path / "nowhere"), str(tmp_path / "o"), "--click", "0:1,1",
                     "--settings", str(bad)]) == 2
        err = capsys.readouterr().err.strip()
        assert expected in err and "s.json" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()  # nothing was started
