"""The main job end to end: ``dgs demo`` on the built-in scene, ``dgs run`` on a user's capture.

Each step is one library call of a stage; a finished step (its main output
exists) is reused on a rerun unless ``force``. The demo clicks the duck as a
user would: at the pixel where the duck's centre projects in the first view.
"""
from __future__ import annotations

import json
import math
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import imageio.v2 as imageio
import numpy as np
import torch

from . import log
from .bench.runner import EvalConfig, Restored, load_case_data, object_metrics, scene_metrics
from .cameras import Camera, look_at, perpendicular
from .errors import UserError
from .io.atomic import atomic_path, write_json
from .io.images import load_image, write_contact_sheet
from .io.masks import MaskFolder
from .io.ply import read_ply
from .prepare.stage import prepare
from .presets import RunSize
from .render.helpers import render_sh
from .restore.stage import decouple_workspace
from .segment.masks import ClickGrabCut
from .segment.select import Click
from .segment.stage import segment
from .simulate.checks import stable_dt
from .simulate.config import parse_config
from .simulate.materials import Material
from .simulate.setup import derive_sim_space
from .simulate.stage import scale_of, simulate_stage, workspace_inputs
from .simulate.video import RenderOptions
from .synthetic.config import SceneConfig
from .synthetic.scene import make_scene
from .workspace import InFolder, Workspace


@dataclass(frozen=True)
class RunFolder:
    """What ``dgs demo`` and ``dgs run`` write to OUT: the workspace, the summary files, and the demo's scene."""

    dir: Path
    scene = InFolder("scene")
    """The generated dataset (``dgs demo`` only)."""
    workspace = InFolder("workspace")
    video = InFolder("demo.mp4")
    contact_sheet = InFolder("contact_sheet.png")
    report = InFolder("report.json")


def made_with(ws: Workspace, stages: tuple[str, ...], config: dict, metrics: dict | None = None) -> bool:
    """Whether the workspace's last run of ``stages`` had ``config`` and the ``metrics`` given (the clicks).

    Only what this run sets is compared: a key this run leaves to the stage (None: a resolved default, such as
    the background) or one the record predates (a field added since) is no difference, so a code update does
    not retrain; a preset or click that differs is. A workspace without that stage's entry reads as made
    otherwise."""
    entries = [e for e in ws.read_report()["stages"] if e["stage"] in stages]
    if not entries:
        return False
    last = entries[-1]
    return _agrees(last["config"], _as_json(config)) and \
        all(_as_json(last["metrics"].get(k)) == _as_json(v) for k, v in (metrics or {}).items())


def _agrees(recorded, wanted) -> bool:
    if isinstance(wanted, dict) and isinstance(recorded, dict):
        return all(k not in recorded or _agrees(recorded[k], v) for k, v in wanted.items() if v is not None)
    return wanted is None or recorded == wanted


def _as_json(value):
    return json.loads(json.dumps(value))


@dataclass
class StageTimer:
    """Runs named steps, skips finished ones made with the same settings, and records wall times for the summary."""

    force: bool = False
    timings: dict = field(default_factory=dict)

    def step(self, name: str, done: Path, run: Callable[[], object], made_as: Callable[[], bool] | None = None) -> None:
        """``run()`` unless ``done`` exists and ``made_as()`` (when given) says its run had this run's settings: a
        second ``dgs run`` with another click or preset must not reuse the first one's segmentation."""
        if done.exists() and not self.force:
            if made_as is None or made_as():
                log.info(f"{name}: reusing {done}", "dim")
                self.timings[name] = 0.0
                return
            log.info(f"{name}: {done} was made with other settings; running it again")
        log.info(name, "bold")
        t = time.time()
        run()
        self.timings[name] = round(time.time() - t, 2)


def click_on_object(ws: Workspace, centre: np.ndarray):
    """The click a user would make: the object centre's pixel in the first training view that sees it."""
    for i, cam in enumerate(ws.cameras()):
        uv, z = cam.project(centre[None])
        if z[0] > 0 and 0 <= uv[0, 0] < cam.width and 0 <= uv[0, 1] < cam.height:
            return Click(i, float(uv[0, 0]), float(uv[0, 1]))
    raise UserError("the object's centre is not inside any training view")


