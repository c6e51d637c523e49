"""The follow camera (issue 18): each frame's orbit camera panned and tilted about its own centre, the horizon kept
level, so that the object's smoothed centre of mass stays where frame 0 shows it.

The follow's maths against closed forms, the pan/tilt against its geometry (the centre kept, the target at the
start pixel, no roll, the degenerate poses held), then a cube in free fall through ``dgs simulate``: with the fixed
camera it leaves the middle of the frame, with ``"follow": true`` it stays where frame 0 shows it, and frame 0 is
the same image either way.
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
from decoupled_gaussian.simulate.config import CameraConfig, parse_config
from decoupled_gaussian.simulate.video import (
    FOLLOW_TIME_S,
    FollowTarget,
    FrameCameras,
    PanTilt,
    RenderOptions,
    follow_targets,
    orbit_cameras,
)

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


UP = np.array([0.0, 0.0, 1.0])


def _orbit(frames: int = 4) -> list[Camera]:
    """A turning, descending orbit about a point beside the start (so the start pixel is off the image centre in
    both axes), level cameras as :func:`look_at` makes them."""
    cam = CameraConfig(init_azimuthm=20.0, init_elevation=25.0, init_radius=3.0, move_camera=True, delta_a=4.0,
                       delta_e=-2.0)
    return orbit_cameras(cam, frames, np.array([0.3, -0.2, 0.1]), UP, 3.0, None,
                         RenderOptions(width=64, height=48, fov_deg=60.0))


def _roll(camera: Camera) -> float:
    """The angle of the camera's right axis from the level right axis (forward × up), about the optical axis."""
    right, forward = camera.world_to_camera[0, :3], camera.forward
    level_right = np.cross(forward, UP) / np.linalg.norm(np.cross(forward, UP))
    return math.atan2(right @ np.cross(forward, level_right), right @ level_right)


DT = 0.03


def _a_fall_and_a_drift(frames: int) -> np.ndarray:
    t = np.arange(frames) * DT
    return np.array([0.3, -0.2, 0.1]) + np.stack([0.8 * t, -0.6 * t + 0.4 * t**2, -0.5 * G * t**2], -1)


def test_the_follow_camera_stays_put_and_turns_the_target_onto_the_start_pixel_without_roll():
    """Every frame: the orbit camera's centre; the follow target (recomputed from the track) projected at the
    pixel where that frame's orbit camera sees the frame-0 centre of mass, to 1e-6 px; the right axis horizontal.
    Frame 0 is the orbit camera itself, and without follow every frame is."""
    orbit = _orbit(12)
    coms = _a_fall_and_a_drift(12)
    targets = follow_targets(coms, DT)
    fixed = FrameCameras(orbit, follow=False, frame_dt=DT, up=UP)
    follow = FrameCameras(orbit, follow=True, frame_dt=DT, up=UP)
    turned = []
    assert fixed.camera(0, coms[0]) is orbit[0] and follow.camera(0, coms[0]) is orbit[0]
    for f in range(1, 12):
        assert fixed.camera(f, coms[f]) is orbit[f]
        cam = follow.camera(f, coms[f])
        np.testing.assert_allclose(cam.center, orbit[f].center, atol=1e-12)
        start_px, target_px = orbit[f].project(coms[:1])[0][0], cam.project(targets[f:f + 1])[0][0]
        assert np.linalg.norm(target_px - start_px) < 1e-6
        assert abs(cam.world_to_camera[0, :3] @ UP) < 1e-12  # no roll: the right axis stays horizontal
        turned.append(np.linalg.norm(orbit[f].project(targets[f:f + 1])[0][0] - start_px))
    assert max(turned) > 10  # the orbit alone would have lost it by that much
    assert fixed.record() == {"mode": "orbit"}
    rec = follow.record()
    assert rec["mode"] == "follow" and rec["follow_time_s"] == FOLLOW_TIME_S and rec["held_frames"] == []
    assert len(rec["pan_deg"]) == len(rec["tilt_deg"]) == 12 and rec["pan_deg"][0] == rec["tilt_deg"][0] == 0.0
    with pytest.raises(ValueError, match="frame order"):
        FrameCameras(orbit, follow=True, frame_dt=DT, up=UP).camera(1, coms[1])


