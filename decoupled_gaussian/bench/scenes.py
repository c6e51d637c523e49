"""Synthetic decoupling scenes with ground truth, made with PyBullet (paper §5.3).

The paper's benchmark drops real objects into scenes with PyBullet and renders
them. We do the same with the meshes that ship in ``pybullet_data``: objects
fall onto a support (ground plane, table or tray) until at rest, then the CPU
TinyRenderer takes

* training views with the objects present (RGB, label masks, metric depth),
* the same views with the objects removed (scene restoration ground truth),
* novel views of the objects alone on a constant background (object ground truth),

and the posed meshes are kept as geometry ground truth. The world frame is
PyBullet's (metres, z up, gravity -z). Every body is built from its visual
mesh and collides with that same mesh (convex hull for the falling objects,
exact triangles for the static support), so the rendered surface is the
surface that touched the support.
"""
from __future__ import annotations

import math
import shutil
import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..cameras import OPENGL_TO_OPENCV, Camera, look_at
from ..errors import UserError
from ..io.atomic import atomic_write, write_json
from ..io.dataset import DATASET_FILE, write_dataset

SUPPORTS = ("plane", "table", "tray")

# Built-in objects: pybullet_data file and the rotation (x, y, z Euler degrees)
# that stands its mesh upright in our z-up world (the duck and torus are y-up).
OBJECT_ASSETS: dict[str, tuple[str, tuple[float, float, float]]] = {
    "duck": ("duck_vhacd.urdf", (90.0, 0.0, 0.0)),
    "teddy": ("teddy_vhacd.urdf", (0.0, 0.0, 0.0)),
    "bunny": ("bunny.obj", (0.0, 0.0, 0.0)),
    "soccerball": ("soccerball.urdf", (0.0, 0.0, 0.0)),
    "torus": ("torus/torus_textured.obj", (90.0, 0.0, 0.0)),
}
# Static scene parts per support (the ground plane is under the table and the tray).
SUPPORT_ASSETS: dict[str, tuple[str, ...]] = {
    "plane": ("plane.urdf",),
    "table": ("plane.urdf", "table/table.urdf"),
    "tray": ("plane.urdf", "tray/traybox.urdf"),
}

GRAVITY = (0.0, 0.0, -1.0)
SKY = (255, 255, 255)  # TinyRenderer's clear colour where no body is hit
OBJECT_BACKGROUND = (0, 0, 0)  # gt_object background colour (3DGS renders on black by default)
TIME_STEP = 1.0 / 240.0
REST_SPEED = 1e-3  # m/s, of the fastest point of a body
REST_STEPS = 50
MAX_SETTLE_STEPS = 12000  # 50 s of simulated time
COLLISION_MARGIN = 1e-4  # metres; Bullet's default pads hulls by millimetres, a visible gap
DROP_GAP = 0.005  # metres between the lowest object point and the support when released
LIGHT = dict(lightDirection=[0.4, -0.3, 1.0], lightColor=[1.0, 1.0, 1.0], lightDistance=10.0, shadow=0,
             lightAmbientCoeff=0.55, lightDiffuseCoeff=0.5, lightSpecularCoeff=0.05)
NEAR, FAR = 0.01, 100.0  # metres; the far plane clips the 200 m ground at the horizon