FALL_DEPTH = 6.0  # object heights of room below the duck in the sim area: the table's height and the floor


def knock_off_config(ws: Workspace, size: RunSize, floor: tuple | None = None, capture: bool = False,
                     metres_per_unit: float | None = None) -> dict:
    """A jelly duck launched sideways off the table, away from the table's centre, landing on the floor.

    The launch is a velocity enforced on every particle for the first 0.04 s
    (a kick independent of the object's mass; off a wall until it is clear of it,
    :func:`wall_kick_s`). The support plane and gravity come from the segment stage;
    the table's centre is the centroid of the scene Gaussians on the support plane.
    The config is in world units, with the
    scale the simulate stage would take (``metres_per_unit``, the dataset's, or its
    assumption about the object's height) written into it, so the launch is in m/s
    and gravity is 9.8 m/s² (the demo's scene is metric).

    The demo's generated scene is covered all round, so its camera orbits wide across the push. A
    ``capture`` is only reconstructed where its photos looked: the camera starts at the first training
    view's direction, elevation and distance (a little farther, to see the fall), turns slowly and pans to
    keep the object in view (``follow``) from where the photos were taken, and the frames are shorter; its
    floor is :func:`room_floor`, and with one the run lasts until the object has landed on it.
    """
    grid_lim = 1.0
    obj = read_ply(ws.restore.object_ply).means.double()
    obj_centre = obj.numpy().mean(0)
    normal, offset, gravity = ws.segment.support()
    up = -gravity
    metres, _ = scale_of(workspace_inputs(ws.root), obj, up, metres_per_unit)
    push, edge, off_wall = _launch_velocity(ws, obj_centre, normal, offset, up, metres)  # world units/s
    if capture and floor is None:
        floor = room_floor(ws, obj.numpy(), up, metres)
    area = None if floor is None or edge is None else _fall_area(obj.numpy(), push, edge, np.asarray(floor[0]), up,
                                                                  metres)
    if area is None:
        space = derive_sim_space(obj, torch.from_numpy(up), grid_lim, size.n_grid, fall_depth=FALL_DEPTH)
    else:  # as the simulate stage fits a sim_area
        corners = torch.cartesian_prod(*(torch.tensor(area[2 * i:2 * i + 2]) for i in range(3))).float()
        space = derive_sim_space(corners, torch.from_numpy(up).float(), grid_lim, size.n_grid, margin=0.0,
                                 fall_depth=0.0)
    cell_m = grid_lim / size.n_grid / space.scale * metres
    kick_s = wall_kick_s(float(np.linalg.norm(push)) * metres, cell_m) if off_wall else KICK_S
    # every particle, wherever the kick takes it: the box is centred on the start, the kick goes one way
    reach = float((obj.max(0).values - obj.min(0).values).max()) + 2 * kick_s * float(np.linalg.norm(push))
    ref = ws.cameras()[0].center - obj_centre
    if capture:  # azimuth 0 faces the reference camera (video.orbit_cameras)
        radius, azimuth, delta_a, frame_dt = 1.3 * float(np.linalg.norm(ref)), 0.0, 0.5, 0.01
        elevation = float(np.degrees(np.arcsin(np.clip(ref @ up / np.linalg.norm(ref), -1, 1))))
    else:  # table and floor in view; look across the push, from high and far enough to see the landing beside
        # the table (from 2.5x the reference's distance at 20 degrees the duck left the frame at its side)
        e1 = ref - (ref @ up) * up
        e1 /= np.linalg.norm(e1)
        azimuth = float(np.degrees(np.arctan2(push @ np.cross(up, e1), push @ e1))) - 90.0
        radius, elevation, delta_a, frame_dt = 5.0 * float(np.linalg.norm(ref)), 45.0, 2.0, 0.04
    bcs = [
        {"type": "bounding_box"},
        {"type": "enforce_particle_translation", "point": [float(v) for v in obj_centre], "size": [reach] * 3,
         "velocity": [float(v) for v in push], "start_time": 0.0, "end_time": kick_s},
    ]
    if floor is not None:  # a floor no training view saw (hidden under the table) as a planar collider
        bcs.append({"type": "surface_collider", "point": [float(v) for v in floor[0]],
                    "normal": [float(v) for v in floor[1]], "surface": "sticky"})
    frames = size.frames
    if capture and floor is not None:  # until it has landed, and a quarter second to settle
        landing = kick_s + LANDING_MARGIN * _landing_time(obj.numpy(), push, up, np.asarray(floor[0]), metres)
        frames = max(frames, math.ceil((landing + 0.25) / frame_dt))
    material = Material(model="jelly", E=2e5, nu=0.3, density=200.0)
    # finer grids need shorter steps (the elastic bound in metres); a frame holds a whole number of them
    substep_dt = frame_dt / math.ceil(round(frame_dt / min(4e-4, 0.9 * stable_dt(material, cell_m)), 9))
    return {
        **({} if area is None else {"sim_area": area}),
        "metres_per_unit": metres,
        "material": material.model, "E": material.E, "nu": material.nu, "density": material.density,
        "grid_lim": grid_lim, "n_grid": size.n_grid, "substep_dt": substep_dt, "frame_dt": frame_dt,
        "frame_num": frames,
        "boundary_conditions": bcs,
        "init_azimuthm": azimuth, "init_elevation": elevation, "init_radius": radius, "move_camera": True,
        "delta_a": delta_a,
        "follow": capture,  # a capture is seen only near its photos: the camera goes along with the object
    }


