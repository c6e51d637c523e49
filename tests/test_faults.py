"""Faults around a stage's outputs (issue 19, root causes 6-8): where they go, what a rerun finds, signals.

An output path that cannot take the outputs, a damaged workspace file or checkpoint, ends in one
:class:`UserError` naming the file before anything is written. A stage killed at any moment, then rerun
(with the same dataset or another), leaves files that agree with each other: the dataset workspace.json
names is the one scene.ply was trained on and the one the report's last prepare entry describes; segment/,
restore/ and a simulation's outputs are one run's whole or absent, never a mix, and a stage's record (its
record.json, which the report's last entry of the stage is) is always the run whose outputs are there. SIGTERM
ends a run with 143 and one line.
"""
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pytest

from decoupled_gaussian import log
from decoupled_gaussian.cli import main
from decoupled_gaussian.errors import UserError
from decoupled_gaussian.io.ply import read_ply, write_ply
from decoupled_gaussian.prepare import train as train_mod
from decoupled_gaussian.restore import stage as restore_stage
from decoupled_gaussian.restore.stage import decouple_workspace
from decoupled_gaussian.segment import stage as segment_stage
from decoupled_gaussian.workspace import STAGE_RECORD, Workspace
from fault_driver import Moments
from synthetic import plane_dataset
from synthetic_objects import click_on_object, object_scene
from synthetic_restore import ball_on_plane, write_workspace
from test_input_validation import refused
from test_restore_stage import TINY as TINY_DECOUPLE
from test_simulate_stage import base_config, cloud_at, lattice

TINY = ["--iterations", "20", "--resolution-scale", "0.5"]


@pytest.fixture(scope="module")
def plane(tmp_path_factory):
    log.set_quiet(True)
    return plane_dataset(tmp_path_factory.mktemp("plane"), n_views=6, res=32, init_points=300)


@pytest.fixture(scope="module")
def prepared(plane, tmp_path_factory):
    """A workspace prepared from ``plane`` (copy it before changing it)."""
    ws = tmp_path_factory.mktemp("prepared") / "ws"
    assert main(["--quiet", "prepare", str(plane), str(ws), *TINY]) == 0
    return ws


def copy_of(workspace, tmp_path):
    return shutil.copytree(workspace, tmp_path / "ws")


# ------------------------------------------------------------------------------------ cause 6: output paths

def test_a_workspace_that_is_a_file_is_refused(plane, tmp_path, capsys):
    afile = tmp_path / "afile"
    afile.write_text("not a folder")
    refused(capsys, ["prepare", plane, afile, *TINY], afile, "not a folder")
    refused(capsys, ["prepare", plane, afile / "ws", *TINY], afile / "ws")
    assert afile.read_text() == "not a folder"


def test_a_read_only_workspace_is_refused_before_training(plane, tmp_path, capsys, monkeypatch):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    if os.geteuid() == 0:  # root writes through the mode bits: refuse as the kernel would for anyone else
        real = tempfile.mkstemp

        def read_only_mkstemp(*args, dir=None, **kw):
            if dir is not None and str(dir).startswith(str(ro)):
                raise PermissionError(13, "Permission denied", str(dir))
            return real(*args, dir=dir, **kw)

        monkeypatch.setattr(tempfile, "mkstemp", read_only_mkstemp)
    try:
        refused(capsys, ["prepare", plane, ro, *TINY], ro, "Permission denied")
    finally:
        ro.chmod(0o755)
    assert list(ro.iterdir()) == []


def test_reading_a_workspace_neither_makes_nor_writes_it(prepared, tmp_path, monkeypatch):
    """Readers (a plan, the cameras for a click, --into a scene) work on a folder that takes no files, and a
    missing workspace stays missing; only a stage about to write probes and makes it."""
    missing = tmp_path / "missing"
    assert Workspace(missing).read_report() == {"stages": []} and not missing.exists()

    def no_writes(*args, **kw):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(tempfile, "mkstemp", no_writes)
    ws = Workspace(prepared)
    assert len(ws.cameras()) > 0 and ws.prepare.scene_ply.is_file()
    with pytest.raises(UserError, match="Permission denied"):
        Workspace(prepared, writable=True)


@pytest.mark.parametrize("text", ["{bad", "[1, 2]", '{"dataset": 17}', '{"dataset": "x", "downscale": -1}'])
def test_a_corrupt_workspace_json_names_the_file(prepared, tmp_path, capsys, text):
    ws = copy_of(prepared, tmp_path)
    (ws / "workspace.json").write_text(text)
    refused(capsys, ["segment", ws, "--click", "0:8,8"], ws / "workspace.json")


@pytest.mark.parametrize("text", ["{bad", "[]", '{"stages": 3}', '{"stages": [{"stage": 1}]}',
                                  '{"stages": [{"stage": "prepare", "config": {"background": "white"}}]}'])
def test_a_corrupt_report_json_is_refused_before_any_output(plane, prepared, tmp_path, capsys, text):
    ws = copy_of(prepared, tmp_path)
    (ws / "report.json").write_text(text)
    before = {p: p.stat().st_mtime_ns for p in ws.rglob("*")}
    refused(capsys, ["prepare", plane, ws, *TINY], ws / "report.json")
    assert {p: p.stat().st_mtime_ns for p in ws.rglob("*")} == before


@pytest.mark.parametrize("content", [b"", b"garbage\n", b"PK\x03\x04" + bytes(60),
                                     *(random.Random(seed).randbytes(256) for seed in range(8))])
def test_a_damaged_checkpoint_names_the_file(plane, prepared, tmp_path, capsys, content):
    ws = copy_of(prepared, tmp_path)
    ckpt = Workspace(ws).prepare.checkpoint
    ckpt.parent.mkdir(exist_ok=True)
    ckpt.write_bytes(content)
    refused(capsys, ["prepare", plane, ws, *TINY, "--resume"], ckpt, "--resume")


