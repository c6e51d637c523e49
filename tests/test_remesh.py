"""Our deterministic isotropic remesher against geometry whose answer is known: a sphere stays a closed unit sphere,
a flat square keeps its plane, outline, corners and area, a cube keeps its edges and volume, and the same input gives
the same bytes in fresh processes. The checks (edge counts, fans, orientation) are written here, not taken from the
module under test."""
import hashlib
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from decoupled_gaussian.errors import UserError
from decoupled_gaussian.restore.remesh import isotropic_remesh


def icosphere(level: int) -> tuple[np.ndarray, np.ndarray]:
    """The unit icosahedron, each triangle split in four ``level`` times, the vertices pushed onto the sphere."""
    t = (1 + 5**0.5) / 2
    v = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t], [0, -1, -t], [0, 1, -t],
                  [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], float)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2],
                  [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5],
                  [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]])
    for _ in range(level):
        sides = np.sort(np.r_[f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], 1)
        edges, inverse = np.unique(sides, axis=0, return_inverse=True)
        ab, bc, ca = (len(v) + inverse.reshape(3, -1))
        v = np.r_[v, (v[edges[:, 0]] + v[edges[:, 1]]) / 2]
        a, b, c = f.T
        f = np.r_[np.c_[a, ab, ca], np.c_[b, bc, ab], np.c_[c, ca, bc], np.c_[ab, bc, ca]]
    return v / np.linalg.norm(v, axis=1, keepdims=True), f


def grid(n: int) -> tuple[np.ndarray, np.ndarray]:
    """The unit square [0, 1]² in the z = 0 plane as n × n cells, two triangles each, counter-clockwise."""
    u = np.linspace(0, 1, n + 1)
    x, y = np.meshgrid(u, u)
    idx = np.arange(x.size).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    return np.c_[x.ravel(), y.ravel(), np.zeros(x.size)], np.r_[np.c_[a, b, d], np.c_[a, d, c]]


def cube(n: int) -> tuple[np.ndarray, np.ndarray]:
    """The cube [-1/2, 1/2]³, each side an n × n grid, outward, shared vertices merged."""
    v, f = grid(n)
    v = v - [0.5, 0.5, 0]
    parts, faces = [], []
    for axis in range(3):
        for sign in (-1, 1):
            w = np.roll(np.c_[v[:, :2], np.full(len(v), 0.5 * sign)], axis + 1, 1)  # the side at x_axis = ±1/2
            parts.append(w)
            faces.append(len(v) * len(faces) + (f if sign > 0 else f[:, ::-1]))
    u, inverse = np.unique(np.round(np.concatenate(parts), 12), axis=0, return_inverse=True)
    return u, inverse.ravel()[np.concatenate(faces)]


def areas(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    return 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)