KICK_S = 0.04
"""Seconds the launch velocity is enforced on every particle (off a table; off a wall see :func:`wall_kick_s`)."""

WALL_CLEARANCE_CELLS = 2.5
"""Grid cells the kick off a wall carries the object out before it falls. The wall's Gaussians mark sticky
Dirichlet nodes, and a particle feels a node 1.5 cells away (the quadratic B-spline), so an object still within
that reach of the wall below it catches on it as it drops: the fox's head, pushed 2.4 cm (0.6 cell at 64³) off
its wall by a 0.04 s kick, fell 0.29 units and hung on the wall for the rest of the run."""


def wall_kick_s(speed_m_s: float, cell_m: float) -> float:
    """How long the kick off a wall lasts: :data:`KICK_S`, or as long as ``speed_m_s`` takes to carry the object
    :data:`WALL_CLEARANCE_CELLS` cells of ``cell_m`` metres out, whichever is longer."""
    return max(KICK_S, WALL_CLEARANCE_CELLS * cell_m / speed_m_s)


def _launch_velocity(ws: Workspace, obj_centre: np.ndarray, normal: np.ndarray, offset: float, up: np.ndarray,
                     metres_per_unit: float, speed: float = 2.5, lift: float = 1.2,
                     wall_speed: float = 0.6) -> tuple[np.ndarray, float | None, bool]:
    """World velocity (world units/s) of ``speed`` m/s toward the support's nearest edge plus ``lift`` m/s up,
    how far that edge is (world units; None off a wall or without support Gaussians), and whether the support
    is a wall.

    Off a wall the push is ``wall_speed`` m/s straight out, without lift: the photos of a wall-mounted object
    were taken close in front of it (the fox's from 0.28 m), and the table's 2.5 m/s with lift threw the fox's
    head over the camera, into the room no photo saw; at 0.6 m/s it drops down the wall in front of it.

    The nearest edge is the direction along the support plane in which its Gaussians (their 98th percentile,
    so a few floaters do not count) reach least far from the object. With g = 9.8 m/s² the duck flies
    2·lift/g = 0.24 s and 0.6 m: past the demo table's near edge (0.5 m from its centre, 1 m wide). The
    old "away from the table's centre" picked an arbitrary direction for a duck near the centre.
    """
    off_wall = normal - (normal @ up) * up  # a wall-mounted object (support not facing up) is pushed off the wall
    if np.linalg.norm(off_wall) > 0.5:  # already horizontal
        return off_wall / np.linalg.norm(off_wall) * wall_speed / metres_per_unit, None, True
    scene = read_ply(ws.segment.scene_ply).means.double().numpy()
    on_plane = scene[np.abs(scene @ normal + offset) < 0.01 / metres_per_unit]  # within 1 cm
    e1 = perpendicular(up)
    e1 /= np.linalg.norm(e1)
    edge = None
    if len(on_plane):
        angles = np.radians(np.arange(0.0, 360.0, 5.0))
        dirs = np.outer(np.cos(angles), e1) + np.outer(np.sin(angles), np.cross(up, e1))
        reach = np.percentile((on_plane - obj_centre) @ dirs.T, 98, axis=0)
        away, edge = dirs[int(np.argmin(reach))], float(reach.min())
    else:
        away = e1
    return (away * speed + up * lift) / metres_per_unit, edge, False