@pytest.fixture(scope="module")
def other(tmp_path_factory):
    """A second dataset: the same plane seen by more cameras, from other initial points."""
    log.set_quiet(True)
    return plane_dataset(tmp_path_factory.mktemp("other"), n_views=8, res=32, init_points=500, seed=1)


def interrupt_at_step(monkeypatch, step: int) -> None:
    """Ctrl-C arrives while the trainer is at ``step``."""
    real = train_mod.Trainer.train_step

    def interrupting(self):
        if self.step == step:
            raise KeyboardInterrupt
        return real(self)

    monkeypatch.setattr(train_mod.Trainer, "train_step", interrupting)


@pytest.mark.parametrize("flags", [[], ["--resolution-scale", "1"], ["--seed", "3"]])
def test_a_checkpoint_of_another_run_is_refused(plane, other, prepared, tmp_path, capsys, monkeypatch, flags):
    """Another dataset (other shapes) or other settings (same shapes): resuming would train a mix."""
    ws = copy_of(prepared, tmp_path)
    with monkeypatch.context() as m:
        interrupt_at_step(m, 5)
        assert main(["--quiet", "prepare", str(other), str(ws), *TINY]) == 130
    assert "checkpoint saved" in capsys.readouterr().err and Workspace(ws).prepare.checkpoint.exists()
    dataset = other if flags else plane
    refused(capsys, ["prepare", dataset, ws, *TINY, *flags, "--resume"], Workspace(ws).prepare.checkpoint)


# ------------------------------------------------------------------------------------------ cause 8: signals

def dgs_killed(*runs: dict) -> list[int]:
    """Each run (argv, signum, at_step or at_change: see :mod:`fault_driver`) in one process that imports dgs
    once; the exit code of each (-N: killed by signal N)."""
    runs = [{**run, "argv": [str(a) for a in run["argv"]]} for run in runs]
    for run in (run for run in runs if "signum" in run):
        run["signum"] = int(run["signum"])
    out = subprocess.run([sys.executable, str(Path(__file__).with_name("fault_driver.py")), json.dumps(runs)],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_sigterm_saves_the_checkpoint_as_ctrl_c_does(plane, tmp_path):
    ws = tmp_path / "ws"
    assert dgs_killed({"argv": ["--quiet", "prepare", plane, ws, *TINY], "signum": signal.SIGTERM,
                       "at_step": 7}) == [128 + signal.SIGTERM]
    assert Workspace(ws).prepare.checkpoint.exists() and not Workspace(ws).prepare.scene_ply.exists()
    assert main(["--quiet", "prepare", str(plane), str(ws), *TINY, "--resume"]) == 0
    assert not Workspace(ws).prepare.checkpoint.exists()


def test_sigterm_still_interrupts_once_pycolmap_is_loaded():
    """Loading pycolmap (any COLMAP dataset, triangulation, dgs sfm) installs glog's SIGTERM handler in C, under
    the CLI's: a kill then aborted with a stack trace and saved no checkpoint. In a fresh process (pycolmap not
    yet loaded), inside the CLI's SIGTERM handling, load it as the package does and send SIGTERM: the interrupt
    must be raised."""
    code = """
import os, signal
from decoupled_gaussian.cli import Terminated, sigterm_as_interrupt
from decoupled_gaussian.io.colmap import import_pycolmap
with sigterm_as_interrupt():
    import_pycolmap("the test")
    try:
        os.kill(os.getpid(), signal.SIGTERM)
        signal.sigtimedwait([], 0.5) if hasattr(signal, "sigtimedwait") else None
        print("no interrupt")
    except Terminated:
        print("interrupted")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip().splitlines()[-1] == "interrupted", (out.returncode,
                                                                                          out.stderr[-500:])


# ------------------------------------------------------------------- cause 7: consistency across reruns

def plant_derived(workspace) -> None:
    """Stand-ins for what the later stages made from the prepared scene, each saying which dataset that was."""
    ws = Workspace(workspace)
    made_from = json.loads(ws.prepare.info.read_text())["dataset"]
    for folder in (ws.segment.dir, ws.restore.dir, ws.simulate.dir):
        folder.mkdir()
        (folder / "made_from.txt").write_text(made_from)


def prepared_from(workspace) -> str | None:
    """The dataset the workspace is prepared from (None: not prepared), once every file the next stages read
    is checked to agree: workspace.json and scene.ply appear together, the report's last prepare entry is the run
    that wrote this scene.ply from this dataset, and every later stage's output was made from it."""
    ws = Workspace(workspace)
    info, scene = ws.prepare.info, ws.prepare.scene_ply
    dataset = json.loads(info.read_text())["dataset"] if info.exists() and scene.exists() else None
    for folder in (ws.segment.dir, ws.restore.dir, ws.simulate.dir):
        if folder.exists():
            assert dataset is not None and (folder / "made_from.txt").read_text() == dataset, folder
    if dataset is not None:
        record = json.loads(ws.prepare.record.read_text())
        assert record["metrics"]["dataset"] == dataset
        assert len(read_ply(scene)) == record["metrics"]["gaussians"]
        assert last_entry(ws, "prepare") == record
    return dataset


def last_entry(ws: Workspace, stage: str, report: dict | None = None) -> dict:
    """The last entry of ``stage`` in ``report`` (the workspace's report as its readers see it by default)."""
    return [e for e in (report or ws.read_report())["stages"] if e["stage"] == stage][-1]


def report_file(ws: Workspace) -> dict:
    """report.json as written (not the view :meth:`Workspace.read_report` makes of it and the records)."""
    return json.loads(ws.report_path.read_text())


def test_a_prepare_killed_at_any_moment_leaves_a_consistent_workspace(plane, other, prepared, tmp_path,
                                                                      monkeypatch):
    """A rerun with another dataset is killed during training, and before each file it replaces or removes
    afterwards, by SIGKILL (nothing runs after it) or SIGTERM (the interrupt unwinds); the workspace is always
    the old preparation, none, or the new one, and a rerun then finishes with the new dataset and nothing the
    old one made."""
    old, new = str(plane.resolve()), str(other.resolve())
    reference = shutil.copytree(prepared, tmp_path / "reference")
    plant_derived(reference)
    with monkeypatch.context() as m:
        moments = Moments().install(m.setattr)
        assert main(["--quiet", "prepare", str(other), str(reference), *TINY]) == 0
    assert prepared_from(reference) == new and not Workspace(reference).segment.dir.exists()
    last = len(moments.changes)
    runs = [{"signum": signal.SIGKILL, **moment} for moment in [{"at_step": 7}, *({"at_change": k}
                                                                                  for k in range(1, last + 1))]]
    runs += [{"signum": signal.SIGTERM, **moment} for moment in [{"at_step": 7}, {"at_change": 2},
                                                                  {"at_change": last}]]
    for i, run in enumerate(runs):
        run["argv"] = ["--quiet", "prepare", other, shutil.copytree(prepared, tmp_path / f"ws{i}"), *TINY]
        plant_derived(run["argv"][3])
    codes = dgs_killed(*runs)
    seen = set()
    for run, code in zip(runs, codes):
        ws = run["argv"][3]
        expected = -signal.SIGKILL if run["signum"] == signal.SIGKILL else 128 + signal.SIGTERM
        assert code == expected, (run, code)
        seen.add(prepared_from(ws))
        resume = ["--resume"] if Workspace(ws).prepare.checkpoint.exists() else []
        assert main(["--quiet", "prepare", str(other), str(ws), *TINY, *resume]) == 0
        assert prepared_from(ws) == new and not Workspace(ws).segment.dir.exists(), run
        assert last_entry(Workspace(ws), "prepare", report_file(Workspace(ws))) == \
            json.loads(Workspace(ws).prepare.record.read_text())  # the rerun rewrote report.json
    assert seen == {old, None}  # the kills did land before and inside the switch (the last change completes it)


def folder_contents(folder) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(Path(folder).rglob("*")) if p.is_file()}


