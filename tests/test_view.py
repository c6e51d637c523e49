"""The browser viewer's logic (issue 10), driven directly on the sphere-on-plane workspace whose truth is known.

No browser and (except the last tests) no viser: click → ray → selection,
the τ slider, Accept (the segment stage), the arrow → simulation config
mapping, and the background simulate job with its saved, reproducible config.
"""
import contextlib
import json
import shlex
import shutil
import types

import numpy as np
import pytest
import torch

from decoupled_gaussian.cli import main
from decoupled_gaussian.errors import UserError
from decoupled_gaussian.io.ply import read_ply, write_ply
from decoupled_gaussian.segment.config import SegmentConfig
from decoupled_gaussian.segment.masks import MaskDir
from decoupled_gaussian.segment.select import Click, select_object
from decoupled_gaussian.segment.stage import segment
from decoupled_gaussian.simulate.config import parse_config
from decoupled_gaussian.simulate.setup import derive_sim_space
from decoupled_gaussian.view.controller import MATERIALS, Impulse, Job, ViewerController, impulse_config, ray_camera
from synthetic_objects import SPHERE_CENTRE, SPHERE_RADIUS, object_scene


def finished(job: Job, timeout: float) -> Job:
    """``job`` once its thread has ended, or after ``timeout`` s: the page polls a job's state, a test waits."""
    job.thread.join(timeout)
    return job


TINY_SIM = {"n_grid": 16, "substep_dt": 1e-3, "frame_dt": 0.01, "frame_num": 3,
            "boundary_conditions": [{"type": "bounding_box"},
                                    {"type": "enforce_particle_translation", "point": [0.5] * 3, "size": [0.5] * 3,
                                     "velocity": [1, 0, 0], "end_time": 0.01}]}


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """Prepared and segmented (from the true masks); restore/ holds the segment's object and scene as stand-ins."""
    s = object_scene(tmp_path_factory.mktemp("view"))  # the size test_segment knows a click segments well
    segment(s.workspace, MaskDir(s.dataset / "masks"), SegmentConfig(feature_iterations=40), [Click(0, 32.0, 32.0)])
    (s.workspace / "restore").mkdir()
    for name in ("object", "scene"):
        shutil.copy(s.workspace / "segment" / f"{name}.ply", s.workspace / "restore" / f"{name}.ply")
    return s


@pytest.fixture
def workspace(scene, tmp_path):
    """A fresh copy per test, so Accept and Simulate do not leak into other tests."""
    return shutil.copytree(scene.workspace, tmp_path / "ws")


def _ray_to(cam, target=SPHERE_CENTRE):
    return cam.center, np.asarray(target, dtype=np.float64) - cam.center


def _precision_recall(selected: torch.Tensor, truth: torch.Tensor) -> tuple[float, float]:
    tp = float((selected & truth).sum())
    return tp / max(float(selected.sum()), 1.0), tp / float(truth.sum())