def _landing_time(obj: np.ndarray, push: np.ndarray, up: np.ndarray, floor_point: np.ndarray,
                  metres_per_unit: float) -> float:
    """Seconds until the launched object's centre, thrown up at ``push``'s vertical speed, comes down to the
    floor (ballistic, g = 9.8 m/s²)."""
    lift = float(push @ up) * metres_per_unit
    drop = float((obj.mean(0) - floor_point) @ up) * metres_per_unit
    return (lift + math.sqrt(lift**2 + 2 * 9.8 * max(drop, 0.0))) / 9.8


LANDING_MARGIN = 1.5
"""The run lasts this many times the free flight's landing time: what the object grazes on the way (the table's
edge, the bike beside the bonsai's table) slows it, and the bonsai, held 0.1 s at the edge, was still 0.25 units
above the floor when a run of exactly the free flight's length ended."""


def _up_frame(up: np.ndarray) -> np.ndarray:
    """Rows e1, e2, up ``[3, 3]``: world x and y made perpendicular to ``up`` (the identity for z up)."""
    e1 = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = e1 - (e1 @ up) * up
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(up, e1), up])


def _fall_area(obj: np.ndarray, push: np.ndarray, edge: float, floor_point: np.ndarray, up: np.ndarray,
               metres_per_unit: float) -> list:
    """The sim_area (world AABB) of a fall off the support: the object, its ballistic landing point (and at
    least 0.4 m past the support's edge) along the push, and the floor, laid out along ``up`` (the box's world
    bounds when up is not an axis).

    The derived area is a cube about the object, whose side walls stood 0.66 m out at 48³: the duck,
    landing 0.6 m out past the 0.5 m edge, struck the wall and bounced back onto the table. The bonsai,
    launched from a table 1.2 m high, flies 1.6 m: 0.4 m past the edge, it struck the wall at table height.
    """
    frame = _up_frame(up)
    o, p = obj @ frame.T, push @ frame.T
    room = 0.4 / metres_per_unit
    flat = p * np.array([1.0, 1.0, 0.0])
    flight = float(np.linalg.norm(flat)) * _landing_time(obj, push, up, floor_point, metres_per_unit)
    far = o.mean(0) + flat / np.linalg.norm(flat) * max(edge + room, flight + room / 4)
    pts = np.vstack([o, far[None]])
    lo, hi = pts.min(0) - room / 4, pts.max(0) + room / 4
    lo[2], hi[2] = float(floor_point @ up) - room / 8, o[:, 2].max() + room
    corners = np.stack(np.meshgrid(*zip(lo, hi), indexing="ij"), -1).reshape(-1, 3) @ frame
    return [float(v) for pair in zip(corners.min(0), corners.max(0)) for v in pair]


def room_floor(ws: Workspace, obj: np.ndarray, up: np.ndarray, metres_per_unit: float, bin_m: float = 0.02,
               min_count: int = 200) -> tuple[np.ndarray, np.ndarray] | None:
    """The floor under a capture's object, as (point, normal = ``up``): the densest level across ``up`` of the
    scene Gaussians more than half the object's height below its lowest point and within four object sizes
    of it; None when no level holds ``min_count`` of them.

    A capture's room floor is photographed all round the table (carpet, boards), so its Gaussians pile up at
    one height, while the table's sides and the room's furniture spread over many. Without it the object
    knocked off the table fell to the bottom of the simulation area. Levels are taken along gravity, not the
    support's normal, so an object on a wall finds the floor below it too.
    """
    scene = read_ply(ws.segment.scene_ply).means.double().numpy()
    h_obj = obj @ up
    h = scene @ up - h_obj.min()
    size = float((obj.max(0) - obj.min(0)).max())
    centre = obj.mean(0) - (obj.mean(0) @ up) * up
    lateral = scene - np.outer(scene @ up, up)
    near = (np.linalg.norm(lateral - centre, axis=1) < 4 * size) & (h < -0.5 * float(h_obj.max() - h_obj.min()))
    if near.sum() < min_count:
        return None
    width = bin_m / metres_per_unit
    values, counts = np.unique(np.floor(h[near] / width).astype(np.int64), return_counts=True)
    if counts.max() < min_count:
        return None
    level = (values[int(np.argmax(counts))] + 0.5) * width + h_obj.min()
    return centre + level * up, up.copy()


