"""The simulate stage end to end (issue 11): BYO PLYs → MP4 + frame PLYs, cross-scene insertion, user errors."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from decoupled_gaussian.cli import main
from decoupled_gaussian.errors import UserError
from decoupled_gaussian.gaussians import GaussianCloud
from decoupled_gaussian.io.ply import read_ply, write_ply
from decoupled_gaussian.sh import eval_sh
from decoupled_gaussian.simulate.config import parse_config
from decoupled_gaussian.simulate.stage import Placement, SimObject, insert_objects, simulate_stage
from decoupled_gaussian.simulate.video import RenderOptions

G = 9.8


def lattice(lo, hi, h) -> torch.Tensor:  # [N, 3] points on a lattice filling the box [lo, hi]
    axes = [torch.arange(a + h / 2, b, h) for a, b in zip(lo, hi)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3).float()


def cloud_at(means: torch.Tensor, seed: int, degree: int = 1, log_scale: float = -4.0) -> GaussianCloud:
    gen = torch.Generator().manual_seed(seed)
    n = means.shape[0]
    return GaussianCloud(means, torch.randn(n, 4, generator=gen),
                         torch.full((n, 3), log_scale) + 0.1 * torch.randn(n, 3, generator=gen),
                         torch.full((n,), 3.0), 0.3 * torch.randn(n, (degree + 1) ** 2, 3, generator=gen))


def base_config(**kw) -> dict:
    cfg = {"material": "jelly", "E": 2e4, "nu": 0.3, "density": 200, "n_grid": 16, "substep_dt": 1e-3,
           "frame_dt": 0.01, "frame_num": 3, "init_azimuthm": 30, "init_elevation": 20}
    cfg.update(kw)
    return cfg


def test_byo_plys_write_mp4_and_frame_plys_that_round_trip_and_fall_along_g(tmp_path):
    """World y is up here (g = [0, -9.8, 0]): the object falls along −y by the discrete ½gt² (world units)."""
    import imageio.v2 as imageio

    obj = cloud_at(lattice((-0.1, 0.0, -0.1), (0.1, 0.2, 0.1), 0.04), seed=1)
    floor = cloud_at(lattice((-0.4, -0.2, -0.4), (0.4, -0.18, 0.4), 0.02), seed=2, degree=0, log_scale=-4.5)
    write_ply(tmp_path / "obj.ply", obj)
    write_ply(tmp_path / "scene.ply", floor)
    cfg_path = tmp_path / "sim.json"
    cfg_path.write_text(json.dumps(base_config(g=[0, -G, 0])))
    out = tmp_path / "out"
    rc = main(["--quiet", "simulate", "--object", str(tmp_path / "obj.ply"), "--scene", str(tmp_path / "scene.ply"),
               "--config", str(cfg_path), "--out", str(out), "--ply-every", "1", "--width", "32", "--height", "32"])
    assert rc == 0
    reader = imageio.get_reader(out / "simulation.mp4")
    frames = [f for f in reader]
    assert len(frames) == 4 and frames[0].shape == (32, 32, 3)
    assert min(f.astype(float).std() for f in frames) > 30  # object and floor drawn in every frame: 61.6 here

    plys = sorted((out / "frames").glob("frame_*.ply"))
    assert [p.name for p in plys] == [f"frame_{i:04d}.ply" for i in range(4)]
    first, last = read_ply(plys[0]), read_ply(plys[-1])
    torch.testing.assert_close(first.means, obj.means, atol=1e-5, rtol=0)
    torch.testing.assert_close(first.covariances, obj.covariances, atol=1e-7, rtol=1e-3)
    torch.testing.assert_close(first.sh, obj.sh, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(first.opacities, obj.opacities)

    n = 30  # 3 frames × 10 substeps; g is in world units/s², whatever the grid's scale
    drop = G * 1e-3**2 * n * (n + 1) / 2  # symplectic Euler: v_k = k g Δt, x_n = g Δt² n(n+1)/2
    shift = (last.means - first.means).double()
    np.testing.assert_allclose(shift[:, 1].numpy(), -drop, rtol=1e-3)
    assert float(shift[:, [0, 2]].abs().max()) < 1e-3 * drop
    torch.testing.assert_close(last.covariances, obj.covariances, atol=1e-7, rtol=1e-3)  # free fall: F = I


def test_official_config_keys_rotate_gravity_and_sim_area_and_offset_the_object(tmp_path, capsys):
    """An official DecoupledGaussian-style config: g and sim_area are given in the frame rotated by +90° about x,
    so world gravity is −y; z_offset moves the object first; the peers' viewer keys are reported as unused."""
    obj = cloud_at(lattice((-0.1, 0.5, -0.1), (0.1, 0.7, 0.1), 0.04), seed=3)
    write_ply(tmp_path / "obj.ply", obj)
    # In the rotated frame the object (after z_offset) spans z' = y ∈ [0.5, 0.7] and y' = −z ∈ [−0.15, 0.05];
    # the area below excludes the unrotated object (its world z is not in [0.3, 0.9]).
    official = base_config(g=[0, 0, -G], rotation_degree=[90.0], rotation_axis=[0], z_offset=0.05,
                           sim_area=[-0.5, 0.5, -0.5, 0.5, 0.3, 0.9], mpm_space_viewpoint_center=[1, 1, 1.1],
                           mpm_space_vertical_upward_axis=[0, 0, 1], show_hint=False)
    cfg = parse_config(official)
    assert cfg.unused_keys == ["mpm_space_viewpoint_center", "mpm_space_vertical_upward_axis", "show_hint"]
    np.testing.assert_allclose(cfg.world_up(), [0, 1, 0], atol=1e-12)
    res = simulate_stage(cfg, out=tmp_path / "o", objects=[tmp_path / "obj.ply"],
                         render=RenderOptions(width=32, height=32, ply_every=1))
    assert "not used" in capsys.readouterr().err
    first, last = read_ply(res.frame_plys[0]), read_ply(res.frame_plys[-1])
    torch.testing.assert_close(first.means, obj.means + torch.tensor([0.0, 0.0, 0.05]), atol=1e-5, rtol=0)
    n, scale = 30, res.metrics["world_to_sim"]["scale"]
    drop = G * 1e-3**2 * n * (n + 1) / 2 / scale  # the discrete ½gt², as in the test above
    shift = (last.means - first.means).double()
    np.testing.assert_allclose(shift[:, 1].numpy(), -drop, rtol=1e-3)
    assert float(shift[:, [0, 2]].abs().max()) < 1e-3 * drop
    with pytest.raises(UserError, match="sim_area"):  # the same area read in world axes misses the object
        simulate_stage(parse_config({k: v for k, v in official.items() if not k.startswith("rotation")}),
                       out=tmp_path / "o2", objects=[tmp_path / "obj.ply"])


