"""3DGS PLY files in the INRIA layout, read and written byte-for-byte compatibly.

Layout (one ``vertex`` element, float32 fields in this order)::

    x y z nx ny nz f_dc_0..2 f_rest_0..f_rest_{3(K-1)-1} opacity scale_0..2 rot_0..3 [extras...]

``f_rest`` is channel-major (all R coefficients, then G, then B), the SH degree
follows from its count, opacity and scales are stored pre-activation (logit,
log), ``rot`` is a wxyz quaternion. Non-zero normals are kept as the extra
channel ``normals``; other unknown fields are kept as extras: ``name_0..name_k``
become one ``[N, k+1]`` channel ``name``, a lone ``name`` a ``[N]`` channel.

We parse the header ourselves rather than through plyfile so that every
malformed file (user input) ends in one :class:`UserError` naming the file and
the problem, and a huge vertex count in a corrupted header is rejected before
any allocation.

Plain coloured point clouds (a dataset's ``points3d.ply``, restore's proxy points) are PLYs too and are
read and written here as well, through plyfile.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import torch
from plyfile import PlyData, PlyElement

from ..errors import UserError
from ..gaussians import GaussianCloud
from .atomic import atomic_write

# PLY scalar types and the canonical names plyfile (and so the INRIA code) writes.
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_CANONICAL = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort",
              "i4": "int", "u4": "uint", "f4": "float", "f8": "double"}
_FORMATS = {"binary_little_endian": "<", "binary_big_endian": ">", "ascii": "ascii"}
_MAX_HEADER_BYTES = 1 << 20
_REST_COUNTS = {0: 0, 9: 1, 24: 2, 45: 3}  # 3((d+1)^2 - 1) -> d
_INDEXED = re.compile(r"^(.*)_(\d+)$")

# Torch has no unsigned 16/32-bit tensors for general use; they widen losslessly.
_TORCH_SAFE = {"u2": "i4", "u4": "i8"}


def _fail(path: Path, problem: str) -> UserError:
    return UserError(f"{path}: {problem}")


def _parse_header(path: Path, raw: bytes) -> tuple[str, int, list[tuple[str, str]], int, list[str]]:
    """Return (format, vertex count, vertex properties, body offset, names of later elements)."""
    if not raw.startswith(b"ply"):
        raise _fail(path, "not a PLY file (it does not start with 'ply')")
    end = raw.find(b"end_header", 0, _MAX_HEADER_BYTES)
    if end < 0:
        raise _fail(path, "PLY header has no 'end_header'")
    nl = raw.find(b"\n", end)
    body = len(raw) if nl < 0 else nl + 1
    try:
        lines = raw[:end].decode("ascii").splitlines()
    except UnicodeDecodeError:
        raise _fail(path, "PLY header is not ASCII text") from None
    fmt = None
    elements: list[tuple[str, int, list]] = []
    for line in lines[1:]:
        tok = line.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "format":
            if len(tok) != 3 or tok[1] not in _FORMATS:
                raise _fail(path, f"unsupported PLY format line '{line.strip()}'")
            fmt = _FORMATS[tok[1]]
        elif tok[0] == "element":
            if len(tok) != 3 or not tok[2].isdigit():
                raise _fail(path, f"bad element line '{line.strip()}'")
            elements.append((tok[1], int(tok[2]), []))
        elif tok[0] == "property":
            if not elements:
                raise _fail(path, "property before any element in the PLY header")
            if len(tok) == 3 and tok[1] in _PLY_TYPES:
                elements[-1][2].append((tok[2], _PLY_TYPES[tok[1]]))
            elif len(tok) == 5 and tok[1] == "list":
                elements[-1][2].append((tok[4], "list"))
            else:
                raise _fail(path, f"bad property line '{line.strip()}'")
        else:
            raise _fail(path, f"unknown PLY header keyword '{tok[0]}'")
    if fmt is None:
        raise _fail(path, "PLY header has no 'format' line")
    if not elements or elements[0][0] != "vertex":
        raise _fail(path, "the first PLY element must be 'vertex'")
    _, count, props = elements[0]
    if any(t == "list" for _, t in props):
        raise _fail(path, "vertex element has a list property; 3DGS PLYs have scalar fields only")
    names = [n for n, _ in props]
    if len(set(names)) != len(names):
        raise _fail(path, "duplicate vertex property names")
    return fmt, count, props, body, [e[0] for e in elements[1:]]


def _read_vertices(path: Path, raw: bytes) -> np.ndarray:
    fmt, count, props, body, _ = _parse_header(path, raw)
    if count == 0:
        raise _fail(path, "the PLY has zero vertices")
    if fmt == "ascii":
        dtype = np.dtype([(n, t) for n, t in props])
        lines = raw[body:].split(b"\n", count)
        if len(lines) < count:
            raise _fail(path, f"truncated: header says {count} vertices, the body has fewer lines")
        out = np.empty(count, dtype=dtype)
        for i in range(count):
            tok = lines[i].split()
            if len(tok) != len(props):
                raise _fail(path, f"vertex line {i} has {len(tok)} values, expected {len(props)}")
            try:
                out[i] = tuple(float(v) if t[0] == "f" else int(v) for v, (_, t) in zip(tok, props))
            except (ValueError, OverflowError):
                raise _fail(path, f"vertex line {i} has a value that is not a number of its type") from None
        return out
    dtype = np.dtype([(n, fmt + t) for n, t in props])
    needed = count * dtype.itemsize
    if len(raw) - body < needed:
        raise _fail(path, f"truncated: header says {count} vertices ({needed} bytes), the body has {len(raw) - body}")
    return np.frombuffer(raw, dtype=dtype, count=count, offset=body)


_CORE = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
         "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]


def read_ply(path: str | Path) -> GaussianCloud:
    """Read a 3DGS PLY (binary or ASCII) into a :class:`GaussianCloud`; raises :class:`UserError`."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise _fail(path, f"cannot read ({e.strerror})") from None
    v = _read_vertices(path, raw)
    names = list(v.dtype.names)
    for field in _CORE:
        if field not in names:
            raise _fail(path, f"missing field '{field}'")
    rest = sorted((n for n in names if n.startswith("f_rest_")), key=lambda n: int(n[7:]) if n[7:].isdigit() else -1)
    if rest != [f"f_rest_{i}" for i in range(len(rest))]:
        raise _fail(path, "f_rest fields are not numbered f_rest_0..f_rest_{M-1}")
    if len(rest) not in _REST_COUNTS:
        raise _fail(path, f"{len(rest)} f_rest fields is not 3((d+1)^2-1) for an SH degree d in 0..3")
    has_normals = all(f in names for f in ("nx", "ny", "nz"))
    used = set(_CORE) | set(rest) | ({"nx", "ny", "nz"} if has_normals else set())

    def cols(fields: list[str]) -> np.ndarray:
        if not fields:
            return np.zeros((len(v), 0), np.float32)
        a = np.stack([v[f].astype(np.float32) for f in fields], axis=-1)
        if not np.isfinite(a).all():
            row, col = _first_row(~np.isfinite(a))
            raise _fail(path, f"field '{fields[col]}' has NaN or infinite values (in float32), first in row {row}")
        return a

    n = len(v)
    k = (_REST_COUNTS[len(rest)] + 1) ** 2
    dc = cols(["f_dc_0", "f_dc_1", "f_dc_2"])
    sh_rest = cols(rest).reshape(n, 3, k - 1).transpose(0, 2, 1)
    sh = np.concatenate([dc[:, None, :], sh_rest], axis=1)
    quats = cols(["rot_0", "rot_1", "rot_2", "rot_3"])
    _check_rotations(path, quats)
    log_scales = cols(["scale_0", "scale_1", "scale_2"])
    _check_scales(path, log_scales)
    extras: dict[str, torch.Tensor] = {}
    if has_normals:
        normals = cols(["nx", "ny", "nz"])
        if normals.any():
            extras["normals"] = torch.from_numpy(normals)
    for name, fields in _group_extras([f for f in names if f not in used]).items():
        for f in fields:
            if v.dtype[f].kind == "f" and not np.isfinite(v[f]).all():
                row = _first_row(~np.isfinite(v[f]))[0]
                raise _fail(path, f"field '{f}' has NaN or infinite values, first in row {row}")
        base = v.dtype[fields[0]].str[1:]
        arr = np.stack([v[f].astype(_TORCH_SAFE.get(base, base)) for f in fields], -1)
        extras[name] = torch.from_numpy(arr if len(fields) > 1 or _INDEXED.match(fields[0]) else arr[:, 0])
    return GaussianCloud(
        means=torch.from_numpy(cols(["x", "y", "z"])),
        quats=torch.from_numpy(quats),
        log_scales=torch.from_numpy(log_scales),
        opacity_logits=torch.from_numpy(cols(["opacity"])[:, 0]),
        sh=torch.from_numpy(np.ascontiguousarray(sh)),
        extras=extras,
    )