def _render_cloud(cloud, cam: Camera, background=(1.0, 1.0, 1.0), device: str = "cpu") -> np.ndarray:
    cloud = cloud.to(device)
    with torch.no_grad():
        img, _, _ = render_sh(cloud.means, cloud.quats, cloud.scales, cloud.opacities, cloud.sh, cam,
                              background=torch.tensor(background, dtype=torch.float32))
    return (img.clamp(0, 1).cpu().numpy() * 255).round().astype(np.uint8)  # to the host: a PNG (devices.py)


def write_demo_sheet(ws: Workspace, out: Path, video: Path, device: str = "cpu") -> Path:
    """Input view, selection overlay, restored scene, restored object from below, and 4 simulation frames."""
    # the first view with a mask: a training view (the held-out ones have none), so the overlay is its own
    # view's mask and the restored scene is shown where it was fitted
    masks = MaskFolder(ws.segment.masks)
    cam, mask_path = next((c, m) for c in ws.cameras() if (m := masks.find(c)) is not None)
    size = (cam.width, cam.height)
    image = (load_image(cam) * 255).round().astype(np.uint8)
    mask = cv2.resize(cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE), size, interpolation=cv2.INTER_NEAREST) > 0
    overlay = image.copy()
    overlay[mask] = (0.5 * overlay[mask] + 0.5 * np.array([255, 40, 40])).astype(np.uint8)
    # over the colour the scene was trained on, as the video is: a capture's is black, and white showed every
    # patch of room its photos never covered as a white blotch
    scene = _render_cloud(read_ply(ws.restore.scene_ply), cam, tuple(ws.background().tolist()), device)
    obj = read_ply(ws.restore.object_ply)
    pts = obj.means.double().numpy()
    centre, radius = pts.mean(0), float(np.linalg.norm(pts - pts.mean(0), axis=1).max())
    up = -ws.segment.support().gravity
    side = perpendicular(up)
    eye = centre - up * 2.5 * radius + side / np.linalg.norm(side) * 1.2 * radius
    below = Camera("below", cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height, look_at(eye, centre, side))
    under = _render_cloud(obj, below, (0.0, 0.0, 0.0), device)
    frames = [f for f in imageio.get_reader(str(video))]
    picks = [frames[int(round(i))] for i in np.linspace(0, len(frames) - 1, 4)]
    tile = (max(picks[0].shape[1], 128), max(picks[0].shape[0], 128))
    return write_contact_sheet(out, [image, overlay, scene, under] + picks, tile_size=tile)