def test_the_recorded_pan_and_tilt_are_the_cameras_heading_and_pitch_from_the_orbits():
    orbit = _orbit(8)
    coms = _a_fall_and_a_drift(8)
    follow = FrameCameras(orbit, follow=True, frame_dt=DT, up=UP)
    for f in range(8):
        cam = follow.camera(f, coms[f])
        fo, fc = orbit[f].forward, cam.forward
        pan = math.atan2(fc[1], fc[0]) - math.atan2(fo[1], fo[0])
        tilt = math.asin(fc[2]) - math.asin(fo[2])
        assert follow.pans[f] == pytest.approx(math.remainder(pan, 2 * math.pi), abs=1e-12)
        assert follow.tilts[f] == pytest.approx(tilt, abs=1e-9)
    assert max(abs(t) for t in follow.tilts) > math.radians(1)  # the fall tilts it down
    assert follow.record()["tilt_deg"] == [math.degrees(t) for t in follow.tilts]


def test_a_rolled_camera_keeps_its_roll_and_still_brings_the_target_to_the_start_pixel():
    """A reference camera is not level: its roll about the optical axis is kept, the pan and tilt act on the
    rest."""
    level = look_at(np.array([2.0, -2.0, 1.5]), np.zeros(3), UP)
    g = math.radians(17.0)
    roll = np.eye(4)
    roll[:2, :2] = [[math.cos(g), -math.sin(g)], [math.sin(g), math.cos(g)]]
    cam0 = Camera("ref", 70.0, 75.0, 30.0, 26.0, 64, 48, roll @ level)
    assert _roll(cam0) == pytest.approx(g) or _roll(cam0) == pytest.approx(-g)
    coms = _a_fall_and_a_drift(10)
    follow = FrameCameras([cam0] * 10, follow=True, frame_dt=DT, up=UP, time_s=0.03)
    targets = follow_targets(coms, DT, 0.03)
    start_px = cam0.project(coms[:1])[0][0]
    for f in range(10):
        cam = follow.camera(f, coms[f])
        assert _roll(cam) == pytest.approx(_roll(cam0), abs=1e-12)
        np.testing.assert_allclose(cam.center, cam0.center, atol=1e-12)
        assert np.linalg.norm(cam.project(targets[f:f + 1])[0][0] - start_px) < 1e-6