def plant(folders, made_from: str) -> None:
    for folder in folders:
        folder.mkdir(parents=True)
        (folder / "made_from.txt").write_text(made_from)


def failing_on(name: str, write):
    """``write`` that fails on the file called ``name`` (the disk filling up, a bug), after writing others."""
    def writing(path, *args, **kw):
        if Path(path).name == name:
            raise RuntimeError(f"failed writing {name}")
        return write(path, *args, **kw)
    return writing


@pytest.fixture(scope="module")
def sphere(tmp_path_factory):
    log.set_quiet(True)
    return object_scene(tmp_path_factory.mktemp("sphere"))


def test_segment_outputs_appear_together_and_replace_the_previous_ones(sphere, tmp_path, monkeypatch):
    ws = shutil.copytree(sphere.workspace, tmp_path / "ws")
    seg = Workspace(ws).segment
    x, y = click_on_object(sphere.cameras[1])
    click = ["--quiet", "segment", str(ws), "--click", f"1:{x:.1f},{y:.1f}", "--iterations", "40"]
    assert main(click) == 0 and seg.click_masks.is_dir()
    later = Workspace(ws).derived_from("segment")
    plant(later, "the click run")
    clicked = folder_contents(seg.dir)
    with_masks = [*click, "--masks", str(sphere.dataset / "masks")]
    with monkeypatch.context() as m:
        m.setattr(segment_stage, "write_ply", failing_on("object.ply", segment_stage.write_ply))
        with pytest.raises(RuntimeError):
            main(with_masks)
    assert folder_contents(seg.dir) == clicked and all(f.exists() for f in later)  # the click run's, whole
    assert main(with_masks) == 0
    assert seg.object_ply.exists() and not seg.click_masks.exists()  # decouple would have taken them as M_O^GT
    assert not any(f.exists() for f in later)


@pytest.fixture(scope="module")
def restored(tmp_path_factory):
    log.set_quiet(True)
    ws = write_workspace(tmp_path_factory.mktemp("restored"), ball_on_plane(views=6, res=48))
    return ws, decouple_workspace(ws, TINY_DECOUPLE, test_every=0).result


def test_restore_outputs_appear_together_and_replace_the_previous_ones(restored, tmp_path, monkeypatch):
    """The decoupling itself is the stored result: what is tested is how its outputs land."""
    ws = shutil.copytree(restored[0], tmp_path / "ws")
    out = Workspace(ws).restore
    monkeypatch.setattr(restore_stage, "decouple", lambda *args, **kw: restored[1])
    later = Workspace(ws).derived_from("decouple")
    plant(later, "the dense run")
    dense = folder_contents(out.dir)
    assert out.interior.name in dense
    with monkeypatch.context() as m:
        m.setattr(restore_stage, "write_points_ply", failing_on(out.proxy_points_ply.name,
                                                                restore_stage.write_points_ply))
        with pytest.raises(RuntimeError):
            decouple_workspace(ws, replace(TINY_DECOUPLE, dense=False), test_every=0)
    assert folder_contents(out.dir) == dense and all(f.exists() for f in later)
    decouple_workspace(ws, replace(TINY_DECOUPLE, dense=False), test_every=0)
    assert set(folder_contents(out.dir)) == set(dense) - {out.interior.name}
    assert not any(f.exists() for f in later)


def test_a_simulate_out_that_is_a_file_is_refused_before_simulating(tmp_path, capsys):
    config, afile = tmp_path / "sim.json", tmp_path / "afile"
    config.write_text("{}")
    afile.write_text("not a folder")
    refused(capsys, ["simulate", "--object", tmp_path / "missing.ply", "--config", config, "--out", afile], afile,
            "not a folder")