def run_pipeline(dataset: Path, ws_dir: Path, size: RunSize, timer: StageTimer, click_for: Callable,
                 up: np.ndarray | None = None, sim_config: dict | None = None, downscale: int = 1,
                 seed: int = 0, floor: tuple | None = None, capture: bool = False, accept_poses: bool = False,
                 metres_per_unit: float | None = None, device: str = "cpu") -> Path:
    """prepare → segment (from a click) → decouple → simulate on one dataset, each on ``device``; returns the
    video path.

    ``click_for(workspace)`` gives the (positive, negative) clicks once the workspace is prepared
    (the demo computes one, ``dgs run`` takes the user's); ``capture`` picks the default sim's camera
    (:func:`knock_off_config`).
    """
    ws = Workspace(ws_dir, writable=True)
    prepare_config = size.prepare_config(seed)
    timer.step("prepare", ws.prepare.scene_ply, lambda: prepare(
        dataset, ws_dir, prepare_config, downscale=downscale, accept_poses=accept_poses, device=device),
        lambda: made_with(ws, ("prepare", "import-ply"), prepare_config.to_json()))
    clicks, negatives = click_for(ws)
    segment_config = size.segment_config(seed)

    def run_segment():
        log.info("clicking " + ", ".join(f"view {c.view} at ({c.x:.1f}, {c.y:.1f})" for c in clicks))
        segment(ws_dir, ClickGrabCut(clicks, negatives, out_dir=ws.segment.click_masks),
                segment_config, clicks=clicks,
                negatives=negatives, up=up, device=device)

    timer.step("segment", ws.segment.object_ply, run_segment, lambda: made_with(
        ws, ("segment",), segment_config.to_json(),
        {"clicks": [[c.view, c.x, c.y] for c in clicks], "negative_clicks": [[c.view, c.x, c.y] for c in negatives]}))
    decouple_config = size.decouple_config(seed)
    timer.step("decouple", ws.restore.object_ply, lambda: decouple_workspace(ws_dir, decouple_config, device=device),
               lambda: made_with(ws, ("decouple",), decouple_config.to_json()))
    video = ws.simulate.video
    cfg_json = sim_config or knock_off_config(ws, size, floor, capture, metres_per_unit)

    def run_simulate():
        write_json(ws.simulate.config, cfg_json)
        simulate_stage(parse_config(cfg_json, str(ws.simulate.config)), workspace=ws_dir,
                       render=RenderOptions(width=size.video_size,  # height: the training views' aspect
                                            background=tuple(ws.background().tolist())),
                       fall_depth=FALL_DEPTH, seed=seed, config_json=cfg_json, metres_per_unit=metres_per_unit,
                       device=device)

    timer.step("simulate", ws.simulate.summary, run_simulate,  # moved in last: the outputs are all there
               lambda: made_with(ws, ("simulate",), cfg_json))
    return video


def finish(out: RunFolder, ws: Workspace, dataset: Path, video: Path, timer: StageTimer, t0: float, size: RunSize,
           estimate: dict | None = None, device: str = "cpu") -> dict:
    """Copy the video to OUT, write the contact sheet, report.json, and return the summary."""
    with atomic_path(out.video) as tmp:
        shutil.copyfile(video, tmp)
    sheet = write_demo_sheet(ws, out.contact_sheet, video, device)
    summary = demo_summary(ws, dataset, out, sheet, timer.timings, time.time() - t0, size)
    if estimate is not None:
        summary["estimated_stage_s"] = {k: round(v, 1) for k, v in estimate.items()}
    write_json(out.report, summary)
    return summary


def run_demo(out: str | Path, size: RunSize | None = None, force: bool = False, seed: int = 0,
             device: str = "cpu") -> dict:
    """Generate the duck-on-table scene and run every stage on it on ``device``; returns the printed summary."""
    size = size or RunSize()
    out = RunFolder(Path(out))
    scene_dir, ws_dir = out.scene, out.workspace
    timer = StageTimer(force)
    t0 = time.time()
    scene_cfg = SceneConfig(objects=("duck",), support="table", views=size.views, novel_views=size.novel_views,
                            resolution=size.resolution, seed=seed)
    timer.step("scene", scene_dir / "dataset.json", lambda: make_scene(scene_dir, scene_cfg, overwrite=True))
    meta = json.loads((scene_dir / "gt_geometry" / "meta.json").read_text())
    box = meta["objects"][0]
    centre = (np.asarray(box["bbox_min"]) + np.asarray(box["bbox_max"])) / 2
    # PyBullet's ground is z = 0 (scene README): the floor below the table, which the views barely see
    video = run_pipeline(scene_dir, ws_dir, size, timer, lambda ws: ([click_on_object(ws, centre)], []), seed=seed,
                         floor=((0.0, 0.0, 0.0), (0.0, 0.0, 1.0)), device=device)
    return finish(out, Workspace(ws_dir), scene_dir, video, timer, t0, size, device=device)