_MAX_LOG_SCALE = 0.5 * float(np.log(np.finfo(np.float32).max / 3))
"""Above this log-scale a Gaussian's covariance R·diag(exp(2·s))·Rᵀ, a sum of three exp(2·s) terms, overflows
float32 (43.8: the scale itself stays finite up to 88.7, its square does not)."""


def _first_row(bad: np.ndarray) -> tuple[int, int]:
    """(row, column) of the first true entry of ``bad`` ``[N]`` or ``[N, C]``."""
    index = np.argwhere(bad.reshape(len(bad), -1))[0]
    return int(index[0]), int(index[1])


def _check_scales(path: Path, log_scales: np.ndarray) -> None:
    """Every stage uses the covariance built from exp(scale); refuse log-scales whose covariance is inf."""
    too_large = log_scales > _MAX_LOG_SCALE
    if too_large.any():
        row, axis = _first_row(too_large)
        raise _fail(path, f"field 'scale_{axis}': row {row} has log-scale {log_scales[row, axis]:g}, whose covariance "
                          f"exp(2 × {log_scales[row, axis]:g}) overflows float32 (log-scales must be at most "
                          f"{_MAX_LOG_SCALE:.1f})")


def _check_rotations(path: Path, quats: np.ndarray) -> None:
    """Every stage normalises the quaternion in float32: refuse those that do not normalise there (a norm of
    1e-30 is zero in float32, one of 1e30 overflows)."""
    with np.errstate(divide="ignore", invalid="ignore", under="ignore", over="ignore"):
        norms = np.linalg.norm(quats / np.linalg.norm(quats, axis=-1, keepdims=True), axis=-1)
    unusable = ~(np.abs(norms - 1) <= 1e-3)
    if unusable.any():
        row = int(np.flatnonzero(unusable)[0])
        shown = ", ".join(f"{q:g}" for q in quats[row])
        raise _fail(path, f"fields 'rot_0..3': row {row} is the quaternion ({shown}), which does not normalise in "
                          f"float32 (its norm is zero or overflows there): it names no rotation")