def edge_face_counts(f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The undirected edges [E, 2] and the number of faces on each."""
    edges, count = np.unique(np.sort(np.r_[f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], 1), axis=0, return_counts=True)
    return edges, count


def assert_manifold(v: np.ndarray, f: np.ndarray, closed: bool) -> None:
    """Every edge in one or two faces (two if ``closed``), each directed edge once (one orientation), every vertex
    used and its faces one fan (its link a single path or cycle), no face repeated."""
    edges, count = edge_face_counts(f)
    assert count.max() <= 2 and (count.min() == 2 if closed else count.min() >= 1)
    directed = np.r_[f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]
    assert len(np.unique(directed, axis=0)) == len(directed), "two faces run the same way along an edge"
    assert len(np.unique(np.sort(f, 1), axis=0)) == len(f)
    assert np.array_equal(np.unique(f), np.arange(len(v)))
    link: dict[int, list[tuple[int, int]]] = {}
    for a, b, c in f.tolist():
        for x, y, z in ((a, b, c), (b, c, a), (c, a, b)):
            link.setdefault(x, []).append((y, z))
    for x, pairs in link.items():
        ends = {}
        for y, z in pairs:
            ends.setdefault(y, []).append(z)
            ends.setdefault(z, []).append(y)
        assert max(len(n) for n in ends.values()) <= 2, f"vertex {x} is pinched"
        seen, todo = {pairs[0][0]}, [pairs[0][0]]
        while todo:
            for n in ends[todo.pop()]:
                if n not in seen:
                    seen.add(n)
                    todo.append(n)
        assert len(seen) == len(ends), f"the faces at vertex {x} are more than one fan"


def edge_lengths(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    edges, _ = edge_face_counts(f)
    return np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1)


@pytest.mark.parametrize("target", [0.1, 0.05])  # coarser, then finer, than the input's 0.066
def test_a_sphere_stays_a_closed_unit_sphere_with_edges_near_the_target(target):
    v0, f0 = icosphere(4)
    v, f = isotropic_remesh(v0, f0, target)
    assert v.dtype == np.float64 and f.dtype == np.int64
    length = edge_lengths(v, f) / target
    assert abs(length.mean() - 1) < 0.1
    assert np.mean((length >= 0.8 * 0.9) & (length <= 4 / 3 * 1.1)) > 0.99
    r = np.linalg.norm(v, axis=1)
    n = np.cross(v0[f0[:, 1]] - v0[f0[:, 0]], v0[f0[:, 2]] - v0[f0[:, 0]])
    sag = 1 - (np.einsum("ij,ij->i", n, v0[f0[:, 0]]) / np.linalg.norm(n, axis=1)).min()  # the flattest face's
    assert sag < 2e-3 and r.max() < 1 + 1e-9 and r.min() > 1 - sag - 1e-9  # on the input's faces
    assert_manifold(v, f, closed=True)
    assert len(v) - len(edge_face_counts(f)[0]) + len(f) == 2
    volume = np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6
    assert abs(volume / (4 / 3 * np.pi) - 1) < 0.01  # outward, like the input
    assert abs(len(f) * np.sqrt(3) / 4 * target**2 / (4 * np.pi) - 1) < 0.25  # about as many faces as L implies


@pytest.mark.parametrize("target", [0.12, 0.03])
def test_a_tilted_square_keeps_its_plane_outline_corners_and_area(target):
    q, _ = np.linalg.qr(np.array([[1.0, 0.3, 0.5], [0.2, 1.0, -0.4], [0.7, -0.1, 1.0]]))
    origin = np.array([2.0, -1.0, 3.0])
    v0, f0 = grid(20)
    v, f = isotropic_remesh(origin + v0 @ q.T, f0, target)
    st = (v - origin) @ q  # back to the square's own coordinates
    assert np.abs(st[:, 2]).max() < 1e-9
    assert st[:, :2].min() > -1e-9 and st[:, :2].max() < 1 + 1e-9
    edges, count = edge_face_counts(f)
    rim = np.unique(edges[count == 1])
    to_side = np.minimum(np.abs(st[rim, :2]), np.abs(1 - st[rim, :2])).min(1)
    assert to_side.max() < 1e-9
    for corner in ([0, 0], [1, 0], [0, 1], [1, 1]):
        assert np.abs(st[:, :2] - corner).max(1).min() < 1e-9
    assert abs(areas(v, f).sum() - 1) < 0.01
    normal = np.cross(st[f[:, 1]] - st[f[:, 0]], st[f[:, 2]] - st[f[:, 0]])[:, 2]
    assert normal.min() > 0  # nothing folded over, still counter-clockwise
    assert_manifold(v, f, closed=False)
    assert abs(edge_lengths(v, f).mean() / target - 1) < 0.15


def test_a_cube_keeps_its_edges_corners_and_volume():
    v0, f0 = cube(8)
    v, f = isotropic_remesh(v0, f0, 0.2)
    assert np.abs(np.abs(v).max(1) - 0.5).max() < 1e-9  # every vertex on a side
    for corner in np.array(np.meshgrid(*[[-0.5, 0.5]] * 3)).reshape(3, -1).T:
        assert np.abs(v - corner).max(1).min() < 1e-9
    volume = np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6
    assert abs(volume - 1) < 1e-9  # the edges stayed straight and sharp
    assert_manifold(v, f, closed=True)
    assert len(v) < len(v0)


def tube(around: int, along: int, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """An open cylinder of unit length along z, ``around`` × ``along`` quads, two triangles each."""
    a = 2 * np.pi * np.arange(around) / around
    ring = np.c_[radius * np.cos(a), radius * np.sin(a)]
    v = np.concatenate([np.c_[ring, np.full(around, z)] for z in np.linspace(0, 1, along + 1)])
    i, j = np.meshgrid(np.arange(along) * around, np.arange(around), indexing="ij")
    p, q, s, t = i + j, i + (j + 1) % around, i + around + j, i + around + (j + 1) % around
    return v, np.r_[np.c_[p.ravel(), q.ravel(), t.ravel()], np.c_[p.ravel(), t.ravel(), s.ravel()]]


def test_a_tube_thinner_than_the_target_stays_a_manifold_tube():
    v, f = isotropic_remesh(*tube(16, 50, 0.05), 0.2)  # 0.31 around: collapses would pinch it without the
    assert_manifold(v, f, closed=False)  # link condition
    edges, count = edge_face_counts(f)
    assert len(v) - len(edges) + len(f) == 0  # still a cylinder
    rim = np.unique(edges[count == 1])
    assert np.all(np.isclose(v[rim, 2], 0, atol=1e-9) | np.isclose(v[rim, 2], 1, atol=1e-9))
    assert (np.abs(v[rim, 2]) < 1e-9).sum() >= 3 and (np.abs(v[rim, 2] - 1) < 1e-9).sum() >= 3
    assert np.hypot(v[:, 0], v[:, 1]).max() < 0.05 + 1e-9


def bumpy_cap() -> tuple[np.ndarray, np.ndarray]:
    """An open, noisy sphere: the icosphere with radial noise and its top cut off (a boundary loop)."""
    v, f = icosphere(3)
    v = v * (1 + 0.02 * np.random.default_rng(0).standard_normal(len(v)))[:, None]
    return v, f[v[f].mean(1)[:, 2] < 0.6]


def digest(v: np.ndarray, f: np.ndarray) -> str:
    return hashlib.sha256(v.tobytes() + f.tobytes()).hexdigest()


def test_the_same_input_gives_the_same_bytes_in_this_and_in_fresh_processes():
    v0, f0 = bumpy_cap()
    first, second = isotropic_remesh(v0, f0, 0.15), isotropic_remesh(v0, f0, 0.15)
    assert np.array_equal(first[0], second[0]) and np.array_equal(first[1], second[1])
    here = digest(*first)
    code = ("import sys; sys.path.insert(0, sys.argv[1]); import test_remesh as t; "
            "print(t.digest(*t.isotropic_remesh(*t.bumpy_cap(), 0.15)))")
    runs = [subprocess.Popen([sys.executable, "-c", code, str(Path(__file__).parent)], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True,
                             env=dict(os.environ, PYTHONHASHSEED=seed, OMP_NUM_THREADS=threads))
            for seed, threads in (("1", "1"), ("2", "2"))]  # other hash seeds and thread counts, side by side
    for run in runs:
        out, err = run.communicate(timeout=300)
        assert run.returncode == 0, err
        assert out.split()[-1] == here


def test_slivers_duplicate_faces_and_a_tiny_part_give_a_manifold_with_nothing_lost():
    v0, f0 = grid(12)
    row = np.isclose(v0[:, 1], 6 / 12)
    v0[row, 1] = 5 / 12 + 1e-9  # the row of cells below becomes long, thin slivers of near-zero area
    f0 = np.r_[f0, f0[[3]], f0[[40], ::-1]]  # one face twice, one twice in the other orientation
    far = np.array([[5.0, 5.0, 0.0], [5.01, 5.0, 0.0], [5.0, 5.01, 0.0]])  # a part much smaller than the target
    v0, f0 = np.r_[v0, far], np.r_[f0, [[len(v0), len(v0) + 1, len(v0) + 2]]]
    v, f = isotropic_remesh(v0, f0, 0.1)
    assert_manifold(v, f, closed=False)
    assert abs(areas(v, f).sum() - (1 + 0.5e-4)) < 0.01
    tiny = np.flatnonzero(v[:, 0] > 4)
    assert len(tiny) == 3 and abs(areas(v, f[np.isin(f, tiny).all(1)]).sum() - 0.5e-4) < 1e-12


def test_a_bad_edge_length_or_face_index_is_a_user_error():
    v, f = grid(2)
    with pytest.raises(UserError, match="positive"):
        isotropic_remesh(v, f, 0.0)
    with pytest.raises(UserError, match="refers to vertex"):
        isotropic_remesh(v, f + 100, 0.1)