def test_ray_camera_puts_the_click_pixel_on_the_ray():
    origin, direction = np.array([0.3, -1.0, 2.0]), np.array([0.2, 0.5, -1.0])
    cam, click = ray_camera(origin, direction)
    for t in (0.5, 3.0):
        uv, z = cam.project((origin + t * direction)[None])
        np.testing.assert_allclose(uv[0], [click.x, click.y], atol=1e-9)
        assert z[0] > 0
    assert click.pixel() == (cam.width // 2, cam.height // 2)
    with pytest.raises(UserError, match="direction"):
        ray_camera(origin, [0.0, 0.0, 0.0])


def test_click_ray_selects_the_sphere_like_a_training_view_click(scene):
    c = ViewerController(scene.workspace)
    cam = scene.cameras[2]
    result = c.click(*_ray_to(cam))
    # the hit is on the sphere's surface, on the camera's side
    assert abs(np.linalg.norm(result.point - SPHERE_CENTRE) - SPHERE_RADIUS) < 0.03
    assert np.linalg.norm(result.point - cam.center) < np.linalg.norm(SPHERE_CENTRE - cam.center)
    assert result.click.view == 2  # the training view along the ray sees the point
    truth = scene.labels.bool()
    precision, recall = _precision_recall(result.selection.mask, truth)
    assert precision > 0.9 and recall > 0.9
    # the same library function from the training-view pixel (what dgs segment --click ends in) agrees
    uv, _ = cam.project(SPHERE_CENTRE[None])
    ref = select_object(c.features_cloud, c.model, scene.cameras, [Click(2, *uv[0])], c.segment_config)
    iou = float((ref.mask & result.selection.mask).sum() / (ref.mask | result.selection.mask).sum())
    assert iou > 0.97


def test_tau_slider_reselects_the_same_click(scene):
    c = ViewerController(scene.workspace)
    assert c.set_tau(0.5) is None  # no click yet
    c.click(*_ray_to(scene.cameras[0]))
    counts = [int(c.set_tau(t).mask.sum()) for t in (0.0, 0.6, 0.95)]
    assert counts[0] >= counts[1] >= counts[2] and counts[0] > counts[2]
    assert c.segment_config.tau == 0.95 and "--tau 0.95" in c.segment_command()
    with pytest.raises(UserError, match="tau"):
        c.set_tau(1.5)


def test_clicks_that_hit_nothing_are_user_errors(scene):
    c = ViewerController(scene.workspace)
    cam = scene.cameras[0]
    with pytest.raises(UserError, match="hits no surface"):
        c.click(cam.center, -cam.forward)  # away from the scene
    with pytest.raises(UserError, match="click the object first"):
        c.accept()


def test_accept_runs_the_segment_stage_from_the_clicked_training_pixel(workspace, scene):
    c = ViewerController(workspace)
    result = c.click(*_ray_to(scene.cameras[3]))
    job = finished(c.accept(), 120)
    assert job.state == "done", job.error
    stages = json.loads((workspace / "report.json").read_text())["stages"]
    run = stages[-1]
    assert run["stage"] == "segment" and run["metrics"]["label_source"] == "click-grabcut"
    assert run["metrics"]["clicks"] == [[result.click.view, result.click.x, result.click.y]]
    assert run["config"]["feature_iterations"] == 40  # the workspace's own segment settings, replayed
    # the page's segmented view now tints the accepted object, which is the sphere
    cloud, tint = c.view_cloud("segmented")
    assert int(tint.sum()) == len(read_ply(workspace / "segment" / "object.ply"))
    precision, recall = _precision_recall(tint, scene.labels.bool())
    assert precision > 0.9 and recall > 0.9


def test_views_name_the_missing_stage(scene, tmp_path):
    ws = tmp_path / "ws"
    (ws / "gaussians").mkdir(parents=True)
    shutil.copy(scene.workspace / "gaussians" / "scene.ply", ws / "gaussians")
    shutil.copy(scene.workspace / "workspace.json", ws)
    c = ViewerController(ws)
    assert len(c.view_cloud("raw")[0]) == len(scene.cloud)
    with pytest.raises(UserError, match="features.ply"):
        c.view_cloud("segmented")
    with pytest.raises(UserError, match="restore/object.ply"):
        c.view_cloud("restored object")
    with pytest.raises(UserError, match="dgs decouple"):
        c.simulate()
    # without features a click still finds its training pixel; Accept would segment from it
    result = c.click(*_ray_to(scene.cameras[1]))
    assert result.selection is None and result.click.view == 1
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match="dgs prepare"):
        ViewerController(tmp_path / "empty")
    with pytest.raises(UserError, match="no such workspace"):
        ViewerController(tmp_path / "missing")
    assert not (tmp_path / "missing").exists()