# ------------------------------------------------------------------- cause 7: simulate's outputs, together

SIM_OUTPUTS = {"simulation.json", "simulation.mp4", "contact_sheet.png", "frames"}


@pytest.fixture(scope="module")
def sim_inputs(tmp_path_factory):
    """An object PLY, and configs of 5 and 2 frames."""
    root = tmp_path_factory.mktemp("sim_inputs")
    write_ply(root / "obj.ply", cloud_at(lattice((-0.1, -0.1, 0.0), (0.1, 0.1, 0.2), 0.05), seed=5))
    for frames in (5, 2):
        (root / f"sim{frames}.json").write_text(json.dumps(base_config(frame_num=frames, metres_per_unit=1.0)))
    return root


def simulate_argv(inputs, frames: int, out) -> list[str]:
    return ["--quiet", "simulate", "--object", str(inputs / "obj.ply"), "--config", str(inputs / f"sim{frames}.json"),
            "--out", str(out), "--ply-every", "1", "--width", "16", "--height", "16"]


def simulated_frames(out) -> int | None:
    """How many frames the simulation in ``out`` has (None: no complete run), once every output is checked to be
    that run's: simulation.json lists the frame PLYs there are, the video holds as many frames, the contact sheet
    is there; nothing but the outputs, the user's notes and (after a crash) the hidden staging folder."""
    import imageio.v2 as imageio

    out = Path(out)
    assert (out / "notes.txt").read_text() == "the user's", out
    assert {p.name for p in out.iterdir()} <= SIM_OUTPUTS | {"notes.txt", ".simulation.partial"}, list(out.iterdir())
    if not (out / "simulation.json").exists():
        return None
    summary = json.loads((out / "simulation.json").read_text())
    n = summary["metrics"]["frames"]
    assert summary["outputs"]["frames"] == [f"frame_{i:04d}.ply" for i in range(n)]
    assert sorted(p.name for p in (out / "frames").iterdir()) == summary["outputs"]["frames"]
    assert imageio.get_reader(out / "simulation.mp4").count_frames() == n
    assert (out / "contact_sheet.png").is_file()
    return n


def test_a_simulation_killed_at_any_moment_leaves_its_outputs_whole(sim_inputs, tmp_path, monkeypatch):
    """A rerun of a 6-frame simulation into an --out that also holds a user's file, with fewer frames, killed mid-run
    and before each file it changes afterwards: the folder holds the old run whole, no run, or the new one whole
    (never 6 frame PLYs beside a summary of 3, or a temp MP4), the user's file stays, and a rerun finishes clean."""
    old = tmp_path / "old"
    old.mkdir()
    (old / "notes.txt").write_text("the user's")
    assert main(simulate_argv(sim_inputs, 5, old)) == 0 and simulated_frames(old) == 6
    reference = shutil.copytree(old, tmp_path / "reference")
    with monkeypatch.context() as m:
        moments = Moments().install(m.setattr)
        assert main(simulate_argv(sim_inputs, 2, reference)) == 0
    assert simulated_frames(reference) == 3 and not (reference / ".simulation.partial").exists()
    last = len(moments.changes)
    runs = [{"signum": signal.SIGKILL, **moment} for moment in [{"at_frame": 1}, *({"at_change": k}
                                                                                   for k in range(1, last + 1))]]
    runs += [{"signum": signal.SIGTERM, "at_frame": 2}]
    for i, run in enumerate(runs):
        run["argv"] = simulate_argv(sim_inputs, 2, shutil.copytree(old, tmp_path / f"out{i}"))
    codes = dgs_killed(*runs)
    seen = set()
    for run, code in zip(runs, codes):
        out = run["argv"][run["argv"].index("--out") + 1]
        assert code == (-signal.SIGKILL if run["signum"] == signal.SIGKILL else 128 + signal.SIGTERM), (run, code)
        seen.add(simulated_frames(out))
        assert main(simulate_argv(sim_inputs, 2, out)) == 0
        assert simulated_frames(out) == 3 and not (Path(out) / ".simulation.partial").exists(), run
    assert seen == {6, None, 3}  # kills landed before the switch, inside it, and after its marker moved in


def simulated_run(workspace) -> tuple[int | None, bool]:
    """How many frames WORKSPACE/simulate's complete run has (None: none), and whether a simulate record counts (it
    then is that run's, and the report's last simulate entry)."""
    ws = Workspace(workspace)
    frames = json.loads(ws.simulate.summary.read_text())["metrics"]["frames"] if ws.simulate.summary.exists() \
        else None
    records = [r for r in ws.stage_records() if r["stage"] == "simulate"]
    for r in records:
        assert frames is not None and r["metrics"]["frames"] == frames and ws.simulate.describes(r), workspace
        assert last_entry(ws, "simulate") == r
    return frames, bool(records)


