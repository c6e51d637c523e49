"""The follow camera (issue 18): each frame's orbit camera moved along with the object's smoothed centre of mass.

The follow's maths against closed forms, then a cube in free fall through ``dgs simulate``: with the fixed camera
it leaves the middle of the frame, with ``"follow": true`` it stays where frame 0 shows it, and frame 0 is the
same image either way.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from decoupled_gaussian.cameras import Camera, look_at
from decoupled_gaussian.cli import main
from decoupled_gaussian.errors import UserError
from decoupled_gaussian.gaussians import GaussianCloud
from decoupled_gaussian.io.ply import read_ply, write_ply
from decoupled_gaussian.simulate.config import parse_config
from decoupled_gaussian.simulate.video import FOLLOW_TIME_S, FollowTarget, FrameCameras, follow_targets, shifted

G = 9.8


def test_constant_velocity_is_followed_without_lag_after_a_critically_damped_start():
    """At rest for 3 frames, then 2 units/s along x: the target trails by Δv·s·exp(−ωs), s the time since the
    start (critical damping's response to a velocity step), never passes the object and catches up."""
    dt, tau, v = 0.01, 0.04, np.array([2.0, 0.0, 0.0])
    t = np.arange(60) * dt
    s = np.clip(t - 3 * dt, 0, None)
    com = np.array([0.5, -1.0, 2.0]) + s[:, None] * v
    lag = (follow_targets(com, dt, tau) - com)[:, 0]
    np.testing.assert_allclose(lag, -2.0 * s * np.exp(-s / tau), atol=1e-12)
    assert (lag <= 0).all()  # behind the object, never ahead
    assert lag.min() == pytest.approx(-2.0 * tau / math.e)  # the peak, at s = τ (4 frames)
    assert abs(lag[-1]) < 1e-6


def test_free_fall_is_followed_with_a_lag_of_g_tau_squared():
    """From rest under gravity the error e = p − c obeys e'' + 2ωe' + ω²e = g: e(t) = gτ²(1 − (1 + ωt)e^{−ωt}).
    The follow takes c as moving linearly between frames, within g·dt²/8 of the parabola."""
    dt, tau = 0.02, FOLLOW_TIME_S
    t = np.arange(50) * dt
    com = np.zeros((50, 3))
    com[:, 2] = -0.5 * G * t**2
    lag = (follow_targets(com, dt, tau) - com)[:, 2]
    np.testing.assert_allclose(lag, G * tau**2 * (1 - (1 + t / tau) * np.exp(-t / tau)), atol=G * dt**2 / 8)
    # stepping frame by frame is the same follow
    follow = FollowTarget(com[0], dt, tau)
    np.testing.assert_allclose([follow.step(c)[2] for c in com[1:]], follow_targets(com, dt, tau)[1:, 2])


def _orbit() -> list[Camera]:
    w2c = look_at(np.array([0.0, -3.0, 1.0]), np.zeros(3), np.array([0.0, 0.0, 1.0]))
    return [Camera(f"frame_{f:04d}", 80.0, 80.0, 32.0, 24.0, 64, 48, w2c) for f in range(4)]


def test_frame_cameras_keep_the_orbit_pose_at_frame_0_and_its_orientation_after():
    orbit = _orbit()
    fixed = FrameCameras(orbit, follow=False, frame_dt=0.01)
    follow = FrameCameras(orbit, follow=True, frame_dt=0.01)
    coms = [np.array([0.0, 0.0, -z]) for z in (0.0, 0.01, 0.04, 0.09)]
    assert fixed.camera(0, coms[0]) is orbit[0] and follow.camera(0, coms[0]) is orbit[0]
    for f in (1, 2, 3):
        assert fixed.camera(f, coms[f]) is orbit[f]
        cam = follow.camera(f, coms[f])
        np.testing.assert_array_equal(cam.world_to_camera[:3, :3], orbit[f].world_to_camera[:3, :3])
        np.testing.assert_allclose(cam.center - orbit[f].center, follow.shifts[f], atol=1e-12)
    np.testing.assert_allclose(np.array(follow.shifts)[1:, 2], (follow_targets(np.array(coms), 0.01) - coms[0])[1:, 2])
    assert fixed.record() == {"mode": "orbit"}
    assert follow.record()["mode"] == "follow" and len(follow.record()["shift"]) == 4
    with pytest.raises(ValueError, match="frame order"):
        FrameCameras(orbit, follow=True, frame_dt=0.01).camera(1, coms[1])
    # a shifted camera sees a shifted point at the same pixel and depth
    p = np.array([[0.2, 0.1, -0.3]])
    uv, z = orbit[2].project(p)
    uv2, z2 = shifted(orbit[2], np.array([1.0, -2.0, 0.5])).project(p + [1.0, -2.0, 0.5])
    np.testing.assert_allclose(uv2, uv, atol=1e-9)
    np.testing.assert_allclose(z2, z, atol=1e-12)


def test_follow_key_is_a_boolean_defaulting_off():
    assert parse_config({}).camera.follow is False
    assert parse_config({"follow": True}).camera.follow is True
    assert parse_config({"follow": False}).camera.follow is False
    for bad in ("yes", 1, None, [True]):
        with pytest.raises(UserError, match=r"^config\.follow = .* must be true or false$"):
            parse_config({"follow": bad})


def test_a_bad_follow_value_is_one_line_from_the_cli(tmp_path, capsys):
    write_ply(tmp_path / "obj.ply", _bright_cube())
    (tmp_path / "sim.json").write_text(json.dumps({"follow": "on"}))
    rc = main(["--quiet", "simulate", "--object", str(tmp_path / "obj.ply"), "--config", str(tmp_path / "sim.json"),
               "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "follow = 'on' must be true or false" in err and len(err.splitlines()) == 1
    assert "Traceback" not in err


def _bright_cube() -> GaussianCloud:
    """A 0.16-unit lattice cube of near-white Gaussians: bright on the black background, so its pixels are found."""
    axes = [torch.arange(-0.08, 0.0801, 0.04)] * 3
    means = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3).float()
    n = len(means)
    sh = torch.zeros(n, 1, 3)
    sh[:, 0] = 1.5
    return GaussianCloud(means, torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(n, 1), torch.full((n, 3), -3.6),
                         torch.full((n,), 4.0), sh)


W = 64
FRAMES = 15
FRAME_DT = 0.02


def _centroids(frames: list[np.ndarray]) -> list[np.ndarray | None]:
    """Per image, the bright pixels' centroid (x, y) below the contact sheet's label rows; None when none are."""
    out = []
    for img in frames:
        lit = img[16:].astype(float).mean(-1) > 60
        ys, xs = np.nonzero(lit)
        out.append(None if len(xs) == 0 else np.array([xs.mean(), ys.mean() + 16]))
    return out


@pytest.fixture(scope="module")
def falling_cube(tmp_path_factory):
    """One free fall, 0.3 s (0.44 units, almost three cube heights), rendered with the fixed and the follow
    camera at 3 object sizes (no reference camera: 50° across 64 px); frame PLYs every frame."""
    import imageio.v2 as imageio

    tmp = tmp_path_factory.mktemp("fall")
    write_ply(tmp / "obj.ply", _bright_cube())
    runs = {}
    for follow in (False, True):
        cfg = {"material": "jelly", "E": 2e4, "nu": 0.3, "density": 200, "n_grid": 16, "substep_dt": 2e-3,
               "frame_dt": FRAME_DT, "frame_num": FRAMES, "g": [0, 0, -G], "follow": follow}
        (tmp / "sim.json").write_text(json.dumps(cfg))
        out = tmp / ("follow" if follow else "fixed")
        assert main(["--quiet", "simulate", "--object", str(tmp / "obj.ply"), "--config", str(tmp / "sim.json"),
                     "--out", str(out), "--ply-every", "1", "--width", str(W), "--height", str(W),
                     "--fall-depth", "4"]) == 0
        runs[follow] = {"video": [f for f in imageio.get_reader(out / "simulation.mp4")],
                        "sheet": imageio.imread(out / "contact_sheet.png"),
                        "summary": json.loads((out / "simulation.json").read_text()),
                        "com": np.stack([read_ply(out / "frames" / f"frame_{f:04d}.ply").means.double().mean(0).numpy()
                                         for f in range(FRAMES + 1)])}
    return runs


def test_the_fixed_camera_loses_the_falling_cube_and_the_follow_camera_keeps_it(falling_cube):
    fixed, follow = falling_cube[False], falling_cube[True]
    drop = fixed["com"][0, 2] - fixed["com"][-1, 2]
    assert drop == pytest.approx(0.5 * G * (FRAMES * FRAME_DT) ** 2, rel=0.05)  # it did fall freely
    assert fixed["summary"]["metrics"]["camera"] == {"mode": "orbit"}
    assert follow["summary"]["metrics"]["camera"]["mode"] == "follow"
    fixed_c, follow_c = _centroids(fixed["video"]), _centroids(follow["video"])
    # the fixed camera: the cube's image leaves the middle (or the frame): 37 px down at the end by ½gt²
    assert fixed_c[-1] is None or np.linalg.norm(fixed_c[-1] - fixed_c[0]) > 20
    # the follow camera: the cube stays where frame 0 has it, within the follow's lag g·τ² (≈ 2 px here) and 1 px
    # of video coding; the distance is 3 object sizes and the focal length 32 / tan 25° px
    distance = 3 * 0.16 * math.sqrt(3)
    bound = G * FOLLOW_TIME_S**2 * (W / 2 / math.tan(math.radians(25))) / distance + 1.0
    assert all(c is not None for c in follow_c)
    assert max(np.linalg.norm(c - follow_c[0]) for c in follow_c) < bound
    # frame 0 is the same image either way (the contact sheet's first tile is lossless)
    np.testing.assert_array_equal(fixed["sheet"][:W, :W], follow["sheet"][:W, :W])


def test_the_follow_shift_is_the_free_falls_closed_form_and_the_sheet_shows_the_videos_frames(falling_cube):
    follow = falling_cube[True]
    com = follow["com"]  # from the frame PLYs: each frame's particles, not the recorder's mass-weighted sum,
    recorded = np.array(follow["summary"]["metrics"]["centre_of_mass"])  # which moves with them in free fall
    np.testing.assert_allclose(recorded - recorded[0], com - com[0], atol=1e-5)
    shift = np.array(follow["summary"]["metrics"]["camera"]["shift"])
    t = np.arange(FRAMES + 1) * FRAME_DT
    tau = follow["summary"]["metrics"]["camera"]["follow_time_s"]
    lag = G * tau**2 * (1 - (1 + t / tau) * np.exp(-t / tau))  # test_free_fall_is_followed_with_…
    np.testing.assert_allclose(shift[:, 2], com[:, 2] - com[0, 2] + lag, atol=G * FRAME_DT**2 / 8 + 1e-4)
    np.testing.assert_allclose(shift[:, :2], 0.0, atol=1e-4)
    # the contact sheet's tiles are the video's frames: the cube at the same place in both
    picks = np.linspace(0, FRAMES, 8).round().astype(int)
    sheet = follow["sheet"]
    tiles = [sheet[r * W:(r + 1) * W, c * W:(c + 1) * W] for r in range(2) for c in range(4)]
    for k, tile in zip(picks, tiles):
        np.testing.assert_allclose(_centroids([tile])[0], _centroids([follow["video"][k]])[0], atol=0.5)


def test_the_knock_off_of_a_capture_follows_and_the_demos_does_not(tmp_path):
    """``dgs run`` on a capture builds its knock-off with ``follow`` on (its camera stays near the object, where the
    capture is reconstructed); the demo's generated scene, seen whole from its wide orbit, keeps it off."""
    from decoupled_gaussian import demo
    from decoupled_gaussian.presets import RunSize
    from test_simulate_stage import _workspace

    ws, _, _, scene, _ = _workspace(tmp_path, np.array([0.0, 0.0, 1.0]), d=-0.2)
    ws.segment.dir.mkdir(parents=True, exist_ok=True)
    write_ply(ws.segment.scene_ply, scene)
    capture = demo.knock_off_config(ws, RunSize(), capture=True, metres_per_unit=0.1)
    generated = demo.knock_off_config(ws, RunSize(), capture=False, metres_per_unit=0.1)
    assert parse_config(capture).camera.follow is True
    assert parse_config(generated).camera.follow is False