def test_no_level_pose_reaches_a_target_straight_above_or_below_or_at_the_camera_so_the_last_turn_is_held():
    """With τ → 0 the target is the centre of mass itself, so the track can be put where no pan/tilt applies:
    straight above the camera, at its centre, straight below; those frames keep the previous frame's pan and tilt
    (the orbit does not move here, so their cameras are the previous frame's) and are recorded as held."""
    cam0 = _orbit(1)[0]
    centre = cam0.center
    start = np.array([0.3, -0.2, 0.1])
    coms = [start, start + [0.0, 0.0, -0.2], centre + 0.7 * UP, centre, centre - 2.0 * UP, start + [0.05, 0, -0.3]]
    follow = FrameCameras([cam0] * len(coms), follow=True, frame_dt=0.01, up=UP, time_s=1e-6)
    cams = [follow.camera(f, c) for f, c in enumerate(coms)]
    assert follow.held == [2, 3, 4] and follow.record()["held_frames"] == [2, 3, 4]
    assert follow.tilts[1] < 0
    assert follow.pans[2:5] == [follow.pans[1]] * 3 and follow.tilts[2:5] == [follow.tilts[1]] * 3
    for f in (2, 3, 4):
        np.testing.assert_allclose(cams[f].world_to_camera, cams[1].world_to_camera, atol=1e-12)
    start_px = cam0.project(start[None])[0][0]
    for f in (1, 5):  # reachable again after the held frames
        assert np.linalg.norm(cams[f].project(np.asarray(coms[f])[None])[0][0] - start_px) < 1e-6
    # the other cases PanTilt declines: a start behind the camera, a target it would have to look past the
    # vertical for (a start ray above the image centre, the target below and behind), a camera looking straight down
    pt = PanTilt(UP)
    assert pt.angles(cam0, centre - 1.0 * cam0.forward, start) is None
    assert pt.angles(cam0, start, centre) is None
    eye = np.array([0.0, -3.0, 0.0])
    level = Camera("level", 50.0, 50.0, 32.0, 24.0, 64, 48, look_at(eye, np.zeros(3), UP))
    above_centre = eye + [0.0, 1.0, math.tan(math.radians(20))]  # 20° above the image centre
    steep = eye + [0.0, math.cos(math.radians(80)), -math.sin(math.radians(80))]  # 80° down: pitch −100° needed
    assert pt.angles(level, above_centre, steep) is None
    assert pt.angles(level, above_centre, eye + [0.0, 1.0, -math.tan(math.radians(60))]) is not None  # 80°: fine
    down = Camera("down", 50.0, 50.0, 32.0, 24.0, 64, 48, look_at(np.array([0.0, 0.0, 3.0]), np.zeros(3), [0, 1, 0]))
    assert pt.angles(down, np.array([0.1, 0.0, 0.0]), np.array([0.2, 0.0, 0.0])) is None
    assert pt.turned(down, 0.3, 0.1) is down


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
    # of video coding; the unmoved camera is 3 object sizes from the start (farther from the falling cube) and the
    # focal length 32 / tan 25° px
    distance = 3 * 0.16 * math.sqrt(3)
    bound = G * FOLLOW_TIME_S**2 * (W / 2 / math.tan(math.radians(25))) / distance + 1.0
    assert all(c is not None for c in follow_c)
    assert max(np.linalg.norm(c - follow_c[0]) for c in follow_c) < bound
    # frame 0 is the same image either way (the contact sheet's first tile is lossless)
    np.testing.assert_array_equal(fixed["sheet"][:W, :W], follow["sheet"][:W, :W])


def test_the_follow_tilt_is_the_free_falls_closed_form_and_the_sheet_shows_the_videos_frames(falling_cube):
    """The camera (3 object sizes along +x from the cube, level, looking at it) tilts down to the follow target,
    the centre of mass trailed by the free fall's lag gτ²(1 − (1 + t/τ)e^{−t/τ}) (test_free_fall_is_followed_…),
    and hardly pans: the recorded tilt is that target's change of elevation seen from the unmoved camera."""
    follow = falling_cube[True]
    com = follow["com"]  # from the frame PLYs: each frame's particles, not the recorder's mass-weighted sum,
    recorded = np.array(follow["summary"]["metrics"]["centre_of_mass"])  # which moves with them in free fall
    np.testing.assert_allclose(recorded - recorded[0], com - com[0], atol=1e-5)
    camera = follow["summary"]["metrics"]["camera"]
    t = np.arange(FRAMES + 1) * FRAME_DT
    tau = camera["follow_time_s"]
    lag = G * tau**2 * (1 - (1 + t / tau) * np.exp(-t / tau))
    centre = com[0] + [3 * 0.16 * math.sqrt(3), 0.0, 0.0]
    ray = recorded + lag[:, None] * [0.0, 0.0, 1.0] - centre
    elevation = np.degrees(np.arctan2(ray[:, 2], np.linalg.norm(ray[:, :2], axis=1)))
    distance = np.linalg.norm(ray, axis=1)
    np.testing.assert_allclose(camera["tilt_deg"], elevation - elevation[0],
                               atol=np.degrees((G * FRAME_DT**2 / 8 + 1e-4) / distance.min()))
    assert camera["tilt_deg"][-1] < -20  # it did look down after the cube
    # it pans only as much as tilting swings a ray off the image's centre column sideways: the particles' centre
    # of mass starts 0.01 to the side of the orbit's look-at point (the Gaussians' mean), α ≈ 0.7° from the axis
    side = math.atan2(abs(recorded[0, 1] - centre[1]), abs(recorded[0, 0] - centre[0]))
    tilt = np.radians(camera["tilt_deg"])
    swing = np.degrees(np.arctan(math.tan(side) / np.cos(tilt)) - side)
    assert (np.abs(camera["pan_deg"]) <= swing + 0.005).all() and swing.max() < 0.1
    assert camera["held_frames"] == []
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