def test_a_workspace_simulation_killed_at_any_moment_keeps_no_record_but_its_own(sim_inputs, tmp_path, monkeypatch):
    """A simulation on a workspace stages its record with its outputs and moves it in before simulation.json: after a
    kill at each change, the folder holds the previous run with its record, no complete run, or the new run with
    its record (also when the kill came before report.json's rewrite), and a rerun records itself (record.json,
    the last simulate entry of report.json)."""
    from test_simulate_stage import _workspace

    ws = _workspace(tmp_path / "base", np.array([0.0, 0.0, 1.0]), d=-0.2)[0].root

    def argv(workspace, frames: int) -> list[str]:
        return ["--quiet", "simulate", str(workspace), "--config", str(sim_inputs / f"sim{frames}.json"),
                "--width", "16", "--height", "16"]

    assert main(argv(ws, 5)) == 0 and simulated_run(ws) == (6, True)
    reference = shutil.copytree(ws, tmp_path / "reference")
    with monkeypatch.context() as m:
        moments = Moments().install(m.setattr)
        assert main(argv(reference, 2)) == 0
    assert simulated_run(reference) == (3, True)
    assert Path(moments.changes[-1]).name.startswith(".report.json.")  # report.json's rewrite comes last
    runs = [{"signum": signal.SIGKILL, "at_change": k, "argv": argv(shutil.copytree(ws, tmp_path / f"ws{k}"), 2)}
            for k in range(1, len(moments.changes) + 1)]
    seen = set()
    for run, code in zip(runs, dgs_killed(*runs)):
        assert code == -signal.SIGKILL, (run, code)
        seen.add(simulated_run(run["argv"][2]))
        assert main(run["argv"]) == 0 and simulated_run(run["argv"][2]) == (3, True)
        w = Workspace(run["argv"][2])
        assert last_entry(w, "simulate", report_file(w)) == json.loads(w.simulate.record.read_text())
    # before the swap, inside it, after it
    assert seen == {(6, True), (None, False), (3, True)}


# ------------------------------------------------------- cause 8: segment and decouple killed, then rerun

def stage_outputs(folder) -> dict[str, bytes]:
    """A stage folder's files but its record (whose time and timings are each run's own)."""
    return {name: data for name, data in folder_contents(folder).items() if name != STAGE_RECORD}


PATH_METRICS = ("outputs", "mask_source")
"""Metrics that name files of the workspace a run was in (copies of one workspace differ in them)."""


def describing(record: dict) -> dict:
    """What of a stage's record a rerun of the same run repeats: all but its time, timings and the paths."""
    return {"stage": record["stage"], "config": record["config"],
            "metrics": {k: v for k, v in record["metrics"].items() if k not in PATH_METRICS}}


def run_outputs(folder, runs: dict[str, dict[str, bytes]]) -> str | None:
    """Which of ``runs`` (name: an uninterrupted run's files but its record) ``folder`` holds, byte for byte (None: no
    folder, which reads as "not run"); never a mix of two runs or a part of one."""
    if not Path(folder).exists():
        return None
    contents = stage_outputs(folder)
    matches = [name for name, files in runs.items() if files == contents]
    assert matches, (folder, sorted(contents))
    return matches[0]


@dataclass
class Kills:
    """One stage's runs killed at their moments, rerun over ``base`` (a workspace holding the ``old`` run's outputs and
    a later stage's folder ``derived`` made from them) with the ``new`` run's arguments: each case is the workspace a
    kill left, its signal, the file with what it printed, and (once run) its exit code. ``branching`` is the run the
    publication's kills forked from (fault_driver), finished uninterrupted. ``records``: each run's record as
    :func:`describing` gives it."""
    stage: str
    folder: str
    base: Path
    derived: str
    runs: dict[str, dict[str, bytes]]
    records: dict[str, dict]
    old: str
    new: str
    cases: list[tuple[Path, int, Path]] = field(default_factory=list)
    codes: list[int] = field(default_factory=list)
    branching: Path | None = None

    def plan(self, tmp_path, argv, working: list[dict], publishing: list[dict]) -> list[dict]:
        """The driver's runs: ``argv(workspace)`` signalled at each of ``working`` (a fresh run each, on a copy of
        ``base``) and at each change of ``publishing`` (branches of one run)."""
        runs = []
        for i, moment in enumerate(working):
            ws, output = shutil.copytree(self.base, tmp_path / f"ws{i}"), tmp_path / f"ws{i}.log"
            runs.append({**moment, "argv": argv(ws), "output": str(output)})
            self.cases.append((ws, moment["signum"], output))
        self.branching = shutil.copytree(self.base, tmp_path / "branching")
        branches = [{**moment, "keep": str(tmp_path / f"branch{j}"), "output": str(tmp_path / f"branch{j}.log")}
                    for j, moment in enumerate(publishing)]
        runs.append({"argv": argv(self.branching), "output": str(tmp_path / "branching.log"), "branches": branches,
                     "workspace": str(self.branching), "branch_codes": str(tmp_path / "branches.json")})
        self.cases += [(Path(b["keep"]), b["signum"], Path(b["output"])) for b in branches]
        return runs

    def finished(self, codes: list[int]) -> None:
        """The driver's exit codes for :meth:`plan`'s runs, the branches' from the file the branching run left."""
        assert codes[-1] == 0, (self.branching.with_suffix(".log").read_text())
        self.codes = codes[:-1] + json.loads((self.branching.parent / "branches.json").read_text())
        assert len(self.codes) == len(self.cases)

    def made(self, ws) -> str | None:
        """Which run's outputs ``ws`` shows, once checked that they are one run's whole with that run's record beside
        them, which the report's last entry of the stage is (the kill before report.json's rewrite included), and
        that what the later stage made from the old outputs is gone unless they are still there."""
        made = run_outputs(Path(ws) / self.folder, self.runs)
        assert not (Path(ws) / self.derived).exists() or made == self.old, ws
        if made is not None:
            record = json.loads((Path(ws) / self.folder / STAGE_RECORD).read_text())
            assert describing(record) == self.records[made], (ws, made)
            assert last_entry(Workspace(ws), self.stage) == record, ws
        return made

    def state(self, ws) -> tuple:
        """What a rerun starts from: whose outputs, the staging leftovers, the later stage's folder, the report."""
        leftovers = tuple(p.name for p in sorted(Path(ws).glob(f".{self.folder}.*")))
        entries = [e for e in Workspace(ws).read_report()["stages"] if e["stage"] == self.stage]
        return self.made(ws), leftovers, (Path(ws) / self.derived).exists(), len(entries)

    def check(self, rerun) -> set:
        """Each kill exited as its signal says (SIGTERM: 143 and the one line ``terminated``, no traceback; no Warp
        banner nor native note under --quiet) and left one run's outputs; a rerun from each state they left (the new
        run, every other time the old one) succeeds with nothing staged left and gives that run's outputs. Returns
        the runs the kills left."""
        seen, states = set(), set()
        for (ws, signum, output), code in zip(self.cases, self.codes):
            printed = output.read_text()
            assert "Traceback" not in printed and "Warp 1." not in printed, (ws, printed)
            if signum == signal.SIGKILL:
                assert code == -signal.SIGKILL, (ws, code, printed)
            else:
                assert code == 128 + signal.SIGTERM, (ws, code, printed)
                assert printed.splitlines() == ["terminated"], printed  # nor Warp's no-CUDA-driver note
            state = self.state(ws)
            seen.add(state[0])
            if state in states:
                continue  # a rerun from the same files as another's
            states.add(state)
            run = self.new if len(states) % 2 == 1 else self.old
            rerun(ws, run)
            assert self.made(ws) == run and not list(Path(ws).glob(f".{self.folder}.*")), ws
            record = json.loads((Path(ws) / self.folder / STAGE_RECORD).read_text())
            assert last_entry(Workspace(ws), self.stage, report_file(Workspace(ws))) == record, ws
        assert self.made(self.branching) == self.new  # the run the branches forked from, uninterrupted
        return seen


