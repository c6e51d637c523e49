"""The default knock-off simulation's geometry: the room's floor of a capture, the fall's area and its length."""
from __future__ import annotations

import math

import numpy as np
import pytest

from decoupled_gaussian import demo
from decoupled_gaussian.io.ply import write_ply
from decoupled_gaussian.workspace import Workspace
from synthetic_restore import flat_cloud


def _turn(seed: int = 5) -> np.ndarray:
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def test_landing_time_is_the_ballistic_time():
    up = np.array([0.0, 0.0, 1.0])
    obj = np.array([[0.0, 0.0, 1.0]])
    assert demo._landing_time(obj, np.zeros(3), up, np.zeros(3), 1.0) == pytest.approx(math.sqrt(2 / 9.8))
    # thrown up at 1.2 m/s from 10 world units at 0.1 m each: the quadratic's root
    t = (1.2 + math.sqrt(1.2**2 + 2 * 9.8 * 1.0)) / 9.8
    assert demo._landing_time(10 * obj, up * 12.0, up, np.zeros(3), 0.1) == pytest.approx(t)


def test_fall_area_holds_the_object_the_landing_and_the_floor_whatever_the_up():
    obj = np.random.default_rng(0).uniform([-0.1, -0.1, 0.8], [0.1, 0.1, 1.0], (200, 3))
    push, edge, floor = np.array([2.0, 0.0, 1.0]), 0.5, np.zeros(3)
    z = demo._fall_area(obj, push, edge, floor, np.array([0.0, 0.0, 1.0]), 1.0)
    # z up: the box by hand; the landing, 2 m/s for the ballistic time, lies beyond 0.4 m past the edge
    flight = 2.0 * (1.0 + math.sqrt(1.0 + 2 * 9.8 * 0.9)) / 9.8
    assert z == pytest.approx([-0.2, flight + 0.1 + 0.1, -0.2, 0.2, -0.05, 1.4], abs=0.02)
    slow = demo._fall_area(obj, np.array([0.5, 0.0, 0.0]), edge, floor, np.array([0.0, 0.0, 1.0]), 1.0)
    assert slow[1] == pytest.approx(edge + 0.4 + 0.1, abs=0.02)  # a short flight: 0.4 m past the edge
    R = _turn()
    area = np.array(demo._fall_area(obj @ R.T, push @ R.T, edge, floor @ R.T, R[:, 2], 1.0))
    lo, hi = area[0::2], area[1::2]
    landing = (obj.mean(0) + np.array([flight, 0, 0])) * [1, 1, 0] + [0, 0, floor[2]]
    for p in np.vstack([obj, landing[None], floor[None]]) @ R.T:
        assert (p >= lo - 1e-9).all() and (p <= hi + 1e-9).all()


def test_room_floor_is_the_densest_level_below_the_support(tmp_path):
    R = _turn(2)
    rng = np.random.default_rng(1)
    top = np.c_[rng.uniform(-0.4, 0.4, (3000, 2)), np.zeros(3000)]
    a, zs = rng.uniform(0, 2 * np.pi, 3000), rng.uniform(-0.75, 0, 3000)
    sides = np.c_[0.4 * np.cos(a), 0.4 * np.sin(a), zs]  # spread over every height
    floor = np.c_[rng.uniform(-1.2, 1.2, (4000, 2)), np.full(4000, -0.75) + rng.normal(0, 0.003, 4000)]
    clutter = rng.uniform([-1.2, -1.2, -0.75], [1.2, 1.2, 0.6], (1500, 3))
    pts = np.vstack([top, sides, floor, clutter]) @ R.T + [0.3, -0.2, 1.0]
    normal = R[:, 2]
    offset = -float(normal @ [0.3, -0.2, 1.0])
    ws = Workspace(tmp_path / "ws")
    ws.segment.dir.mkdir(parents=True, exist_ok=True)
    write_ply(ws.segment.scene_ply, flat_cloud(pts, np.tile(normal, (len(pts), 1)), np.full((len(pts), 3), 0.5), 0.01))
    obj = np.c_[rng.uniform(-0.1, 0.1, (500, 2)), rng.uniform(0, 0.3, 500)] @ R.T + [0.3, -0.2, 1.0]
    point, n = demo.room_floor(ws, obj, normal, 1.0)
    np.testing.assert_allclose(n, normal)
    assert point @ normal + offset == pytest.approx(-0.75, abs=0.02)  # within a 2 cm bin
    # the point is under the object, on that level
    centre = obj.mean(0) - (obj.mean(0) @ normal + offset) * normal
    np.testing.assert_allclose(point - (point @ normal + offset) * normal, centre, atol=1e-9)
    # an object half a metre lower (as on a wall): the levels are taken from its own lowest point
    wall = obj - 0.5 * normal + 0.3 * R[:, 0]
    point, _ = demo.room_floor(ws, wall, normal, 1.0)
    assert point @ normal + offset == pytest.approx(-0.75, abs=0.02)
    # no level below the support holds enough: no floor
    write_ply(ws.segment.scene_ply, flat_cloud(np.vstack([top, sides]) @ R.T + [0.3, -0.2, 1.0],
                                               np.tile(normal, (6000, 1)), np.full((6000, 3), 0.5), 0.01))
    assert demo.room_floor(ws, obj, normal, 1.0) is None