@pytest.mark.parametrize("up", [(0.0, 0.0, 1.0), (0.0, 1.0, 0.0), (0.3, -0.2, 0.9)])
def test_arrow_maps_to_an_object_impulse_in_simulation_space(up):
    up = np.asarray(up) / np.linalg.norm(up)
    d = np.array([0.6, -0.3, 0.5])
    imp = Impulse(direction=tuple(d), length=2.0, magnitude=3.0, start_time=0.1, duration=0.05, material="sand")
    base = {**TINY_SIM, "material": "jelly", "E": 1e4, "boundary_conditions": TINY_SIM["boundary_conditions"]
            + [{"type": "surface_collider", "point": [0.5, 0.5, 0.2], "normal": [0, 0, 1]}]}
    world = impulse_config(base, imp, up)  # world units (the default): the arrow's world direction as it is
    np.testing.assert_allclose(world["boundary_conditions"][-1]["force"], 6.0 * d / np.linalg.norm(d), atol=1e-6)
    cfg = impulse_config({**base, "units": "simulation"}, imp, up)
    # the simulate stage's own world→sim rotation (derive_sim_space) takes the arrow to the force's direction
    R = derive_sim_space(torch.randn(50, 3), torch.tensor(up, dtype=torch.float32), 1.0, 16).R.double().numpy()
    bcs = cfg["boundary_conditions"]
    assert [b["type"] for b in bcs] == ["bounding_box", "surface_collider", "object_impulse"]  # the push replaced
    force = np.asarray(bcs[-1]["force"])
    np.testing.assert_allclose(force, 6.0 * R @ (d / np.linalg.norm(d)), atol=1e-6)
    assert force[2] == pytest.approx(6.0 * (d @ up) / np.linalg.norm(d), abs=1e-6)  # the up part becomes +z
    assert bcs[-1]["num_dt"] == 50 and bcs[-1]["start_time"] == 0.1  # 0.05 s of 1 ms substeps
    assert {k: cfg[k] for k in MATERIALS["sand"]} == MATERIALS["sand"] and "E" in cfg and cfg["E"] == 2e5
    parse_config({**cfg, "frame_num": 20})  # a valid config, once the run outlasts the push's start at 0.1 s
    assert base["boundary_conditions"][1]["type"] == "enforce_particle_translation"  # base not mutated


@pytest.mark.parametrize("change, match", [({"direction": (0.0, 0.0, 0.0)}, "no direction"),
                                           ({"material": "lava"}, "lava"), ({"duration": -1.0}, "duration"),
                                           ({"start_time": -0.1}, "start time")])
def test_bad_impulse_fields_are_user_errors(change, match):
    with pytest.raises(UserError, match=match):
        impulse_config(TINY_SIM, Impulse(**change), np.array([0.0, 0.0, 1.0]))


def test_simulate_job_plays_back_and_its_saved_config_reproduces_it_from_the_cli(workspace):
    (workspace / "simulate").mkdir()
    (workspace / "simulate" / "sim.json").write_text(json.dumps({**TINY_SIM, "material": "jelly"}))
    c = ViewerController(workspace)
    c.impulse.magnitude = c.suggested_magnitude(c.impulse.duration)
    c.impulse.duration = 0.01
    job = c.simulate(render_size=24)
    assert job.state in ("running", "done")
    finished(job, 120)
    assert job.state == "done", job.error
    assert job.progress == 1.0
    frames = c.frames()
    assert len(frames) == 4 and len(frames[0]) == len(c.restored["object"])
    assert float((frames[-1].means - frames[0].means).norm(dim=1).mean()) > 1e-3  # the push moved it
    # Save config + the printed command line, run into another folder, give the same frames
    path, command = c.save_config()
    argv = shlex.split(command)[1:]
    argv[argv.index("--out") + 1] = str(workspace / "cli_run")
    assert main(["--quiet", *argv]) == 0
    again = read_ply(workspace / "cli_run" / "frames" / "frame_0003.ply")
    torch.testing.assert_close(again.means, frames[-1].means, atol=1e-5, rtol=0)


