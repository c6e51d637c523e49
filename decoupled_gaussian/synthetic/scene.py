"""One benchmark scene end to end: settle, frame, render and write its folder with the ground truth."""
from __future__ import annotations

import math
import shutil
from dataclasses import asdict
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import UserError
from ..io.atomic import write_json
from ..io.dataset import DATASET_FILE
from ..io.mesh import write_mesh_ply
from .config import SceneConfig
from .physics import GRAVITY, SettledScene, settle_scene
from .render import FAR, NEAR, points_from_depth, render_view, set_visible
from .rigs import framing_distance, novel_poses, ring_cameras, training_poses
from .write import write_view_set

OBJECT_BACKGROUND = (0, 0, 0)  # gt_object background colour (3DGS renders on black by default)


def _prepare_out_dir(out_dir: Path, overwrite: bool) -> None:
    if out_dir.exists() and any(out_dir.iterdir()):
        if not overwrite:
            raise UserError(f"{out_dir}: folder is not empty (pass --overwrite to replace a scene there)")
        if not (out_dir / DATASET_FILE).exists():
            raise UserError(f"{out_dir}: --overwrite only replaces a previous scene (no {DATASET_FILE} there)")
        for sub in ("images", "masks", "depth", "gt_scene", "gt_object", "gt_geometry"):
            shutil.rmtree(out_dir / sub, ignore_errors=True)
    out_dir.mkdir(parents=True, exist_ok=True)


def make_scene(out_dir: str | Path, config: SceneConfig | None = None, overwrite: bool = False) -> Path:
    """Make one benchmark scene under ``out_dir`` and return that folder.

    Layout (see README "Benchmark scene format"): a training dataset
    (``dataset.json``, ``images/``, ``masks/``, ``depth/``, ``points3d.ply``),
    ``gt_scene/`` and ``gt_object/`` datasets, and ``gt_geometry/`` meshes + meta.
    """
    import pybullet as p

    config = config or SceneConfig()
    config.validate()
    out_dir = Path(out_dir)
    _prepare_out_dir(out_dir, overwrite)
    scene = settle_scene(config)
    try:
        client, objects = scene.client, scene.objects
        all_verts = np.concatenate([o.world_vertices for o in objects])
        target = 0.5 * (all_verts.min(0) + all_verts.max(0))
        distance = framing_distance(all_verts, target, config)
        train = ring_cameras(target, distance, *training_poses(config.views), config.resolution, config.fov_deg)
        novel = ring_cameras(target, distance, *novel_poses(config.novel_views, config.views),
                             config.resolution, config.fov_deg)
        object_bodies = [o.body for o in objects]
        labels = {o.body: i + 1 for i, o in enumerate(objects)}
        poses = {b: p.getBasePositionAndOrientation(b, physicsClientId=client)
                 for b in object_bodies + scene.support_bodies}

        ss = config.supersample
        renders = [render_view(p, client, c, ss) for c in train]
        set_visible(p, client, object_bodies, poses, False)
        scene_renders = [render_view(p, client, c, ss) for c in train]
        set_visible(p, client, object_bodies, poses, True)
        set_visible(p, client, scene.support_bodies, poses, False)
        object_renders = [render_view(p, client, c, ss, OBJECT_BACKGROUND) for c in novel]

        meta = _scene_meta(config, scene, target, distance)
        rng = np.random.default_rng(config.seed + 1)
        points, colors = points_from_depth(train, [r[0] for r in renders], [r[1] for r in renders],
                                           config.max_points, target, 2.0 * distance, rng, config.far_points)
        write_view_set(out_dir, train, renders, labels, None, {"benchmark_scene": meta}, points, colors)
        write_view_set(out_dir / "gt_scene", train, scene_renders, None, None,
                       {"ground_truth": "the training views without the objects"})
        write_view_set(out_dir / "gt_object", novel, object_renders, labels, OBJECT_BACKGROUND,
                       {"ground_truth": "the objects alone", "background_rgb": list(OBJECT_BACKGROUND)})
        geo = out_dir / "gt_geometry"
        for i, o in enumerate(objects):
            write_mesh_ply(geo / f"object_{i}.ply", o.world_vertices, o.faces)
        write_mesh_ply(geo / "support.ply", scene.support_vertices, scene.support_faces)
        write_json(geo / "meta.json", meta)
    finally:
        scene.close()
    return out_dir


def _scene_meta(config: SceneConfig, scene: SettledScene, target: np.ndarray, distance: float) -> dict:
    """``gt_geometry/meta.json``: poses, support plane, gravity, boxes, scale, seed."""
    objs = []
    for i, o in enumerate(scene.objects):
        wv = o.world_vertices
        lo, hi = wv.min(0), wv.max(0)
        objs.append({
            "label": i + 1,
            "name": o.name,
            "source": o.source,
            "mesh": f"object_{i}.ply",
            "object_to_world": o.object_to_world.tolist(),
            "position": o.position.tolist(),
            "quaternion_wxyz": np.roll(Rotation.from_matrix(o.rotation).as_quat(), 1).tolist(),
            "drop_yaw_deg": math.degrees(o.yaw),
            "bbox_min": lo.tolist(),
            "bbox_max": hi.tolist(),
            "height": float(hi[2] - lo[2]),
            "rest_gap": float(((wv - scene.plane_point) @ scene.plane_normal).min()),
        })
    return {
        "format": "decoupled-gaussian-scene-gt",
        "version": 1,
        "seed": config.seed,
        "units": "metres",
        "scene_scale": 1.0,
        "gravity": list(GRAVITY),
        "support": {"name": config.support, "mesh": "support.ply", "plane_point": scene.plane_point.tolist(),
                    "plane_normal": scene.plane_normal.tolist()},
        "objects": objs,
        "cameras": {"target": target.tolist(), "distance": distance, "fov_deg": config.fov_deg,
                    "fill": config.fill, "near": NEAR, "far": FAR},
        "settle_steps": scene.steps,
        "config": {**asdict(config), "objects": list(config.objects)},
    }
