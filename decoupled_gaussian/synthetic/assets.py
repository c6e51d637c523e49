"""Meshes from ``pybullet_data`` or the user: OBJ and URDF parsing, and object names resolved to one mesh."""
from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import UserError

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