def _group_extras(fields: list[str]) -> dict[str, list[str]]:
    """Group ``name_0..name_k`` into one channel (in file order); other names stand alone."""
    groups: dict[str, list[str]] = {}
    for f in fields:
        m = _INDEXED.match(f)
        groups.setdefault(m.group(1) if m else f, []).append(f)
    for name, fs in list(groups.items()):
        if len(fs) > 1 and fs != [f"{name}_{i}" for i in range(len(fs))]:
            raise UserError(f"extra PLY fields for '{name}' are not numbered {name}_0..{name}_{len(fs) - 1}")
    return groups


def ply_fields(cloud: GaussianCloud) -> list[tuple[str, np.ndarray]]:
    """Field names and ``[N]`` columns in INRIA order, then the extras."""
    n = len(cloud)

    def np32(t):
        return t.detach().cpu().numpy().astype(np.float32)

    normals = np32(cloud.extras["normals"]) if "normals" in cloud.extras else np.zeros((n, 3), np.float32)
    sh = np32(cloud.sh)
    rest = sh[:, 1:].transpose(0, 2, 1).reshape(n, -1)
    out = [(a, c) for a, c in zip("xyz", np32(cloud.means).T)]
    out += [(f"n{a}", c) for a, c in zip("xyz", normals.T)]
    out += [(f"f_dc_{i}", sh[:, 0, i]) for i in range(3)]
    out += [(f"f_rest_{i}", rest[:, i]) for i in range(rest.shape[1])]
    out += [("opacity", np32(cloud.opacity_logits))]
    out += [(f"scale_{i}", c) for i, c in enumerate(np32(cloud.log_scales).T)]
    out += [(f"rot_{i}", c) for i, c in enumerate(np32(cloud.quats).T)]
    for name, value in cloud.extras.items():
        if name == "normals":
            continue
        arr = value.detach().cpu().numpy()
        if arr.dtype == np.bool_:
            arr = arr.astype(np.uint8)
        if arr.ndim == 1:
            out.append((name, arr))
        else:
            arr = arr.reshape(n, -1)
            out += [(f"{name}_{i}", arr[:, i]) for i in range(arr.shape[1])]
    return out