def test_look_at_is_the_point_every_orbit_frame_looks_at():
    """The sim config's look_at, through parse_config and orbit_cameras: the point projects to the image centre
    in every frame, at the configured distance, while the orbit turns about it."""
    from decoupled_gaussian.cameras import Camera, look_at
    from decoupled_gaussian.simulate.config import parse_config
    from decoupled_gaussian.simulate.video import RenderOptions, orbit_cameras

    up, target = np.array([0.0, 0.0, 1.0]), np.array([1.5, -0.5, 0.2])
    reference = Camera("ref", 350.0, 350.0, 200.0, 133.0, 400, 266, look_at([0.0, -3.0, 1.0], [0.0, 0.0, 0.0], up))
    cfg = parse_config({"init_radius": 4.0, "init_elevation": 20.0, "move_camera": True, "delta_a": 3.0,
                        "look_at": target.tolist(), "frame_num": 30})
    cams = orbit_cameras(cfg.camera, 31, np.asarray(cfg.camera.look_at), up, 9.9, reference, RenderOptions())
    for cam in cams:
        uv, z = cam.project(target[None])
        np.testing.assert_allclose(uv[0], [200.0, 133.0], atol=1e-6)
        assert z[0] == pytest.approx(4.0)
    turned = np.degrees(np.arccos(np.clip((cams[0].center - target)[:2] @ (cams[-1].center - target)[:2]
                                          / np.linalg.norm((cams[0].center - target)[:2])
                                          / np.linalg.norm((cams[-1].center - target)[:2]), -1, 1)))
    assert turned == pytest.approx(90.0, abs=1e-6)


def test_launch_off_a_wall_is_a_gentle_push_straight_out_and_off_a_table_toward_its_near_edge(tmp_path):
    R = _turn(4)
    up = R[:, 2]
    rng = np.random.default_rng(2)
    ws = Workspace(tmp_path / "ws")
    ws.segment.dir.mkdir(parents=True, exist_ok=True)
    # a table top 0.8 long in x, 0.4 in y: from its centre the nearest edge lies along ±y
    top = np.c_[rng.uniform(-0.4, 0.4, 3000), rng.uniform(-0.2, 0.2, 3000), np.zeros(3000)] @ R.T
    write_ply(ws.segment.scene_ply, flat_cloud(top, np.tile(up, (len(top), 1)), np.full((len(top), 3), 0.5), 0.01))
    push, edge, off_wall = demo._launch_velocity(ws, np.zeros(3), up, 0.0, up, 0.1)
    assert not off_wall and push @ up == pytest.approx(12.0)  # 1.2 m/s up at 0.1 m a unit
    assert abs(push @ R[:, 1]) == pytest.approx(25.0, rel=0.01) and edge == pytest.approx(0.2, abs=0.01)
    # a wall whose normal is horizontal: 0.6 m/s along it, nothing up
    wall_normal = R[:, 0]
    push, edge, off_wall = demo._launch_velocity(ws, np.zeros(3), wall_normal, 0.0, up, 0.1)
    np.testing.assert_allclose(push, 6.0 * wall_normal, atol=1e-9)
    assert edge is None and off_wall


def test_the_kick_off_a_wall_carries_the_object_out_of_the_walls_reach():
    """0.6 m/s for 0.04 s moves 2.4 cm: 0.6 of a fox grid's 3.9 cm cell, within the 1.5 cells at which the wall's
    sticky nodes hold a particle. The kick lasts until the object is WALL_CLEARANCE_CELLS out; never below the
    table's 0.04 s."""
    cells = demo.WALL_CLEARANCE_CELLS
    assert demo.wall_kick_s(0.6, 0.039) == pytest.approx(cells * 0.039 / 0.6)
    assert 0.6 * demo.wall_kick_s(0.6, 0.039) >= 1.5 * 0.039 + 0.039  # out past the stencil, with a cell to spare
    assert demo.wall_kick_s(0.6, 0.001) == demo.KICK_S