def segment_argv(scene, workspace, masks: bool) -> list[str]:
    x, y = click_on_object(scene.cameras[1])
    argv = ["--quiet", "segment", str(workspace), "--click", f"1:{x:.1f},{y:.1f}", "--iterations", "40"]
    return [*argv, "--masks", str(scene.dataset / "masks")] if masks else argv


def segment_kills(sphere, tmp_path, monkeypatch) -> tuple[Kills, list[dict]]:
    """A click segment over a --masks one: killed during the affinity training (SIGKILL, SIGTERM) and before each
    change of its publication (SIGKILL; SIGTERM between the swap's two moves)."""
    base = shutil.copytree(sphere.workspace, tmp_path / "base")
    assert main(segment_argv(sphere, base, masks=True)) == 0
    runs = {"masks": stage_outputs(Workspace(base).segment.dir)}
    records = {"masks": describing(json.loads(Workspace(base).segment.record.read_text()))}
    derived = Workspace(base).derived_from("segment")[0]
    plant([derived], "the masks run")
    reference = shutil.copytree(base, tmp_path / "reference")
    with monkeypatch.context() as m:
        moments = Moments().install(m.setattr)
        assert main(segment_argv(sphere, reference, masks=False)) == 0
    runs["click"] = stage_outputs(Workspace(reference).segment.dir)
    records["click"] = describing(json.loads(Workspace(reference).segment.record.read_text()))
    assert records["click"]["metrics"]["label_source"] == "click-grabcut" != records["masks"]["metrics"]["label_source"]
    assert "click_masks/masks.json" in set(runs["click"]) - set(runs["masks"])
    # restore/, segment/ aside, the staged folder in, the old one out, report.json
    assert [Path(p).name for p in moments.changes] == ["restore", "segment", ".segment.partial", ".segment.old",
                                                       Path(moments.changes[-1]).name]
    training = {"at_call": "decoupled_gaussian.segment.features:render_features", "at_call_n": 10}
    kills = Kills("segment", "segment", base, derived.name, runs, records, "masks", "click")
    return kills, kills.plan(tmp_path, lambda ws: segment_argv(sphere, ws, masks=False),
                             [{"signum": signal.SIGKILL, **training}, {"signum": signal.SIGTERM, **training}],
                             [*({"signum": signal.SIGKILL, "at_change": k} for k in range(1, 6)),
                              {"signum": signal.SIGTERM, "at_change": 3}])


@pytest.fixture(scope="module")
def segmented(tmp_path_factory):
    """A workspace as segment leaves it (the ball on the plane), and small decouple configs with and without the
    dense interior points."""
    log.set_quiet(True)
    root = tmp_path_factory.mktemp("segmented")
    ws = write_workspace(root, ball_on_plane(views=6, res=48))
    small = replace(TINY_DECOUPLE, object_iterations=10, scene_iterations=6)
    for name, config in (("dense", small), ("sparse", replace(small, dense=False))):
        (root / f"{name}.json").write_text(json.dumps(config.to_json()))
    return ws, root


def decouple_argv(segmented, workspace, config: str) -> list[str]:
    return ["--quiet", "decouple", str(workspace), "--config", str(segmented[1] / f"{config}.json")]


def decouple_kills(segmented, tmp_path, monkeypatch) -> tuple[Kills, list[dict]]:
    """A --no-dense decouple over a dense one (the cheaper run is the one killed and rerun most): killed before the
    carving (SIGKILL, SIGTERM) and before each change of its publication (SIGKILL; SIGTERM between the swap's two
    moves)."""
    base = shutil.copytree(segmented[0], tmp_path / "base")
    assert main(decouple_argv(segmented, base, "dense")) == 0
    runs = {"dense": stage_outputs(Workspace(base).restore.dir)}
    records = {"dense": describing(json.loads(Workspace(base).restore.record.read_text()))}
    derived = Workspace(base).derived_from("decouple")[0]
    plant([derived], "the dense run")
    reference = shutil.copytree(base, tmp_path / "reference")
    with monkeypatch.context() as m:
        moments = Moments().install(m.setattr)
        assert main(decouple_argv(segmented, reference, "sparse")) == 0
    runs["sparse"] = stage_outputs(Workspace(reference).restore.dir)
    records["sparse"] = describing(json.loads(Workspace(reference).restore.record.read_text()))
    assert records["sparse"]["config"]["dense"] is False and records["dense"]["config"]["dense"] is True
    assert set(runs["dense"]) - set(runs["sparse"]) == {Workspace(base).restore.interior.name}
    assert [Path(p).name for p in moments.changes] == ["simulate", "restore", ".restore.partial", ".restore.old",
                                                       Path(moments.changes[-1]).name]
    carving = {"at_call": "decoupled_gaussian.restore.decouple:carve_with_unce"}
    kills = Kills("decouple", "restore", base, derived.name, runs, records, "dense", "sparse")
    return kills, kills.plan(tmp_path, lambda ws: decouple_argv(segmented, ws, "sparse"),
                             [{"signum": signal.SIGKILL, **carving}, {"signum": signal.SIGTERM, **carving}],
                             [*({"signum": signal.SIGKILL, "at_change": k} for k in range(1, 6)),
                              {"signum": signal.SIGTERM, "at_change": 3}])


