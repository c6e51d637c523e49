"""PyBullet settling: the support built from its meshes, the objects dropped onto it until at rest.

Every body collides with its visual mesh (convex hull for the falling objects,
exact triangles for the static support), so the rendered surface is the
surface that touched the support.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import UserError
from .assets import SUPPORT_ASSETS, MeshPart, pybullet_data_dir, read_obj, resolve_object, urdf_mesh_parts
from .config import SceneConfig

GRAVITY = (0.0, 0.0, -1.0)
TIME_STEP = 1.0 / 240.0
REST_SPEED = 1e-3  # m/s, of the fastest point of a body
REST_STEPS = 50
MAX_SETTLE_STEPS = 12000  # 50 s of simulated time
COLLISION_MARGIN = 1e-4  # metres; Bullet's default pads hulls by millimetres, a visible gap
DROP_GAP = 0.005  # metres between the lowest object point and the support when released


@dataclass
class PlacedObject:
    """A dynamic body: its mesh in the body frame and, once settled, its pose."""

    name: str
    source: str
    body: int
    vertices: np.ndarray  # [V, 3] body frame (origin at the centre of its bounding box)
    faces: np.ndarray  # [F, 3]
    yaw: float  # radians, drawn from the seed
    position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))

    @property
    def world_vertices(self) -> np.ndarray:
        return self.vertices @ self.rotation.T + self.position

    @property
    def object_to_world(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = self.rotation, self.position
        return m


@dataclass
class SettledScene:
    """A PyBullet world whose objects are at rest on the support."""

    client: int
    objects: list[PlacedObject]
    support_bodies: list[int]
    support_vertices: np.ndarray  # [V, 3] world
    support_faces: np.ndarray  # [F, 3]
    plane_point: np.ndarray  # [3] on the surface the objects rest on
    plane_normal: np.ndarray  # [3]
    steps: int  # simulation steps until at rest

    def close(self) -> None:
        import pybullet as p

        if p.isConnected(self.client):
            p.disconnect(self.client)


def _quat_xyzw(r: np.ndarray) -> list[float]:
    return Rotation.from_matrix(r).as_quat().tolist()


def _add_body(p, client: int, part: MeshPart, scale: np.ndarray, rotation: np.ndarray, offset: np.ndarray,
              mass: float) -> int:
    """A body whose visual and collision shapes are the same mesh (static: exact triangles)."""
    pose = dict(meshScale=scale.tolist(), physicsClientId=client)
    vis_kw = dict(pose, visualFramePosition=offset.tolist(), visualFrameOrientation=_quat_xyzw(rotation))
    if part.rgba is not None:
        vis_kw["rgbaColor"] = list(part.rgba)
    col_kw = dict(pose, collisionFramePosition=offset.tolist(), collisionFrameOrientation=_quat_xyzw(rotation))
    flat_z = _flat_height(part) if mass == 0 else None
    try:
        vis = p.createVisualShape(p.GEOM_MESH, fileName=str(part.path), **vis_kw)
        if flat_z is not None:
            # A flat ground: Bullet's exact plane, since 200 m triangles make resting bodies jitter.
            col = p.createCollisionShape(p.GEOM_PLANE, planeNormal=[0, 0, 1], collisionFramePosition=[0, 0, flat_z],
                                         physicsClientId=client)
        else:
            flags = p.GEOM_FORCE_CONCAVE_TRIMESH if mass == 0 else 0
            col = p.createCollisionShape(p.GEOM_MESH, fileName=str(part.path), flags=flags, **col_kw)
    except p.error as e:
        raise UserError(f"{part.path}: PyBullet could not load this mesh ({e})") from None
    if vis < 0 or col < 0:
        raise UserError(f"{part.path}: PyBullet could not load this mesh")
    body = p.createMultiBody(mass, col, vis, physicsClientId=client)
    p.changeDynamics(body, -1, collisionMargin=COLLISION_MARGIN, physicsClientId=client)
    return body


def _flat_height(part: MeshPart) -> float | None:
    """The height of a horizontal flat mesh (the ground), else None."""
    z = part.vertices_faces()[0][:, 2]
    return float(z[0]) if np.ptp(z) == 0 else None


def _build_support(p, client: int, support: str) -> tuple[list[int], np.ndarray, np.ndarray]:
    data = pybullet_data_dir()
    bodies, verts, faces, n = [], [], [], 0
    for rel in SUPPORT_ASSETS[support]:
        for part in urdf_mesh_parts(data / rel, f"pybullet_data:{rel}"):
            bodies.append(_add_body(p, client, part, part.scale, part.rotation, part.origin, 0.0))
            v, f = part.vertices_faces()
            verts.append(v)
            faces.append(f + n)
            n += len(v)
    return bodies, np.concatenate(verts), np.concatenate(faces)


def support_height(vertices: np.ndarray, faces: np.ndarray, xy: np.ndarray) -> float:
    """Height of the highest support triangle above ``xy`` (a vertical ray cast onto the mesh)."""
    tri = vertices[faces]  # [F, 3, 3]
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    det = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    ok = np.abs(det) > 1e-12
    det = np.where(ok, det, 1.0)
    u = ((xy[0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (xy[1] - a[:, 1])) / det
    v = ((b[:, 0] - a[:, 0]) * (xy[1] - a[:, 1]) - (xy[0] - a[:, 0]) * (b[:, 1] - a[:, 1])) / det
    inside = ok & (u >= 0) & (v >= 0) & (u + v <= 1)
    if not inside.any():
        raise UserError(f"the support has no surface below x={xy[0]:.3f}, y={xy[1]:.3f}")
    z = a[:, 2] + u * (b[:, 2] - a[:, 2]) + v * (c[:, 2] - a[:, 2])
    return float(z[inside].max())


def _layout(k: int, size: float, rng: np.random.Generator) -> np.ndarray:
    """``[k, 2]`` drop positions around the support's centre, spaced so objects do not overlap."""
    if k == 1:
        return np.zeros((1, 2))
    radius = 0.6 * size / math.sin(math.pi / k)
    angles = rng.uniform(0, 2 * math.pi) + 2 * math.pi * np.arange(k) / k
    return radius * np.stack([np.cos(angles), np.sin(angles)], -1)