@dataclass
class SceneConfig:
    """One benchmark scene. The defaults make the small duck-on-a-table scene of ``dgs demo``."""

    objects: tuple[str, ...] = ("duck",)
    """Object names from pybullet_data (duck, teddy, bunny, soccerball, torus, random_urdfs/NNN) or OBJ/URDF paths."""
    support: str = "table"
    """What the objects rest on: 'plane' (textured ground), 'table' or 'tray' (both on the ground)."""
    views: int = 48
    """Number of training views, on rings around the objects at 15-60 degrees elevation."""
    novel_views: int = 16
    """Number of object ground-truth views, at poses outside the training set."""
    resolution: int = 128
    """Width and height of every image in pixels."""
    seed: int = 0
    """Seeds the yaw and placement of the objects."""
    object_scale: float = 1.0
    """Size multiplier: each object is scaled so its longest side is 0.2 m times this."""
    fov_deg: float = 50.0
    """Horizontal and vertical field of view of every camera."""
    fill: float = 0.4
    """Fraction of the frame the objects' bounding sphere spans (the issue asks for 30-50%)."""
    max_points: int = 20000
    """Size of the initial point cloud sampled from the training depth maps."""
    far_points: float = 0.25
    """Fraction of the initial points drawn from the far ground (beyond twice the orbit radius). Without
    them nothing seeds the checkered floor the low views see up to the horizon, and prepare leaves it
    white: 97% of the held-out error of the duck/table scene was there."""

    def validate(self) -> None:
        """Raise :class:`UserError` naming the flag of the first bad field."""
        if not self.objects or any(not str(o).strip() for o in self.objects):
            raise UserError("--objects: give at least one object name")
        if self.support not in SUPPORTS:
            raise UserError(f"--support must be one of {', '.join(SUPPORTS)}, got '{self.support}'")
        if self.views < 1:
            raise UserError(f"--views must be at least 1, got {self.views}")
        if self.novel_views < 0:
            raise UserError(f"--novel-views must be 0 or more, got {self.novel_views}")
        if not 16 <= self.resolution <= 2048:
            raise UserError(f"--res must be between 16 and 2048, got {self.resolution}")
        if not (math.isfinite(self.object_scale) and 0.05 <= self.object_scale <= 5.0):
            raise UserError(f"--object-scale must be between 0.05 and 5, got {self.object_scale}")
        if not 10.0 <= self.fov_deg <= 120.0 or not 0.05 <= self.fill <= 0.95:
            raise UserError("fov_deg must be in [10, 120] and fill in [0.05, 0.95]")
        if self.max_points < 1:
            raise UserError(f"max_points must be positive, got {self.max_points}")
        if not 0.0 <= self.far_points < 1.0:
            raise UserError(f"far_points must be in [0, 1), got {self.far_points}")


# ----------------------------------------------------------------------------- assets


@dataclass
class MeshPart:
    """One visual mesh of a URDF link (or a bare OBJ): file, scale and pose in the body frame."""

    path: Path
    scale: np.ndarray  # [3]
    rotation: np.ndarray  # [3, 3]
    origin: np.ndarray  # [3]
    rgba: tuple[float, float, float, float] | None = None
    source: str = ""  # how the meta file names it: "pybullet_data:duck_vhacd.urdf" or a path

    def vertices_faces(self) -> tuple[np.ndarray, np.ndarray]:
        """The part's triangles in its body frame: vertices ``[V, 3]``, faces ``[F, 3]``."""
        v, f = read_obj(self.path)
        return (v * self.scale) @ self.rotation.T + self.origin, f


def pybullet_data_dir() -> Path:
    try:
        import pybullet_data
    except ImportError:
        raise UserError("the benchmark scenes need the 'pybullet' package (pip install pybullet)") from None
    return Path(pybullet_data.getDataPath())