@pytest.fixture(scope="module")
def killed(sphere, segmented, tmp_path_factory):
    """segment's and decouple's kills, run by one driver (its imports take seconds)."""
    with pytest.MonkeyPatch.context() as monkeypatch:
        seg, seg_runs = segment_kills(sphere, tmp_path_factory.mktemp("segment_kills"), monkeypatch)
        dec, dec_runs = decouple_kills(segmented, tmp_path_factory.mktemp("decouple_kills"), monkeypatch)
    codes = dgs_killed(*seg_runs, *dec_runs)
    seg.finished(codes[:len(seg_runs)])
    dec.finished(codes[len(seg_runs):])
    return {"segment": seg, "decouple": dec}


def test_a_segment_killed_at_any_moment_leaves_one_runs_outputs(killed, sphere):
    """segment/ (object, scene, features, masks, support, click masks: what decouple reads) is the masks run's
    whole, none, or the click run's whole after any kill; what decouple made from the masks run is gone unless
    segment/ is still the masks run's; a rerun (the click, or every other time the masks) gives that uninterrupted
    run's files byte for byte, and report.json's last segment entry describes them."""
    def rerun(ws, run):
        assert main(segment_argv(sphere, ws, masks=run == "masks")) == 0
        entry = [e for e in Workspace(ws).read_report()["stages"] if e["stage"] == "segment"][-1]
        assert entry["metrics"]["label_source"] == ("masks" if run == "masks" else "click-grabcut")
        assert entry["metrics"]["object_gaussians"] == len(read_ply(Workspace(ws).segment.object_ply))

    assert killed["segment"].check(rerun) == {"masks", None, "click"}  # before the swap, inside it, after it


def test_a_decouple_killed_at_any_moment_leaves_one_runs_outputs(killed, segmented):
    """restore/ (object, interior points, scene: what simulate reads, and the meshes) is the dense run's whole, none,
    or the sparse run's whole after any kill (never the sparse object beside the dense run's interior points); what
    simulate made from the dense run is gone unless restore/ is still the dense run's; a rerun (sparse, or every
    other time dense) gives that uninterrupted run's files byte for byte, and report.json's last decouple entry
    describes them."""
    def rerun(ws, run):
        assert main(decouple_argv(segmented, ws, run)) == 0
        entry = [e for e in Workspace(ws).read_report()["stages"] if e["stage"] == "decouple"][-1]
        assert entry["config"]["dense"] == (run == "dense")
        assert entry["metrics"]["object_gaussians"] == len(read_ply(Workspace(ws).restore.object_ply))
        assert entry["metrics"]["scene_gaussians"] == len(read_ply(Workspace(ws).restore.scene_ply))

    assert killed["decouple"].check(rerun) == {"dense", None, "sparse"}


# ------------------------------------------------------------------- cause 8: import-ply killed, then rerun

PREPARING = ("prepare", "import-ply")
"""The stages whose record is gaussians/record.json (the scene segment reads)."""


def checker_ply(path: Path, cells: int) -> Path:
    """A 3DGS PLY as another trainer would leave it: ``cells``² flat Gaussians tiling the checker plane of
    :func:`synthetic.plane_dataset`, degree-0 colours, no normals."""
    from decoupled_gaussian.gaussians import GaussianCloud
    from decoupled_gaussian.sh import rgb_to_sh0
    from synthetic import checker_plane_gaussians

    means, quats, scales, opacities, rgb = checker_plane_gaussians(cells)
    write_ply(path, GaussianCloud(means, quats, scales.log(), opacities.logit(), rgb_to_sh0(rgb)[:, None]))
    return path


def import_argv(ply: Path, dataset: Path, workspace: Path, flatten: int) -> list[str]:
    return ["--quiet", "import-ply", str(ply), str(dataset), str(workspace), "--resolution-scale", "0.5",
            "--flatten-iterations", str(flatten)]


def imported(workspace) -> dict:
    """What an uninterrupted import-ply run left in ``workspace``: scene.ply's bytes, workspace.json, its record."""
    ws = Workspace(workspace)
    return {"scene": ws.prepare.scene_ply.read_bytes(), "info": json.loads(ws.prepare.info.read_text()),
            "record": describing(json.loads(ws.prepare.record.read_text()))}