def run_capture(dataset: str | Path, out: str | Path, click, up: np.ndarray | None = None,
                sim_config: dict | None = None, downscale: int = 1, size: RunSize | None = None,
                force: bool = False, seed: int = 0, estimate: dict | None = None, accept_poses: bool = False,
                metres_per_unit: float | None = None, device: str = "cpu") -> dict:
    """``dgs run``: the whole pipeline on a user's dataset from clicks (``click(ws) -> (clicks, negatives)``)."""
    size = size or RunSize()
    out = RunFolder(Path(out))
    timer = StageTimer(force)
    t0 = time.time()
    video = run_pipeline(Path(dataset), out.workspace, size, timer, click, up, sim_config, downscale, seed,
                         capture=True, accept_poses=accept_poses, metres_per_unit=metres_per_unit, device=device)
    return finish(out, Workspace(out.workspace), Path(dataset), video, timer, t0, size, estimate, device)


def _last_metrics(ws: Workspace, stage: str) -> dict:
    entries = [s for s in ws.read_report()["stages"] if s["stage"] == stage]
    return entries[-1]["metrics"] if entries else {}


def restoration_vs_truth(ws: Workspace, scene_dir: Path) -> dict | None:
    """The benchmark's scene and object metrics (``dgs bench run``'s) for the restored and the raw segmented
    clouds, when the dataset is a benchmark scene with ground truth; None for a user's capture."""
    if not (scene_dir / "gt_geometry" / "meta.json").exists():
        return None
    test_every = next((e["config"].get("test_every", 8) for e in reversed(ws.read_report()["stages"])
                       if e["stage"] == "prepare"), 8)  # the last preparation's: the one in the workspace
    data = load_case_data(scene_dir, ws.root, 1, test_every, ws.background().tolist())
    restored = ws.restore.read()
    methods = {"restored": Restored(restored.object, restored.interior, restored.scene),
               "raw": Restored(read_ply(ws.segment.object_ply), None, read_ply(ws.segment.scene_ply))}
    cfg = EvalConfig()
    return {name: {**scene_metrics(r, data, cfg), **object_metrics(r, data, cfg)} for name, r in methods.items()}


def demo_summary(ws: Workspace, scene_dir: Path, out: RunFolder, sheet: Path, timings: dict, wall: float,
                 size: RunSize) -> dict:
    prep = _last_metrics(ws, "prepare")
    seg = _last_metrics(ws, "segment")
    dec = _last_metrics(ws, "decouple")
    return {
        "wall_s": round(wall, 1),
        "stage_s": timings,
        "size": asdict(size),
        "heldout_psnr": prep.get("heldout_psnr"),
        "segment": {k: v for k, v in seg.items() if isinstance(v, (int, float, str)) or v is None},
        "decouple": {k: v for k, v in dec.items() if isinstance(v, (int, float, str)) or v is None},
        "vs_ground_truth": restoration_vs_truth(ws, scene_dir),
        "files": {
            "video": str(out.video), "contact_sheet": str(sheet), "report": str(out.report),
            "scene": str(scene_dir), "workspace": str(ws.root),
            "restored_object": str(ws.restore.object_ply),
            "restored_scene": str(ws.restore.scene_ply),
        },
    }


def format_summary(s: dict) -> str:
    lines = [f"demo finished in {s['wall_s']:.0f} s"]
    estimate = s.get("estimated_stage_s", {})
    lines += [f"  {name:<9} {t:7.1f} s" + (f"  (estimated {estimate[name]:.0f} s)" if name in estimate else "")
              for name, t in s["stage_s"].items()]
    if s["heldout_psnr"] is not None:
        lines.append(f"  held-out PSNR (prepare): {s['heldout_psnr']:.2f} dB")
    for key in ("segment", "decouple"):
        if s[key]:
            shown = ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}"
                              for k, v in list(s[key].items())[:8])
            lines.append(f"  {key}: {shown}")
    gt = s.get("vs_ground_truth")
    if gt:
        r, raw = gt["restored"], gt["raw"]
        lines.append(f"  vs ground truth (restored / raw segmented): scene PSNR in the object's dilated mask "
                     f"{r['scene_psnr_mask']:.2f} / {raw['scene_psnr_mask']:.2f} dB, object novel-view PSNR "
                     f"{r['object_psnr']:.2f} / {raw['object_psnr']:.2f} dB, object Chamfer (x1e-3 extent) "
                     f"{r['object_cd']:.2f} / {raw['object_cd']:.2f}")
    lines += [f"  {k}: {v}" for k, v in s["files"].items()]
    return "\n".join(lines)