def settle_scene(config: SceneConfig) -> SettledScene:
    """Drop the objects with a random yaw onto the support and step until they are at rest.

    At rest means no point of any object moved faster than 1e-3 m/s for 50
    consecutive steps. Close the returned scene when done.
    """
    config.validate()
    import pybullet as p

    rng = np.random.default_rng(config.seed)
    client = p.connect(p.DIRECT)
    try:
        p.resetSimulation(physicsClientId=client)
        p.setPhysicsEngineParameter(fixedTimeStep=TIME_STEP, deterministicOverlappingPairs=1,
                                    physicsClientId=client)
        p.setGravity(*(9.81 * np.asarray(GRAVITY)), physicsClientId=client)
        bodies, sv, sf = _build_support(p, client, config.support)
        size = 0.2 * config.object_scale
        centres = _layout(len(config.objects), size, rng)
        surface_z = support_height(sv, sf, np.zeros(2))
        objects = []
        for name, xy in zip(config.objects, centres):
            part, upright = resolve_object(str(name).strip())
            rot = upright @ part.rotation
            v, f = read_obj(part.path)
            extent = np.ptp((v * part.scale) @ rot.T, axis=0).max()
            factor = size / extent
            scale, origin = part.scale * factor, upright @ (factor * part.origin)
            verts = (v * scale) @ rot.T + origin
            centre = 0.5 * (verts.min(0) + verts.max(0))
            body = _add_body(p, client, part, scale, rot, origin - centre, 0.1)
            p.changeDynamics(body, -1, lateralFriction=0.8, rollingFriction=0.01, spinningFriction=0.01,
                             linearDamping=0.04, angularDamping=0.04, physicsClientId=client)
            obj = PlacedObject(str(name).strip(), part.source, body, verts - centre, f,
                               float(rng.uniform(0, 2 * math.pi)))
            obj.rotation = Rotation.from_euler("z", obj.yaw).as_matrix()
            drop_z = support_height(sv, sf, xy) + DROP_GAP - (obj.vertices @ obj.rotation.T)[:, 2].min()
            obj.position = np.array([xy[0], xy[1], drop_z])
            p.resetBasePositionAndOrientation(body, obj.position.tolist(), _quat_xyzw(obj.rotation),
                                              physicsClientId=client)
            objects.append(obj)
        steps = _step_until_rest(p, client, objects, config)
        for obj in objects:
            pos, quat = p.getBasePositionAndOrientation(obj.body, physicsClientId=client)
            obj.position, obj.rotation = np.asarray(pos), Rotation.from_quat(quat).as_matrix()
            if not any(c[2] in bodies for c in p.getContactPoints(bodyA=obj.body, physicsClientId=client)):
                raise UserError(f"--object {obj.name}: it came to rest without touching the {config.support} "
                                f"(try another --seed or a smaller --object-scale)")
        return SettledScene(client, objects, bodies, sv, sf, np.array([0.0, 0.0, surface_z]),
                            np.array([0.0, 0.0, 1.0]), steps)
    except BaseException:
        p.disconnect(client)
        raise


def _step_until_rest(p, client: int, objects: list[PlacedObject], config: SceneConfig) -> int:
    """Step until the fastest point of every object moved slower than 1e-3 m/s for 50 steps.

    A point's speed is bounded by |v| + |w| r (r: the farthest vertex from the
    centre of mass); using it, not |w| alone, keeps the sub-millimetre rocking
    of a flat-bottomed hull on its contact points from counting as motion.
    """
    reach = [float(np.linalg.norm(o.vertices, axis=1).max()) for o in objects]
    calm = 0
    for step in range(1, MAX_SETTLE_STEPS + 1):
        p.stepSimulation(physicsClientId=client)
        speeds = []
        for o, r in zip(objects, reach):
            lin, ang = p.getBaseVelocity(o.body, physicsClientId=client)
            speeds.append(np.linalg.norm(lin) + np.linalg.norm(ang) * r)
        calm = calm + 1 if max(speeds) < REST_SPEED else 0
        if calm >= REST_STEPS:
            return step
    raise UserError(f"--objects {','.join(config.objects)}: not at rest after {MAX_SETTLE_STEPS} steps "
                    f"(try another --seed)")