def read_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices ``[V, 3]`` and fan-triangulated faces ``[F, 3]`` of an OBJ file.

    Our own reader because Open3D's drops polygons with more than three
    corners (the soccer ball's); PyBullet's tinyobjloader fans them like this.
    """
    verts, faces = [], []
    try:
        lines = Path(path).read_text(errors="replace").splitlines()
    except OSError as e:
        raise UserError(f"{path}: cannot read mesh ({e.strerror})") from None
    for line in lines:
        if line.startswith("v "):
            verts.append([float(x) for x in line.split()[1:4]])
        elif line.startswith("f "):
            idx = [int(tok.split("/")[0]) for tok in line.split()[1:]]
            idx = [i - 1 if i > 0 else len(verts) + i for i in idx]
            faces.extend((idx[0], idx[k], idx[k + 1]) for k in range(1, len(idx) - 1))
    if not verts or not faces:
        raise UserError(f"{path}: no triangles in this OBJ file")
    return np.asarray(verts, np.float64), np.asarray(faces, np.int64)


def _floats(text: str | None, default: list[float]) -> np.ndarray:
    return np.asarray([float(x) for x in text.split()] if text else default, np.float64)


def urdf_mesh_parts(path: Path, source: str) -> list[MeshPart]:
    """The visual meshes of a URDF's links (origin, scale, colour). Non-mesh visuals are an error."""
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as e:
        raise UserError(f"{path}: not a readable URDF ({e})") from None
    colors = {m.get("name"): m.find("color") for m in root.iter("material")}
    parts = []
    for link in root.findall("link"):
        for vis in link.findall("visual"):
            mesh = vis.find("geometry/mesh")
            if mesh is None or not mesh.get("filename", "").lower().endswith(".obj"):
                raise UserError(f"{path}: every visual must be an OBJ mesh (other geometry is not supported)")
            origin = vis.find("origin")
            rpy = _floats(origin.get("rpy") if origin is not None else None, [0, 0, 0])
            xyz = _floats(origin.get("xyz") if origin is not None else None, [0, 0, 0])
            mat = vis.find("material")
            color = None if mat is None else (mat.find("color") if mat.find("color") is not None
                                               else colors.get(mat.get("name")))
            rgba = None if color is None else tuple(_floats(color.get("rgba"), [1, 1, 1, 1]).tolist())
            parts.append(MeshPart(path.parent / mesh.get("filename"), _floats(mesh.get("scale"), [1, 1, 1]),
                                  Rotation.from_euler("xyz", rpy).as_matrix(), xyz, rgba, source))
    if not parts:
        raise UserError(f"{path}: no visual meshes")
    return parts


def resolve_object(name: str) -> tuple[MeshPart, np.ndarray]:
    """The single mesh of an object name or path, and the rotation that stands it upright."""
    data = pybullet_data_dir()
    upright = np.eye(3)
    if name in OBJECT_ASSETS:
        rel, euler = OBJECT_ASSETS[name]
        path, source = data / rel, f"pybullet_data:{rel}"
        upright = Rotation.from_euler("xyz", euler, degrees=True).as_matrix()
    elif name.startswith("random_urdfs/"):
        num = name.split("/", 1)[1]
        path, source = data / "random_urdfs" / num / f"{num}.urdf", f"pybullet_data:{name}/{num}.urdf"
        if not path.exists():
            raise UserError(f"--object {name}: pybullet_data has random_urdfs/000 to random_urdfs/999")
    else:
        path, source = Path(name), name
        if path.suffix.lower() not in (".obj", ".urdf"):
            raise UserError(f"--object {name}: not a known name ({', '.join(OBJECT_ASSETS)}, "
                            "random_urdfs/NNN) nor an .obj/.urdf path")
        if not path.exists():
            raise UserError(f"--object {name}: no such file")
    if path.suffix.lower() == ".obj":
        return MeshPart(path, np.ones(3), np.eye(3), np.zeros(3), None, source), upright
    parts = urdf_mesh_parts(path, source)
    if len(parts) != 1:
        raise UserError(f"--object {name}: the URDF has {len(parts)} visual meshes; objects need exactly one")
    return parts[0], upright


# ----------------------------------------------------------------------------- physics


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
            obj = PlacedObject(str(name).strip(), part.source, body, verts - centre, f, float(rng.uniform(0, 2 * math.pi)))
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


# ----------------------------------------------------------------------------- cameras and rendering


def opengl_projection(cam: Camera, near: float = NEAR, far: float = FAR) -> np.ndarray:
    """OpenGL projection ``[4, 4]`` equivalent to the pinhole ``cam`` (row 0 of the image at the top)."""
    w, h = cam.width, cam.height
    return np.array([
        [2 * cam.fx / w, 0.0, 1 - 2 * cam.cx / w, 0.0],
        [0.0, 2 * cam.fy / h, 2 * cam.cy / h - 1, 0.0],
        [0.0, 0.0, -(far + near) / (far - near), -2 * far * near / (far - near)],
        [0.0, 0.0, -1.0, 0.0],
    ])


def opengl_depth_to_metric(zbuf: np.ndarray, near: float = NEAR, far: float = FAR) -> np.ndarray:
    """Camera z-depth in metres from an OpenGL [0, 1] depth buffer."""
    return far * near / (far - (far - near) * zbuf)


def ring_cameras(target: np.ndarray, distance: float, elevations_deg: np.ndarray, azimuths_deg: np.ndarray,
                 resolution: int, fov_deg: float) -> list[Camera]:
    """Pinhole cameras at the given elevations/azimuths around ``target``, looking at it."""
    f = 0.5 * resolution / math.tan(math.radians(fov_deg) / 2)
    cams = []
    for i, (el, az) in enumerate(zip(np.radians(elevations_deg), np.radians(azimuths_deg))):
        eye = target + distance * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        cams.append(Camera(f"{i:04d}", f, f, resolution / 2, resolution / 2, resolution, resolution,
                           look_at(eye, target, np.array([0.0, 0.0, 1.0]))))
    return cams


def training_poses(views: int) -> tuple[np.ndarray, np.ndarray]:
    """Elevations and azimuths (degrees) of the training views: 1-3 rings between 20 and 55 degrees."""
    rings = 1 if views < 12 else 2 if views < 24 else 3
    elevations = np.linspace(20.0, 55.0, rings) if rings > 1 else np.array([35.0])
    counts = [views // rings + (r < views % rings) for r in range(rings)]
    el = np.concatenate([np.full(n, e) for e, n in zip(elevations, counts)])
    az = np.concatenate([(np.arange(n) + r / rings) * 360.0 / n for r, n in enumerate(counts)])
    return el, az


def novel_poses(views: int, training_views: int) -> tuple[np.ndarray, np.ndarray]:
    """Object ground-truth poses: a spiral from -30 to 75 degrees elevation, golden-angle azimuths.

    They lie off the training rings (the elevations never repeat a ring's), and
    the low ones look at the object's underside, which no training view sees.
    """
    i = np.arange(views)
    el = -30.0 + 105.0 * (i + 0.5) / max(views, 1)
    az = 180.0 / max(training_views, 1) + i * 137.50776405
    return el, az % 360.0


def framing_distance(vertices: np.ndarray, target: np.ndarray, config: SceneConfig) -> float:
    """Orbit radius at which the objects' 2D bounding box spans ``config.fill`` of the frame.

    Starts from the bounding sphere (which overestimates) and rescales twice by
    the mean measured span over the training cameras; the span is nearly
    inversely proportional to the distance, so this converges quickly.
    """
    radius = float(np.linalg.norm(vertices - target, axis=1).max())
    distance = radius / math.sin(math.atan(config.fill * math.tan(math.radians(config.fov_deg) / 2)))
    for _ in range(3):
        cams = ring_cameras(target, distance, *training_poses(config.views), config.resolution, config.fov_deg)
        spans = [np.ptp(c.project(vertices)[0], axis=0).max() / config.resolution for c in cams]
        distance *= float(np.mean(spans)) / config.fill
        distance = max(distance, 1.5 * radius)  # never inside the objects
    return distance


def _render(p, client: int, cam: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """RGB ``[H, W, 3]`` uint8, z-depth ``[H, W]`` float32 metres (0 = nothing), body ids ``[H, W]`` (-1 = none)."""
    view = OPENGL_TO_OPENCV @ cam.world_to_camera
    # TinyRenderer samples at integer window coordinates (pixel corners, y up); shifting the
    # principal point by half a pixel puts its samples on our pixel centres (u + 0.5, v + 0.5).
    sampled = replace(cam, cx=cam.cx - 0.5, cy=cam.cy + 0.5)
    _, _, rgba, zbuf, seg = p.getCameraImage(
        cam.width, cam.height, view.T.reshape(-1).tolist(), opengl_projection(sampled).T.reshape(-1).tolist(),
        renderer=p.ER_TINY_RENDERER, physicsClientId=client, **LIGHT)
    shape = (cam.height, cam.width)
    rgb = np.asarray(rgba, np.uint8).reshape(*shape, 4)[..., :3].copy()
    seg = np.asarray(seg, np.int64).reshape(shape)
    depth = opengl_depth_to_metric(np.asarray(zbuf, np.float64).reshape(shape)).astype(np.float32)
    depth[seg < 0] = 0.0
    return rgb, depth, seg


def _set_visible(p, client: int, bodies: list[int], poses: dict[int, tuple], visible: bool) -> None:
    """Show bodies at their poses, or hide them far below the far plane (TinyRenderer has no per-body toggle)."""
    for b in bodies:
        pos, quat = poses[b] if visible else ((0.0, 0.0, -10 * FAR), (0.0, 0.0, 0.0, 1.0))
        p.resetBasePositionAndOrientation(b, pos, quat, physicsClientId=client)


# ----------------------------------------------------------------------------- writing


def _write_png(path: Path, image: np.ndarray) -> None:
    import imageio.v3 as iio

    with atomic_write(path) as f:
        f.write(iio.imwrite("<bytes>", image, extension=".png"))


def _write_npy(path: Path, array: np.ndarray) -> None:
    with atomic_write(path) as f:
        np.save(f, array)


def write_mesh_ply(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """A triangle mesh PLY (binary, float32 vertices), written atomically."""
    from plyfile import PlyData, PlyElement

    v = np.empty(len(vertices), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    v["x"], v["y"], v["z"] = np.asarray(vertices, np.float32).T
    fc = np.empty(len(faces), dtype=[("vertex_indices", "i4", (3,))])
    fc["vertex_indices"] = faces
    with atomic_write(path) as f:
        PlyData([PlyElement.describe(v, "vertex"), PlyElement.describe(fc, "face")]).write(f)


def _write_view_set(root: Path, cams: list[Camera], renders: list[tuple], labels: dict[int, int] | None,
                    background: tuple[int, int, int] | None, meta: dict, points=None, colors=None) -> None:
    """One dataset under ``root``: images/, depth/, masks/ (when ``labels`` maps body id -> label), dataset.json."""
    written = []
    for cam, (rgb, depth, seg) in zip(cams, renders):
        if background is not None:
            rgb = rgb.copy()
            rgb[seg < 0] = background
        cam = replace(cam, image_path=root / "images" / f"{cam.name}.png",
                      mask_path=None if labels is None else root / "masks" / f"{cam.name}.png")
        _write_png(cam.image_path, rgb)
        _write_npy(root / "depth" / f"{cam.name}.npy", depth)
        if labels is not None:
            mask = np.zeros(seg.shape, np.uint8)
            for body, label in labels.items():
                mask[seg == body] = label
            _write_png(cam.mask_path, mask)
        written.append(cam)
    sky = [c / 255 for c in (background or SKY)]  # training uses it as the colour behind all Gaussians
    # rendered under fixed lighting: every view has the same exposure, nothing for training to compensate
    write_dataset(root, written, points, colors, {**meta, "depth": "depth/{name}.npy", "background": sky,
                                                  "fixed_exposure": True})


def points_from_depth(cams: list[Camera], images: list[np.ndarray], depths: list[np.ndarray], max_points: int,
                      centre: np.ndarray, radius: float, rng: np.random.Generator, far_fraction: float = 0.0
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Coloured points ``[M, 3]``, ``[M, 3]`` uint8 back-projected from depth maps (no mesh is read).

    At most ``max_points`` are drawn at random, ``far_fraction`` of them among the pixels farther than
    ``radius`` from ``centre`` (the far ground) and the rest among the near ones.
    """
    pts, cols = [], []
    for cam, rgb, depth in zip(cams, images, depths):
        v, u = np.nonzero(depth > 0)
        z = depth[v, u].astype(np.float64)
        xc = np.stack([(u + 0.5 - cam.cx) / cam.fx * z, (v + 0.5 - cam.cy) / cam.fy * z, z], -1)
        c2w = cam.camera_to_world
        world = xc @ c2w[:3, :3].T + c2w[:3, 3]
        pts.append(world)
        cols.append(rgb[v, u])
    pts, cols = np.concatenate(pts), np.concatenate(cols)
    near = np.linalg.norm(pts - centre, axis=1) < radius
    quota = {True: max_points - int(far_fraction * max_points), False: int(far_fraction * max_points)}
    picks = []
    for side, n in quota.items():
        idx = np.nonzero(near == side)[0]
        picks.append(idx if len(idx) <= n else rng.choice(idx, n, replace=False))
    pick = np.sort(np.concatenate(picks))
    return pts[pick].astype(np.float32), cols[pick]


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

        renders = [_render(p, client, c) for c in train]
        _set_visible(p, client, object_bodies, poses, False)
        scene_renders = [_render(p, client, c) for c in train]
        _set_visible(p, client, object_bodies, poses, True)
        _set_visible(p, client, scene.support_bodies, poses, False)
        object_renders = [_render(p, client, c) for c in novel]

        meta = _scene_meta(config, scene, target, distance)
        rng = np.random.default_rng(config.seed + 1)
        points, colors = points_from_depth(train, [r[0] for r in renders], [r[1] for r in renders],
                                           config.max_points, target, 2.0 * distance, rng, config.far_points)
        _write_view_set(out_dir, train, renders, labels, None, {"benchmark_scene": meta}, points, colors)
        _write_view_set(out_dir / "gt_scene", train, scene_renders, None, None,
                        {"ground_truth": "the training views without the objects"})
        _write_view_set(out_dir / "gt_object", novel, object_renders, labels, OBJECT_BACKGROUND,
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