def imported_run(workspace, runs: dict[str, dict]) -> str | None:
    """Which of ``runs`` (:func:`imported`) prepared the workspace (None: it reads as not prepared, workspace.json or
    scene.ply missing, and segment says so), once checked that what segment reads agrees: a scene.ply there is one
    run's byte for byte with that run's record beside it (the report's last prepare or import-ply entry),
    workspace.json beside it is that run's own (dataset, scales), and what later stages made is gone unless it was
    made from that run's dataset."""
    ws = Workspace(workspace)
    made = None
    if ws.prepare.scene_ply.exists():  # its record counts (Workspace.stage_records), workspace.json or not
        scene = ws.prepare.scene_ply.read_bytes()
        made = next((name for name, run in runs.items() if run["scene"] == scene), None)
        assert made is not None, workspace
        record = json.loads(ws.prepare.record.read_text())
        assert describing(record) == runs[made]["record"], workspace
        assert [e for e in ws.read_report()["stages"] if e["stage"] in PREPARING][-1] == record, workspace
    if made is not None and ws.prepare.info.exists():
        assert json.loads(ws.prepare.info.read_text()) == runs[made]["info"], workspace
    else:
        made = None
        assert main(["--quiet", "segment", str(workspace), "--click", "0:8,8"]) == 2, workspace
    for folder in ws.derived_from("prepare"):
        if folder.exists():
            assert made is not None and (folder / "made_from.txt").read_text() == runs[made]["info"]["dataset"], folder
    return made


def test_an_import_ply_killed_at_any_moment_leaves_one_runs_preparation(plane, other, tmp_path, monkeypatch, capsys):
    """A workspace imported from one PLY (256 Gaussians, the plane dataset), with later stages' folders made from it,
    gets another PLY (400 Gaussians, another dataset, 4 flatten steps), killed by SIGKILL and by SIGTERM mid-flatten
    and before each file change of its publication: the workspace is always the old import whole, one that reads as
    not prepared, or the new one whole (scene.ply, workspace.json, record.json and report.json's last entry of the
    same run; no later-stage folder beside a scene it was not made from); SIGTERM ends with 143 and one line; a
    rerun from each state (the new PLY, every other time the old) gives that uninterrupted run's files byte for
    byte, with nothing staged left."""
    old_ply, new_ply = checker_ply(tmp_path / "old.ply", 16), checker_ply(tmp_path / "new.ply", 20)
    argv = {"old": lambda ws: import_argv(old_ply, plane, ws, 0), "new": lambda ws: import_argv(new_ply, other, ws, 4)}
    base = tmp_path / "base"
    assert main(argv["old"](base)) == 0
    runs = {"old": imported(base)}
    plant_derived(base)
    reference = shutil.copytree(base, tmp_path / "reference")
    with monkeypatch.context() as m:
        moments = Moments().install(m.setattr)
        assert main(argv["new"](reference)) == 0
    runs["new"] = imported(reference)
    assert [runs[r]["record"]["metrics"]["gaussians"] for r in ("old", "new")] == [256, 400]
    assert runs["new"]["record"]["metrics"]["source_ply"] == str(new_ply)
    assert imported_run(reference, runs) == "new"
    # the staged scene written; segment/, restore/, simulate/, workspace.json, scene.ply removed; record.json,
    # report.json, workspace.json written; the staged scene moved in
    names = [Path(p).name for p in moments.changes]
    assert names[1:6] == ["segment", "restore", "simulate", "workspace.json", "scene.ply"], names
    assert len(names) == 10 and names[-1] == ".staged.scene.ply", names
    # mid-flatten and before the staged scene is written, a run each; the publication's changes (the rest), branches
    # of one run forked as it starts publishing (fault_driver), which then finishes uninterrupted
    signals = (signal.SIGKILL, signal.SIGTERM)
    cases = [{"signum": signum, **moment} for moment in ({"at_step": 2}, {"at_change": 1}) for signum in signals]
    for i, case in enumerate(cases):
        case.update(argv=argv["new"](shutil.copytree(base, tmp_path / f"ws{i}")), output=str(tmp_path / f"ws{i}.log"))
    branches = [{"signum": signum, "at_change": k} for k in range(2, len(names) + 1) for signum in signals]
    for j, branch in enumerate(branches):
        branch.update(keep=str(tmp_path / f"branch{j}"), output=str(tmp_path / f"branch{j}.log"))
    branching = shutil.copytree(base, tmp_path / "branching")
    codes = dgs_killed(*cases, {"argv": argv["new"](branching), "output": str(tmp_path / "branching.log"),
                                "branches": branches, "workspace": str(branching),
                                "branch_codes": str(tmp_path / "branches.json")})
    assert codes[-1] == 0 and imported_run(branching, runs) == "new", (tmp_path / "branching.log").read_text()
    codes = codes[:-1] + json.loads((tmp_path / "branches.json").read_text())
    seen, states = set(), set()
    for case, code in zip([*cases, *branches], codes, strict=True):
        ws = Path(case["keep"]) if "keep" in case else Path(case["argv"][4])
        printed = Path(case["output"]).read_text()
        assert "Traceback" not in printed, (case, printed)
        if case["signum"] == signal.SIGKILL:
            assert code == -signal.SIGKILL, (case, code, printed)
        else:
            assert code == 128 + signal.SIGTERM and printed.splitlines() == ["terminated"], (case, code, printed)
        made = imported_run(ws, runs)
        seen.add(made)
        files = tuple(sorted(str(p.relative_to(ws)) for p in ws.rglob("*") if not p.name.endswith(".tmp")))
        entries = len([e for e in report_file(Workspace(ws))["stages"] if e["stage"] in PREPARING]) \
            if Workspace(ws).report_path.exists() else 0
        if (made, files, entries) in states:
            continue  # a rerun from the same files as another's
        states.add((made, files, entries))
        run = "new" if len(states) % 2 == 1 else "old"
        assert main(argv[run](ws)) == 0
        assert imported_run(ws, runs) == run and not Workspace(ws).segment.dir.exists(), case
        assert not (ws / "gaussians" / ".staged.scene.ply").exists(), case
        record = json.loads(Workspace(ws).prepare.record.read_text())
        assert [e for e in report_file(Workspace(ws))["stages"] if e["stage"] in PREPARING][-1] == record, case
    capsys.readouterr()  # the not-prepared workspaces' refusals
    assert seen == {"old", None}  # before the switch and inside it (the last change completes it)