@pytest.mark.parametrize("visualize", [False, True])
def test_particle_filling_fills_a_hollow_object_plys_volume(tmp_path, visualize):
    """particle_filling on a hollow sphere PLY: interior particles fill ~ its volume (sim-only or rendered)."""
    from synthetic_objects import sphere_gaussians

    centre, radius = np.array([0.0, 0.0, 0.3]), 0.1
    m, q, sc = sphere_gaussians(800, centre, radius)
    n = len(m)
    shell = GaussianCloud(torch.as_tensor(m).float(), torch.as_tensor(q).float(),
                          torch.log(torch.as_tensor(sc).float()), torch.full((n,), 4.0), torch.zeros(n, 1, 3))
    write_ply(tmp_path / "shell.ply", shell)
    cfg = base_config(frame_num=1, particle_filling={"n_grid": 128, "density_threshold": 2.0, "visualize": visualize})
    parsed = parse_config(cfg)
    assert parsed.unused_keys == ["particle_filling.n_grid", "particle_filling.density_threshold"]
    res = simulate_stage(parsed, out=tmp_path / "o", objects=[tmp_path / "shell.ply"],
                         render=RenderOptions(width=16, height=16, ply_every=1))
    added = res.metrics["rendered_gaussians"] - n if visualize else res.metrics["interior_points"]
    cell = 2 * radius * 1.0 / 64  # PhysGaussianFill's default: 64 cells along the box's longest side (≈ 2r)
    expect = 4 / 3 * math.pi * radius**3 / cell**3
    assert 0.6 * expect < added < 1.1 * expect
    plain = simulate_stage(parse_config(base_config(frame_num=1)), out=tmp_path / "p", objects=[tmp_path / "shell.ply"],
                           render=RenderOptions(width=16, height=16))
    assert plain.metrics["interior_points"] == 0 and plain.metrics["rendered_gaussians"] == n


@pytest.mark.parametrize("patch, key", [
    ({"rotation_degree": [90.0], "rotation_axis": [3]}, "rotation_axis"),
    ({"rotation_degree": [90.0, 0.0], "rotation_axis": [0]}, "rotation_axis"),
    ({"particle_filling": {"n_grid": 64, "densty_threshold": 1}}, "densty_threshold"),
    ({"mpm_space_viewpoint_center": [1, 1]}, "mpm_space_viewpoint_center"),
    ({"z_offset": "up"}, "z_offset"),
])
def test_bad_official_keys_are_named(patch, key):
    with pytest.raises(UserError, match=key):
        parse_config(base_config(**patch))


def _marker_object() -> GaussianCloud:
    """A small body with a base at the origin, a top (0, 0, h) and a nose along +x (source up is +z)."""
    pts = torch.cat([lattice((-0.05, -0.05, 0.0), (0.05, 0.05, 0.1), 0.025), torch.tensor([[0.12, 0.0, 0.05]])])
    return cloud_at(pts, seed=3, degree=2)