def write_ply(path: str | Path, cloud: GaussianCloud) -> None:
    """Write a binary little-endian INRIA-layout PLY atomically (opens in every 3DGS viewer).

    A non-finite value is refused before anything is written: a diverged fit must stop with its name, not
    leave a file that every later stage (and :func:`read_ply`) rejects."""
    fields = ply_fields(cloud)
    for name, col in fields:
        if col.dtype.kind == "f" and not np.isfinite(col).all():
            row = _first_row(~np.isfinite(col))[0]
            raise _fail(Path(path), f"not written: field '{name}' is NaN or infinite (first in row {row} of "
                                    f"{len(cloud)}); the stage that made these Gaussians diverged")
    dtype = np.dtype([(name, "<" + col.dtype.str[1:]) for name, col in fields])
    data = np.empty(len(cloud), dtype=dtype)
    for name, col in fields:
        data[name] = col
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(cloud)}"]
    header += [f"property {_CANONICAL[dtype[name].str[1:]]} {name}" for name, _ in fields]
    header.append("end_header\n")
    with atomic_write(path) as f:
        f.write("\n".join(header).encode("ascii"))
        f.write(data.tobytes())


def write_points_ply(path: Path, points: np.ndarray, colors: np.ndarray | None = None) -> None:
    """A plain coloured point cloud PLY (binary little-endian), written atomically."""
    points = np.asarray(points, dtype=np.float32)
    cols = np.zeros((len(points), 3), np.uint8) if colors is None else np.asarray(colors, np.uint8)
    v = np.empty(len(points), dtype=[(n, "f4") for n in "xyz"] + [(n, "u1") for n in ("red", "green", "blue")])
    v["x"], v["y"], v["z"] = points.T
    v["red"], v["green"], v["blue"] = cols.T
    with atomic_write(path) as f:
        PlyData([PlyElement.describe(v, "vertex")]).write(f)


def read_points_ply(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Points ``[N, 3]`` float32 and their colours ``[N, 3]`` uint8 (grey where the file has none)."""
    try:
        v = PlyData.read(str(path))["vertex"]
        pts = np.stack([v["x"], v["y"], v["z"]], -1).astype(np.float32)
        names = v.data.dtype.names
        cols = (np.stack([v["red"], v["green"], v["blue"]], -1).astype(np.uint8)
                if "red" in names else np.full((len(pts), 3), 128, np.uint8))
    except Exception as e:  # plyfile raises many types on bad input
        raise UserError(f"{path}: not a readable point cloud PLY ({e})") from None
    if not np.isfinite(pts).all():
        raise _fail(path, f"point {_first_row(~np.isfinite(pts))[0]} has coordinates that are not finite (in float32)")
    return pts, cols