def test_suggested_force_gives_the_asked_speed_change(workspace):
    """Momentum check against the simulate stage's own particle masses: Δv = F · duration / M."""
    (workspace / "simulate").mkdir()
    (workspace / "simulate" / "sim.json").write_text(json.dumps({**TINY_SIM, "frame_num": 1}))
    scene = read_ply(workspace / "restore" / "scene.ply")  # moved far below: outside the grid, no contact
    write_ply(workspace / "restore" / "scene.ply", scene.transform(torch.eye(3), torch.tensor([0.0, 0.0, -50.0]), 1.0))
    c = ViewerController(workspace)
    f = c.suggested_magnitude(0.01, speed=0.5)
    c.impulse = Impulse(direction=(1.0, 0.0, 0.0), magnitude=f, duration=0.01)
    c.base_config = lambda: {**TINY_SIM, "frame_num": 1, "g": [0, 0, 0],
                             "boundary_conditions": [{"type": "bounding_box"}]}  # no gravity, no kick, free flight
    job = finished(c.simulate(render_size=16), 120)
    assert job.state == "done", job.error
    summary = json.loads((workspace / "view" / "simulate" / "simulation.json").read_text())["metrics"]
    moved = np.asarray(summary["centre_of_mass_end"]) - np.asarray(summary["centre_of_mass_start"])
    # world units: 10 substeps at 1 ms, the force acts for all of them, the mean speed over the frame is about
    # half of Δv (the stage's mass in kg and the viewer's agree: the suggested force gives Δv = 0.5 units/s)
    assert moved[0] / 0.01 == pytest.approx(0.5 * 0.5, rel=0.25)
    assert abs(moved[1]) < 0.1 * abs(moved[0]) and abs(moved[2]) < 0.1 * abs(moved[0])


def test_jobs_turn_failures_into_messages():
    def bug():
        raise RuntimeError("boom")

    def user():
        raise UserError("restore/scene.ply: not found")

    assert finished(Job("x").start(bug), 5).error == "x failed: RuntimeError: boom"
    failed = finished(Job("y").start(user), 5)
    assert failed.state == "failed" and failed.error == "restore/scene.ply: not found"
    assert finished(Job("z").start(lambda: 7), 5).result == 7


def test_simulate_checks_the_config_before_running(workspace):
    (workspace / "simulate").mkdir()
    (workspace / "simulate" / "sim.json").write_text(json.dumps({**TINY_SIM, "frame_dt": 0.0015}))
    c = ViewerController(workspace)
    with pytest.raises(UserError, match="whole multiple"):
        c.simulate()
    assert "simulate" not in c.jobs


# --------------------------------------------------------------------------- viser page and CLI


def test_page_callbacks_show_errors_and_selection(scene):
    pytest.importorskip("viser")
    from decoupled_gaussian.view.server import ViewerPage

    page = ViewerPage(ViewerController(scene.workspace), port=_free_port())
    try:
        cam = scene.cameras[0]
        page._guard(page._on_click)(types.SimpleNamespace(ray_origin=cam.center, ray_direction=-cam.forward))
        assert page.msg.content.startswith("**error:**") and "hits no surface" in page.msg.content
        origin, direction = _ray_to(cam)
        page._guard(page._on_click)(types.SimpleNamespace(ray_origin=origin, ray_direction=direction))
        assert "dgs segment" in page.msg.content and page.view.value == "segmented"
        assert f"of {len(scene.cloud)} Gaussians" in page.sel_info.content
        # a frustum click snaps the view; viser's scene click of the same ray then leaves the selection alone
        client = types.SimpleNamespace(camera=types.SimpleNamespace(), atomic=contextlib.nullcontext)
        ray = types.SimpleNamespace(client=client, ray_origin=cam.center, ray_direction=tuple(-cam.forward))
        page._frustum_clicked(ray, 0)
        np.testing.assert_allclose(client.camera.position, cam.center)
        before = page.c.selection
        page._guard(page._on_click)(ray)
        assert page.c.selection is before and "snapped to training camera 0" in page.msg.content
    finally:
        page.stop()


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_cli_warns_on_public_host_and_checks_the_port(monkeypatch, capsys, scene):
    import decoupled_gaussian.view.server as server

    calls = []
    monkeypatch.setattr(server, "serve", lambda *a: calls.append(a))
    assert main(["view", str(scene.workspace), "--host", "0.0.0.0", "--port", "8123"]) == 0
    assert calls[0][:3] == (scene.workspace, "0.0.0.0", 8123)
    assert "no authentication" in capsys.readouterr().err
    assert main(["view", str(scene.workspace), "--port", "70000"]) == 2


def test_missing_viser_names_the_extra(monkeypatch):
    import sys

    from decoupled_gaussian.view.server import import_viser

    monkeypatch.setitem(sys.modules, "viser", None)
    with pytest.raises(UserError, match=r"decoupled-gaussian\[view\]"):
        import_viser()