def _tilted_plane(normal: np.ndarray, d: float, seed: int) -> GaussianCloud:
    n = normal / np.linalg.norm(normal)
    e1 = np.cross(n, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    uv = np.stack(np.meshgrid(np.linspace(-0.6, 0.6, 40), np.linspace(-0.6, 0.6, 40)), -1).reshape(-1, 2)
    pts = uv[:, :1] * e1 + uv[:, 1:] * e2 - d * n
    return cloud_at(torch.tensor(pts, dtype=torch.float32), seed=seed, degree=0, log_scale=-4.0)


def test_inserted_object_rests_on_target_plane_at_the_pose_with_yaw_and_rotated_sh(tmp_path):
    n = np.array([0.2, -0.1, 1.0])
    n /= np.linalg.norm(n)
    d = -0.3  # plane nᵀx + d = 0
    obj = _marker_object()
    pose = np.array([0.1, 0.05, 0.9])  # above the plane: it is moved down onto it
    placed = {yaw: insert_objects([SimObject(obj)], np.array([0.0, 0.0, 1.0]), (n, d), Placement(tuple(pose), yaw, 1.5))
              for yaw in (0.0, 90.0)}
    for yaw, (o,) in placed.items():
        h = o.cloud.means.double().numpy() @ n + d
        assert h.min() == pytest.approx(0.0, abs=1e-5)  # resting on the plane, nothing below it
        c = o.cloud.means.double().numpy().mean(0)
        foot = c - (c @ n + d) * n  # the centroid's footprint on the plane
        np.testing.assert_allclose(foot, pose - (pose @ n + d) * n, atol=1e-5)  # the pose, projected on the plane
        pd = torch.cdist(o.cloud.means.double(), o.cloud.means.double())
        torch.testing.assert_close(pd, 1.5 * torch.cdist(obj.means.double(), obj.means.double()), atol=1e-5, rtol=0)
        top = o.cloud.means[h.argmax()].double().numpy()  # the source's top corner (max z), now highest along n
        lowest = o.cloud.means[h.argmin()].double().numpy()
        src_h = obj.means[:, 2].max() - obj.means[:, 2].min()
        assert (top - lowest) @ n == pytest.approx(1.5 * float(src_h), abs=1e-5)  # upright: source z is now n
    nose = {yaw: o.cloud.means[-1].double().numpy() - o.cloud.means[:-1].double().numpy().mean(0)
            for yaw, (o,) in placed.items()}
    np.testing.assert_allclose(nose[90.0], np.cross(n, nose[0.0]), atol=1e-5)  # yaw turns about the plane normal
    # SH rotate with the object: the colour seen along R·d equals the source colour seen along d.
    (o,) = placed[0.0]
    src = obj.means[-1] - obj.means[:-1].mean(0)
    R = torch.tensor(np.stack([nose[0.0] / 1.5, np.cross(n, nose[0.0] / 1.5), n]).T) @ torch.tensor(
        np.stack([src.double().numpy(), np.cross([0, 0, 1.0], src.double().numpy()), [0, 0, 1.0]]).T).inverse()
    dirs = torch.nn.functional.normalize(torch.randn(len(obj), 3, generator=torch.Generator().manual_seed(0)), dim=1)
    torch.testing.assert_close(eval_sh(o.cloud.sh, (dirs.double() @ R.T).float()), eval_sh(obj.sh, dirs),
                               atol=1e-4, rtol=1e-4)

    # Through the CLI path: RANSAC finds the plane of the target PLY and frame_0000 is the placed object.
    write_ply(tmp_path / "obj.ply", obj)
    write_ply(tmp_path / "target.ply", _tilted_plane(n, d, seed=4))
    cfg = parse_config(base_config(frame_num=1, g=[0, 0, -G]))
    res = simulate_stage(cfg, out=tmp_path / "ins", objects=[tmp_path / "obj.ply"], into=tmp_path / "target.ply",
                         placement=Placement(tuple(pose), 0.0, 1.5),
                         render=RenderOptions(width=32, height=32, ply_every=1))
    start = read_ply(res.frame_plys[0])
    torch.testing.assert_close(start.means, placed[0.0][0].cloud.means, atol=2e-3, rtol=0)  # RANSAC plane ≈ exact
    h = start.means.double().numpy() @ n + d
    assert h.min() > -2e-3  # starts above (on) the target plane


def test_requested_height_below_the_plane_is_refused():
    with pytest.raises(UserError, match="below the target's support plane"):
        insert_objects([SimObject(_marker_object())], np.array([0.0, 0.0, 1.0]), (np.array([0.0, 0.0, 1.0]), 0.0),
                       Placement((0.0, 0.0, -0.5), rest_on_plane=False))


def test_user_errors_name_the_key_or_flag(tmp_path, capsys):
    obj = cloud_at(lattice((-0.1, -0.1, 0.0), (0.1, 0.1, 0.2), 0.05), seed=5)
    write_ply(tmp_path / "obj.ply", obj)
    args = ["simulate", "--object", str(tmp_path / "obj.ply"), "--out", str(tmp_path / "o"), "--config"]
    for patch, key in [({"Young": 1e4}, "'Young'"), ({"nu": 0.5}, "nu"), ({"E": -1.0}, "E"),
                       ({"boundary_conditions": [{"type": "bounding_box", "sticky": 1}]}, "'sticky'")]:
        (tmp_path / "bad.json").write_text(json.dumps(base_config(**patch)))
        assert main(args + [str(tmp_path / "bad.json")]) == 2
        err = capsys.readouterr().err
        assert key in err and "bad.json" in err
    # A sim area that does not contain the object.
    cfg = parse_config(base_config(sim_area=[-1, 1, -1, 1, 0.1, 1]))
    with pytest.raises(UserError, match=r"sim_area .* does not contain the object"):
        simulate_stage(cfg, out=tmp_path / "o", objects=[tmp_path / "obj.ply"])
    with pytest.raises(UserError, match="--object-pose"):
        simulate_stage(parse_config(base_config()), out=tmp_path / "o", objects=[tmp_path / "obj.ply"],
                       into=tmp_path / "obj.ply")
    (tmp_path / "ok.json").write_text(json.dumps(base_config()))
    assert main(["simulate", "--object_path", str(tmp_path / "missing.ply"), "--output_path", str(tmp_path / "o"),
                 "--config", str(tmp_path / "ok.json")]) == 2
    assert "missing.ply" in capsys.readouterr().err


def test_sim_area_maps_into_the_grid_and_two_objects_share_it(tmp_path):
    """Two --object PLYs on one grid, each with its own material block; an explicit sim_area sets the scale."""
    a = cloud_at(lattice((-0.3, -0.1, 0.0), (-0.1, 0.1, 0.2), 0.05), seed=6)
    b = cloud_at(lattice((0.1, -0.1, 0.0), (0.3, 0.1, 0.2), 0.05), seed=7)
    write_ply(tmp_path / "a.ply", a)
    write_ply(tmp_path / "b.ply", b)
    cfg = parse_config(base_config(frame_num=1, g=[0, 0, -G], sim_area=[-0.5, 0.5, -0.5, 0.5, -0.3, 0.7],
                                   materials=[{"density": 100}, {"density": 400}]))
    res = simulate_stage(cfg, out=tmp_path / "o", objects=[tmp_path / "a.ply", tmp_path / "b.ply"],
                         render=RenderOptions(width=32, height=32, ply_every=1))
    m = res.metrics
    assert m["objects"] == ["a", "b"] and m["rendered_gaussians"] == len(a) + len(b)
    # The 1 m sim area fills the grid inside the walls: 16 cells minus 2·(3+1) → scale 0.5 sim units per metre.
    assert m["world_to_sim"]["scale"] == pytest.approx(0.5, rel=1e-6)
    assert len(read_ply(res.frame_plys[-1])) == len(a) + len(b)
    # Object k takes material block k: the centre of mass weights each object's volumes by its own density.
    from decoupled_gaussian.simulate.setup import SimSpace
    from decoupled_gaussian.simulate.solver import estimate_particle_volumes

    w2s = {k: torch.tensor(v) if isinstance(v, list) else v for k, v in m["world_to_sim"].items()}
    space = SimSpace(**w2s)
    both = torch.cat([a.means, b.means])
    vol = estimate_particle_volumes(space.to_sim(both), 1 / 16).double()
    mass = vol * torch.cat([torch.full((len(a),), 100.0), torch.full((len(b),), 400.0)]).double()
    expect = (mass[:, None] * both.double()).sum(0) / mass.sum()
    np.testing.assert_allclose(m["centre_of_mass_start"], expect.numpy(), atol=1e-5)
    swapped = (mass.flip(0)[:, None] * both.double()).sum(0) / mass.sum()
    assert abs(float(swapped[0] - expect[0])) > 0.05  # the check can tell the blocks apart
    n = 10  # one frame of 10 substeps in free fall: x_n = g Δt² n(n+1)/2 (symplectic Euler), in world units
    assert m["centre_of_mass_drop_along_gravity"] == pytest.approx(G * 1e-3**2 * n * (n + 1) / 2, rel=1e-3)


def _workspace(tmp_path, n: np.ndarray, d: float):
    """A workspace as restore + segment leave it: object, interior, scene on a tilted plane, support.json, cameras."""
    import imageio.v2 as imageio

    from decoupled_gaussian.cameras import Camera, look_at
    from decoupled_gaussian.io.atomic import write_json
    from decoupled_gaussian.io.dataset import write_dataset
    from decoupled_gaussian.simulate.setup import rotation_between
    from decoupled_gaussian.workspace import Workspace

    R = rotation_between(torch.tensor([0.0, 0.0, 1.0]), torch.tensor(n)).float()
    lift = torch.tensor(-d * n, dtype=torch.float32)  # a point on the plane
    # Object 0.08 above the plane (object-local z up), so it falls along −n before it lands.
    obj = cloud_at(lattice((-0.1, -0.1, 0.08), (0.1, 0.1, 0.28), 0.05), seed=8).transform(R, lift)
    interior = (lattice((-0.075, -0.075, 0.105), (0.075, 0.075, 0.255), 0.05) @ R.T + lift).numpy()
    scene = _tilted_plane(n, d, seed=9)
    root = tmp_path / "data"
    (root / "images").mkdir(parents=True)
    cams = []
    for i, eye in enumerate([np.array([1.5, 0.3, 1.4]), np.array([-1.2, 1.0, 1.2])]):
        imageio.imwrite(root / "images" / f"{i}.png", np.zeros((40, 48, 3), np.uint8))
        cams.append(Camera(f"{i}", 50.0, 50.0, 24.0, 20.0, 48, 40, look_at(eye, lift.numpy(), n),
                           image_path=root / "images" / f"{i}.png"))
    write_dataset(root, cams)
    ws = Workspace(tmp_path / "ws")
    ws.write_dataset_info(root, 1, 1.0)
    write_ply(ws.restore.object_ply, obj)
    write_ply(ws.restore.scene_ply, scene)
    np.save(ws.restore.interior, interior)
    write_json(ws.segment.support_json, {"plane": {"normal": n.tolist(), "offset": d},
                                         "gravity": (-n).tolist(), "object_bbox": {}})
    return ws, obj, interior, scene, cams


def test_workspace_run_uses_support_gravity_interior_points_and_reference_camera(tmp_path):
    import imageio.v2 as imageio

    from decoupled_gaussian.simulate.video import render_frame

    n = np.array([0.3, 0.2, 1.0])
    n /= np.linalg.norm(n)
    ws, obj, interior, scene, cams = _workspace(tmp_path, n, d=-0.2)
    cfg_path = tmp_path / "sim.json"
    cfg_path.write_text(json.dumps(base_config(default_camera_index=1, g=[0, 0, -G])))
    assert main(["--quiet", "simulate", str(ws.root), "--config", str(cfg_path), "--ply-every", "3"]) == 0
    out = ws.simulate.dir
    summary = json.loads((out / "simulation.json").read_text())["metrics"]
    assert summary["interior_points"] == len(interior) and summary["particles"] == len(obj) + len(interior)
    assert summary["scene_dirichlet_points"] > 0
    # Gravity comes from support.json (the tilted plane's normal), not from the config's g = −z.
    com0, com1 = np.array(summary["centre_of_mass_start"]), np.array(summary["centre_of_mass_end"])
    move = com1 - com0
    assert move @ -n / np.linalg.norm(move) > 0.999
    h0, h1 = summary["centre_of_mass_height_above_support"]
    assert h0 - h1 == pytest.approx(float(move @ -n), rel=1e-5)
    report = json.loads(ws.report_path.read_text())["stages"][-1]
    assert report["stage"] == "simulate" and report["config"]["default_camera_index"] == 1
    assert [p.name for p in sorted((out / "frames").glob("*.ply"))] == ["frame_0000.ply", "frame_0003.ply"]
    # No move_camera and no init_radius: every frame is the reference camera's view (camera 1 of the dataset).
    frame0 = imageio.get_reader(out / "simulation.mp4").get_data(0).astype(float)
    both = GaussianCloud.concat([scene.without_extras(), obj.without_extras()])
    expect = render_frame(both, cams[1], (0.0, 0.0, 0.0)).astype(float)
    other = render_frame(both, cams[0], (0.0, 0.0, 0.0)).astype(float)
    assert np.abs(frame0 - expect).mean() < 0.5 * np.abs(frame0 - other).mean()
    assert np.abs(frame0 - expect).mean() < 6.0  # H.264 at quality 8 on a 48×40 frame


def test_resting_object_touches_the_scene_surface_and_an_impulse_lifts_it_off(tmp_path):
    """Scene Dirichlet contact starts at the real surface: a resting cube neither floats nor is glued to it."""
    obj = cloud_at(lattice((-0.1, -0.1, 0.0), (0.1, 0.1, 0.2), 0.025), seed=10)
    floor = cloud_at(lattice((-0.4, -0.4, -0.01), (0.4, 0.4, 0.0), 0.01), seed=11, degree=0)  # top at z = −0.005
    write_ply(tmp_path / "obj.ply", obj)
    write_ply(tmp_path / "floor.ply", floor)
    # Segmentation leftovers: scene Gaussians inside the object must not pin it (the object owns those nodes).
    leak = cloud_at(lattice((-0.08, -0.08, 0.1), (0.08, 0.08, 0.2), 0.04), seed=12, degree=0)
    write_ply(tmp_path / "leaky.ply", GaussianCloud.concat([floor, leak]))
    area = [-0.4, 0.4, -0.4, 0.4, -0.2, 0.6]  # 0.8 m over 24 − 2·4 = 16 cells: one cell is 0.05 m
    cell = 0.05
    walls = [{"type": "bounding_box"}]
    common = dict(E=5e4, frame_dt=0.02, n_grid=24, g=[0, 0, -G], sim_area=area, metres_per_unit=1.0)

    def run(name, scene, **kw):
        cfg = parse_config(base_config(**common, **kw))
        return simulate_stage(cfg, out=tmp_path / name, objects=[tmp_path / "obj.ply"], scene=scene,
                              render=RenderOptions(width=16, height=16))

    rest = run("rest", tmp_path / "floor.ply", frame_num=10, boundary_conditions=walls)
    h_end = rest.metrics["centre_of_mass_end"][2] - (-0.005)
    assert 0.1 - cell < h_end < 0.1 + 0.5 * cell  # the centre (0.1 above its base) rests on the surface, ±< 1 cell
    kick = walls + [{"type": "object_impulse", "force": [0, 0, 400], "num_dt": 5}]  # 400 N on about 1.6 kg
    runs = {k: run(k, s, frame_num=3, boundary_conditions=kick).metrics
            for k, s in (("free", None), ("floor", tmp_path / "floor.ply"), ("leaky", tmp_path / "leaky.ply"))}
    rise = {k: -m["centre_of_mass_drop_along_gravity"] for k, m in runs.items()}
    assert rise["free"] > 0.5 * cell  # the kick lifts it by more than half a cell in 0.06 s ...
    assert rise["floor"] / rise["free"] > 0.9 and rise["leaky"] / rise["free"] > 0.9  # ... the floor hardly holds it
    assert runs["leaky"]["scene_points_inside_object"] == len(leak) and runs["floor"]["scene_points_inside_object"] == 0


def test_a_few_floaters_in_the_fall_do_not_stop_it_and_a_surface_there_does(tmp_path, monkeypatch):
    """Scene nodes that only a few Gaussians mark (floaters, leftovers of the object off its surface) are no
    boundary: a cube falls through five floaters hanging under it onto the floor below, as it falls with no
    floaters at all. The same floaters kept as boundary nodes (the rule off) catch it in mid-air; and a dense
    patch of surface in their place is a boundary still."""
    from decoupled_gaussian.simulate import stage as stage_module

    obj = cloud_at(lattice((-0.1, -0.1, 0.25), (0.1, 0.1, 0.45), 0.025), seed=20)
    floor = cloud_at(lattice((-0.4, -0.4, -0.01), (0.4, 0.4, 0.0), 0.01), seed=21, degree=0)
    floaters = cloud_at(torch.tensor([[x, y, 0.12] for x, y in ((0, 0), (-0.06, -0.06), (0.06, -0.06),
                                                                 (-0.06, 0.06), (0.06, 0.06))]), seed=22, degree=0)
    patch = cloud_at(lattice((-0.12, -0.12, 0.115), (0.12, 0.12, 0.125), 0.01), seed=23, degree=0)
    for name, cloud in (("obj", obj), ("floor", floor), ("floaters", GaussianCloud.concat([floor, floaters])),
                        ("patch", GaussianCloud.concat([floor, patch]))):
        write_ply(tmp_path / f"{name}.ply", cloud)
    common = dict(E=5e4, frame_dt=0.02, n_grid=24, g=[0, 0, -G], sim_area=[-0.4, 0.4, -0.4, 0.4, -0.2, 0.6],
                  metres_per_unit=1.0, frame_num=15, boundary_conditions=[{"type": "bounding_box"}])

    def lowest_centre(scene: str) -> tuple[float, dict]:
        m = simulate_stage(parse_config(base_config(**common)), out=tmp_path / scene, objects=[tmp_path / "obj.ply"],
                           scene=tmp_path / f"{scene}.ply", render=RenderOptions(width=16, height=16)).metrics
        return m["centre_of_mass_end"][2], m

    floor_z, _ = lowest_centre("floor")
    through, m = lowest_centre("floaters")
    assert floor_z < 0.15 and through == pytest.approx(floor_z, abs=0.01)  # landed on the floor in 0.3 s
    assert m["scene_points_sparse"] == len(floaters)
    caught, _ = lowest_centre("patch")
    assert caught > 0.2  # on the patch: a surface there holds it
    monkeypatch.setattr(stage_module, "SPARSE_NODE_SHARE", 0.0)
    held, m = lowest_centre("floaters")
    assert held > floor_z + 0.05 and m["scene_points_sparse"] == 0  # the floaters as boundary nodes catch it


def test_leftovers_just_under_the_object_are_its_own_when_the_support_lies_elsewhere(tmp_path):
    """A dense layer of scene Gaussians half a cell under a cube, far above the floor it will land on (the fox's
    faint leftovers under its snout, the wall its support): lowered, they marked the nodes below the cube's and
    held it up. With the support plane known they are the object's, and the cube falls to the floor; without
    it (bring-your-own PLYs) they stay the boundary they were."""
    from decoupled_gaussian.simulate.stage import SimInputs, SimObject, run

    obj = cloud_at(lattice((-0.1, -0.1, 0.25), (0.1, 0.1, 0.45), 0.025), seed=30)
    floor = cloud_at(lattice((-0.4, -0.4, -0.01), (0.4, 0.4, 0.0), 0.01), seed=31, degree=0)
    layer = cloud_at(lattice((-0.1, -0.1, 0.235), (0.1, 0.1, 0.245), 0.01), seed=32, degree=0)
    cfg = parse_config(base_config(E=5e4, frame_dt=0.02, n_grid=24, g=[0, 0, -G], metres_per_unit=1.0,
                                   sim_area=[-0.4, 0.4, -0.4, 0.4, -0.2, 0.6], frame_num=15,
                                   boundary_conditions=[{"type": "bounding_box"}]))
    scene = GaussianCloud.concat([floor, layer])
    up = np.array([0.0, 0.0, 1.0])

    def centre_end(plane) -> tuple[float, dict]:
        inputs = SimInputs([SimObject(obj)], scene, up, plane=plane)
        m = run(inputs, cfg, tmp_path / str(plane is not None), RenderOptions(width=16, height=16)).metrics
        return m["centre_of_mass_end"][2], m

    held, m = centre_end(None)
    assert held > 0.25 and m["scene_points_inside_object"] == 0  # sits on the lowered layer, a cell down
    fell, m = centre_end((up, 0.005))  # the floor's top, z = −0.005
    assert fell < 0.15 and m["scene_points_inside_object"] == len(layer)  # the layer went with the cube


def test_a_grid_beyond_the_memory_is_refused_before_the_stage_allocates(tmp_path, capsys):
    """The stage's own node-sized arrays (the scene's Dirichlet nodes) come before the solver's: n_grid 10000 with
    a scene ends in one line with the estimate, not in an allocation of terabytes."""
    from test_input_validation import refused

    obj = cloud_at(lattice((-0.1, -0.1, 0.0), (0.1, 0.1, 0.2), 0.05), seed=5)
    write_ply(tmp_path / "obj.ply", obj)
    write_ply(tmp_path / "floor.ply", cloud_at(lattice((-0.4, -0.4, -0.02), (0.4, 0.4, 0.0), 0.02), seed=2))
    (tmp_path / "sim.json").write_text(json.dumps(base_config(n_grid=10000, substep_dt=1e-6)))
    refused(capsys, ["simulate", "--object", tmp_path / "obj.ply", "--scene", tmp_path / "floor.ply", "--config",
                     tmp_path / "sim.json", "--out", tmp_path / "o"], "n_grid = 10000", "29.1 TB", "free")
    assert not (tmp_path / "o" / "simulation.json").exists()


def test_the_smallest_grid_without_walls_leaves_the_object_room(tmp_path):
    """n_grid 8 without a bounding box: the derived area keeps 2 cells from the sides (3 left it no room: a zero
    scale, then ZeroDivisionError), and the object falls the discrete ½gt² of 3 frames of 10 substeps."""
    write_ply(tmp_path / "obj.ply", cloud_at(lattice((-0.1, -0.1, 0.0), (0.1, 0.1, 0.2), 0.05), seed=5))
    res = simulate_stage(parse_config(base_config(n_grid=8, E=2e3, metres_per_unit=1.0)), out=tmp_path / "o",
                         objects=[tmp_path / "obj.ply"], render=RenderOptions(width=16, height=16))
    assert res.metrics["world_to_sim"]["scale"] > 0
    assert res.metrics["centre_of_mass_drop_along_gravity"] == pytest.approx(G * 1e-3**2 * 30 * 31 / 2, rel=1e-3)


def test_an_object_without_extent_is_named_not_the_camera_keys(tmp_path):
    """A 1-Gaussian object: nothing can be derived from its size, neither the simulation area (its scale went to
    1e9 and the CFL check blamed substep_dt) nor the orbit's distance (init_radius and delta_r were blamed). Given
    both, it simulates: one particle falls the discrete ½gt²."""
    write_ply(tmp_path / "one.ply", cloud_at(torch.tensor([[0.1, 0.2, 0.3]]), seed=1))
    one = [tmp_path / "one.ply"]
    render = RenderOptions(width=16, height=16)
    with pytest.raises(UserError) as e:
        simulate_stage(parse_config(base_config(metres_per_unit=1.0)), out=tmp_path / "o", objects=one, render=render)
    assert "1 point" in str(e.value) and "no extent" in str(e.value) and "sim_area" in str(e.value), str(e.value)
    area = dict(metres_per_unit=1.0, sim_area=[-0.5, 0.5, -0.5, 0.5, -0.5, 0.5])
    with pytest.raises(UserError) as e:
        simulate_stage(parse_config(base_config(**area)), out=tmp_path / "o", objects=one, render=render)
    message = str(e.value)
    assert "no extent" in message and "init_radius" in message and "delta_r" not in message, message
    res = simulate_stage(parse_config(base_config(**area, init_radius=1.0)), out=tmp_path / "o", objects=one,
                         render=render)
    assert res.metrics["centre_of_mass_drop_along_gravity"] == pytest.approx(G * 1e-3**2 * 30 * 31 / 2, rel=1e-3)
    with pytest.raises(UserError, match=r"init_radius = 1 \+ 2 x delta_r = -0\.5"):  # delta_r does shrink it to 0
        simulate_stage(parse_config(base_config(**area, init_radius=1.0, delta_r=-0.5, move_camera=True)),
                       out=tmp_path / "o", objects=one, render=render)


def test_a_pose_off_a_target_workspace_scene_is_refused_as_off_a_ply_scene(tmp_path):
    """--into a workspace checked the pose no more than it found 0 scene points under the object; now, as for a PLY,
    the scene must have Gaussians under the placed object. On the scene, the object lands on its Dirichlet nodes."""
    n = np.array([0.0, 0.0, 1.0])
    ws, *_ = _workspace(tmp_path, n, d=-0.2)  # the target: a 1.2-unit square plane at z = 0.2
    write_ply(tmp_path / "obj.ply", _marker_object())
    cfg = parse_config(base_config(frame_num=1, g=[0, 0, -G], metres_per_unit=1.0))
    far = dict(out=tmp_path / "far", objects=[tmp_path / "obj.ply"], into=ws.root,
               placement=Placement((10.0, 10.0, 0.2)), render=RenderOptions(width=16, height=16))
    with pytest.raises(UserError, match=r"--object-pose: no scene Gaussians of .*ws lie under the object"):
        simulate_stage(cfg, **far)
    res = simulate_stage(cfg, **{**far, "placement": Placement((0.1, 0.0, 0.2)), "out": tmp_path / "near"})
    assert res.metrics["scene_dirichlet_points"] > 0
    # the base rests on the plane: the lattice's centre of mass is 0.0375 above its lowest points
    assert res.metrics["centre_of_mass_height_above_support"][0] == pytest.approx(0.0375, abs=1e-3)


def test_an_impulse_box_off_the_object_is_named_as_written(tmp_path, capsys, monkeypatch):
    """World units: the box is written in world coordinates and named so, though the solver sees it in the grid."""
    from test_input_validation import refused

    monkeypatch.chdir(tmp_path)
    write_ply(tmp_path / "obj.ply", cloud_at(lattice((-0.1, -0.1, 0.0), (0.1, 0.1, 0.2), 0.05), seed=5))
    impulse = {"type": "particle_impulse", "force": [0, 0, 1], "point": [0.5, 0, 0.1], "size": [0.1, 0.1, 0.1],
               "num_dt": 2}
    for point, fragment in (([5, 0, 0.1], "entirely outside the simulation grid"),
                            ([0.3, 0, 0.1], "touches no particle at its start_time = 0 s")):
        (tmp_path / "sim.json").write_text(json.dumps(base_config(boundary_conditions=[{**impulse, "point": point}])))
        argv = ["simulate", "--object", tmp_path / "obj.ply", "--config", tmp_path / "sim.json", "--out", "o"]
        refused(capsys, argv, f"sim.json.boundary_conditions[0] (particle_impulse at point {point}", fragment)


def test_workspace_outputs_appear_together_and_keep_the_config_beside_them(tmp_path, monkeypatch):
    """WORKSPACE/simulate also keeps the sim.json dgs run and the viewer start from: a rerun replaces only the
    outputs, all of them (no frame of a longer run stays), and a run that fails midway leaves the previous whole."""
    from decoupled_gaussian.simulate import stage

    ws, *_ = _workspace(tmp_path, np.array([0.0, 0.0, 1.0]), d=-0.2)
    out = ws.simulate
    out.dir.mkdir()
    out.config.write_text(json.dumps(base_config(g=[0, 0, -G])))
    args = ["--quiet", "simulate", str(ws.root), "--config", str(out.config), "--ply-every", "1"]
    assert main(args) == 0 and len(out.frame_plys()) == 4
    before = {p.relative_to(out.dir): p.read_bytes() for p in out.dir.rglob("*") if p.is_file()}
    real = stage.write_ply

    def failing(path, cloud):
        if path.name == "frame_0002.ply":
            raise RuntimeError("disk full")
        real(path, cloud)

    monkeypatch.setattr(stage, "write_ply", failing)
    with pytest.raises(RuntimeError):
        main(args)
    assert {p.relative_to(out.dir): p.read_bytes() for p in out.dir.rglob("*") if p.is_file()
            and ".simulation.partial" not in p.parts} == before
    monkeypatch.undo()
    (tmp_path / "one.json").write_text(json.dumps(base_config(g=[0, 0, -G], frame_num=1)))
    assert main([*args[:4], str(tmp_path / "one.json"), *args[5:]]) == 0
    assert [p.name for p in out.frame_plys()] == ["frame_0000.ply", "frame_0001.ply"]
    assert json.loads(out.summary.read_text())["metrics"]["frames"] == 2
    assert json.loads(out.config.read_text())["frame_num"] == 3  # the config beside the outputs is kept
    assert sorted(p.name for p in out.dir.iterdir()) == sorted(["frames", "contact_sheet.png", "simulation.mp4",
                                                                "simulation.json", "sim.json", "record.json"])
